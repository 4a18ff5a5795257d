"""IFC class / predefined type / name / property rules -> label category."""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

IGNORE = "ignore"
"""Rule target that leaves an element unlabelled (it still occludes)."""

DEFAULT_CATEGORIES: tuple[str, ...] = (
    "column", "wall", "slab", "roof", "stair", "beam", "formwork", "scaffolding",
)
"""Default label categories, in the order that fixes their COCO ids (1-based)."""

CATEGORY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
"""A category name: it names folders (crops/<category>/) and YOLO classes, so letters, digits, '_' and
'-' only, at most 64 characters, never a path."""

TEMPORARY_NAME = r"(?i)(formwork|bekisting|schalung|coffrage|encofrado|shuttering|falsework)"
SCAFFOLD_NAME = r"(?i)(scaffold|steiger|ger[uü]st|échafaudage|andamio)"


@dataclass(frozen=True)
class Rule:
    """One mapping rule; every given field must match, the first matching rule wins."""

    category: str
    """Target label category, or "ignore"."""
    ifc_class: str | None = None
    """IFC entity name; subclasses match too (IfcWall matches IfcWallStandardCase)."""
    predefined_type: str | None = None
    """PredefinedType (of the element or its type object), compared case-insensitively."""
    name: str | None = None
    """Regular expression searched in Name, ObjectType, Tag and the type object's name."""
    property: str | None = None
    """'Pset.Property' whose value must match `value` (a regex); 'Property' alone searches every pset."""
    value: str | None = None
    """Regular expression for the property value; None means the property only has to exist."""

    def __post_init__(self) -> None:
        for text in (self.name, self.value):
            if text is not None:
                re.compile(text)
        if self.value is not None and self.property is None:
            raise ValueError(f"rule for {self.category!r}: 'value' needs 'property'")


DEFAULT_RULES: tuple[Rule, ...] = (
    Rule("formwork", name=TEMPORARY_NAME),
    Rule("scaffolding", name=SCAFFOLD_NAME),
    Rule("column", ifc_class="IfcColumn"),
    Rule("wall", ifc_class="IfcWall"),
    Rule("wall", ifc_class="IfcCurtainWall"),
    Rule("roof", ifc_class="IfcSlab", predefined_type="ROOF"),
    Rule("slab", ifc_class="IfcSlab"),
    Rule("roof", ifc_class="IfcRoof"),
    Rule("stair", ifc_class="IfcStair"),
    Rule("stair", ifc_class="IfcStairFlight"),
    Rule("beam", ifc_class="IfcBeam"),
)
"""The paper's mapping plus name rules for temporary works, which IFC has no class for."""


@dataclass(frozen=True)
class CategoryConfig:
    """Ordered rules and the category list that fixes ids."""

    rules: tuple[Rule, ...] = DEFAULT_RULES
    categories: tuple[str, ...] = DEFAULT_CATEGORIES
    """Every label category; COCO id = position + 1, stable whatever the data holds."""
    inherit_from_assembly: bool = True
    """Parts of an IfcElementAssembly (or any aggregate) that match no rule take its category."""
    source: str = "default"
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def category_id(self, category: str) -> int:
        return self.categories.index(category) + 1

    def cache_key(self) -> str:
        return repr((self.rules, self.categories, self.inherit_from_assembly))


def read_category_config(path: str | Path) -> CategoryConfig:
    """Read a TOML rule table; user rules come before the defaults unless `replace_defaults = true`.

    ```toml
    replace_defaults = false
    [[rule]]
    ifc_class = "IfcBuildingElementProxy"
    name = "(?i)kozijn"
    category = "window"
    ```
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: cannot read category rules: {exc}") from None
    known = {"category", "ifc_class", "predefined_type", "name", "property", "value"}
    user_rules = []
    for i, raw in enumerate(data.get("rule", [])):
        unknown = set(raw) - known
        if unknown or "category" not in raw:
            problem = f"unknown keys {sorted(unknown)}" if unknown else "no 'category'"
            raise ValueError(f"{path}: rule {i + 1}: {problem}")
        try:
            user_rules.append(Rule(**{k: str(v) for k, v in raw.items()}))
        except (ValueError, re.error) as exc:
            raise ValueError(f"{path}: rule {i + 1}: {exc}") from None
    rules = tuple(user_rules) + (() if data.get("replace_defaults", False) else DEFAULT_RULES)
    listed = data.get("categories", list(DEFAULT_CATEGORIES))
    if not isinstance(listed, list):
        raise ValueError(f"{path}: categories: expected a list of category names, got {listed!r}")
    categories = list(listed)
    for rule in rules:
        if rule.category != IGNORE and rule.category not in categories:
            categories.append(rule.category)
    for name in categories:
        check_category_name(name, f"{path}: categories")
    if len(set(categories)) != len(categories):
        raise ValueError(f"{path}: duplicate category names in {categories}")
    return CategoryConfig(
        rules=rules,
        categories=tuple(categories),
        inherit_from_assembly=bool(data.get("inherit_from_assembly", True)),
        source=str(path),
    )


def check_category_name(name: object, where: str) -> str:
    """`name` when it is a valid category name (CATEGORY_NAME); ValueError naming `where` otherwise."""
    if not isinstance(name, str) or CATEGORY_NAME.fullmatch(name) is None:
        raise ValueError(f"{where}: category {name!r} is not a valid name (letters, digits, '_' and '-', "
                         "at most 64 characters)")
    return name


@dataclass(frozen=True)
class ElementFacts:
    """What the rules look at, read once per element from the IFC."""

    ifc_class: str
    classes: frozenset[str]
    """The entity and all its supertypes, for subclass matching."""
    predefined_type: str
    texts: tuple[str, ...]
    properties: dict[str, str]
    """'Pset.Prop' -> value as text."""


def match_rule(rules: tuple[Rule, ...], facts: ElementFacts) -> str | None:
    """Category of the first rule that matches, "ignore", or None when no rule matches."""
    for rule in rules:
        if rule.ifc_class is not None and rule.ifc_class not in facts.classes:
            continue
        if rule.predefined_type is not None and rule.predefined_type.upper() != facts.predefined_type.upper():
            continue
        if rule.name is not None and not any(re.search(rule.name, t) for t in facts.texts):
            continue
        if rule.property is not None and not _property_matches(rule, facts.properties):
            continue
        return rule.category
    return None


def _property_matches(rule: Rule, properties: dict[str, str]) -> bool:
    if "." in rule.property:
        candidates = [properties[rule.property]] if rule.property in properties else []
    else:
        candidates = [v for k, v in properties.items() if k.split(".", 1)[-1] == rule.property]
    if rule.value is None:
        return bool(candidates)
    return any(re.search(rule.value, v) for v in candidates)
