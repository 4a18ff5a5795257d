"""Open, federate and triangulate IFC models into an element table and one world-frame mesh.

Every length leaves this module in metres: ifcopenshell's geometry iterator converts the file's
length unit to metres (its `convert-back-units` setting stays off), and `use-world-coords` bakes each
element's placement, so vertices are in the model's world frame.
"""

from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from bimlabel_core.bim.categories import CategoryConfig, ElementFacts, match_rule
from bimlabel_core.config.site import ModelConfig

log = logging.getLogger(__name__)

GeometryLibrary = Literal["hybrid-cgal-simple-opencascade", "opencascade", "cgal", "cgal-simple", "manifold"]
SUPPORTED_SCHEMAS = ("IFC2X3", "IFC4", "IFC4X3")
NON_PHYSICAL = ("IfcFeatureElementSubtraction", "IfcVirtualElement")
"""IfcElement subtypes that are never drawn (openings, voids, virtual boundaries). IfcSpace, IfcAnnotation,
IfcGrid and spatial elements are no IfcElement at all, so they are never even considered."""
DUPLICATE_TOLERANCE_M = 1e-3

ELEMENT_SCHEMA = pa.schema([
    ("global_id", pa.string()),
    ("ifc_class", pa.string()),
    ("predefined_type", pa.string()),
    ("name", pa.string()),
    ("storey", pa.string()),
    ("source_file", pa.string()),
    ("material", pa.string()),
    ("category", pa.string()),
    ("triangle_count", pa.int32()),
    ("geometry_status", pa.string()),
])
"""Element table columns. `category` is "" for unmapped elements (they occlude, no label);
`geometry_status` is "ok" or the reason an element has no triangles."""


@dataclass(frozen=True)
class ZipLimits:
    """How far an .ifczip member may expand (a zip bomb is refused before it is read)."""

    max_bytes: int = ModelConfig.ifczip_max_bytes
    """Expanded size of the IFC member, bytes ([model] ifczip_max_mb)."""
    max_ratio: float = ModelConfig.ifczip_max_ratio
    """Expanded size / compressed size ([model] ifczip_max_ratio; IFC text compresses about 5x)."""


DEFAULT_ZIP_LIMITS = ZipLimits()


@dataclass(frozen=True)
class IngestSettings:
    """How IFC files become meshes."""

    geometry_library: GeometryLibrary = "hybrid-cgal-simple-opencascade"
    """ifcopenshell geometry kernel: the hybrid one is the fastest and gives the same volumes
    (bench/ingest.py)."""
    num_threads: int = 1
    """Threads of ifcopenshell's geometry iterator."""
    duplicate_priority: tuple[str, ...] = ()
    """File names (or stems), first wins, for a GlobalId that two files model differently."""
    categories: CategoryConfig = field(default_factory=CategoryConfig)
    zip_limits: ZipLimits = field(default_factory=ZipLimits, compare=False)
    """How far an .ifczip may expand; not part of the cache key (it changes no geometry)."""

    def cache_key(self) -> str:
        return repr((self.geometry_library, self.duplicate_priority, self.categories.cache_key()))


@dataclass(frozen=True)
class BimModel:
    """A federated model: one row per physical element, one mesh for all of them."""

    elements: pa.Table
    """ELEMENT_SCHEMA rows, sorted by (source file order, GlobalId); the row index is the element index."""
    vertices_m: npt.NDArray[np.float32]
    """(n, 3) float32, world frame, metres."""
    faces: npt.NDArray[np.int32]
    """(m, 3) int32 indices into vertices_m, each element's triangles contiguous."""
    face_element: npt.NDArray[np.int32]
    """(m,) int32 element index of every face."""
    source_files: tuple[str, ...]
    warnings: tuple[str, ...] = ()

    @property
    def num_elements(self) -> int:
        return self.elements.num_rows

    def bbox_m(self) -> npt.NDArray[np.float64]:
        """[[xmin, ymin, zmin], [xmax, ymax, zmax]] of all triangulated geometry, metres."""
        if len(self.vertices_m) == 0:
            return np.zeros((2, 3))
        return np.stack([self.vertices_m.min(0), self.vertices_m.max(0)]).astype(np.float64)

    def column(self, name: str) -> list:
        return self.elements.column(name).to_pylist()


def open_ifc(path: str | Path, limits: ZipLimits = DEFAULT_ZIP_LIMITS):
    """Open an .ifc or .ifczip; ValueError naming the file for anything that is not a readable IFC:
    no STEP header or trailer, a syntax error anywhere in the file, an unsupported schema, or an
    .ifczip whose member expands beyond `limits` (streamed to a temporary file, never held whole)."""
    import tempfile

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if zipfile.is_zipfile(path):
        with tempfile.TemporaryDirectory(prefix="bimlabel-ifczip-") as folder:
            return _parse_ifc(path, _expand_ifczip(path, Path(folder), limits))
    return _parse_ifc(path, path)


def _expand_ifczip(path: Path, folder: Path, limits: ZipLimits) -> Path:
    """The archive's .ifc member written to `folder`, refused as soon as it outgrows `limits`."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = [m for m in archive.infolist() if m.filename.lower().endswith(".ifc") and not m.is_dir()]
            if not members:
                raise ValueError(f"{path}: the zip archive holds no .ifc file")
            member = members[0]
            cap = min(limits.max_bytes, int(limits.max_ratio * max(member.compress_size, 1)))
            if member.file_size > cap:
                raise ValueError(_too_big(path, member.filename, member.file_size, limits))
            target = folder / "model.ifc"
            written = 0
            with archive.open(member) as source, open(target, "wb") as sink:
                while block := source.read(1 << 20):
                    written += len(block)
                    if written > cap:  # the declared size lied
                        raise ValueError(_too_big(path, member.filename, written, limits))
                    sink.write(block)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, NotImplementedError) as exc:
        raise ValueError(f"{path}: broken zip archive: {exc}") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot expand the archive: {exc}") from None
    return target


def _too_big(path: Path, member: str, size: int, limits: ZipLimits) -> str:
    return (f"{path}: {member} expands to more than {size / 2**20:.0f} MiB, beyond the limit of "
            f"{limits.max_bytes / 2**20:.0f} MiB or {limits.max_ratio:g}x its compressed size "
            "(raise [model] ifczip_max_mb / ifczip_max_ratio if the file is genuine)")


def _parse_ifc(path: Path, text_path: Path):
    """ifcopenshell's parse of text_path (the file, or the expanded member of `path`), with every
    syntax error it logs turned into a ValueError naming `path`."""
    import json

    import ifcopenshell
    import ifcopenshell.ifcopenshell_wrapper as wrapper

    with open(text_path, "rb") as fh:
        head = fh.read(256)
        fh.seek(max(0, text_path.stat().st_size - 256))
        _check_step_text(path, head + fh.read())
    ifcopenshell.get_log()  # drop what earlier opens logged
    wrapper.set_log_format_json()  # messages go to get_log() instead of stderr
    try:
        model = ifcopenshell.open(str(text_path))
    except Exception as exc:  # ifcopenshell raises several unrelated types for broken files
        raise ValueError(f"{path}: cannot parse IFC: {type(exc).__name__}: {exc}".rstrip(": ")) from None
    finally:
        logged = ifcopenshell.get_log()
        wrapper.set_log_format_text()
    errors = []
    for line in logged.splitlines():
        try:
            message = json.loads(line)
        except ValueError:
            continue
        if message.get("level") == "error":
            errors.append(str(message.get("message", "")))
    if errors:
        more = f" (and {len(errors) - 1} more errors)" if len(errors) > 1 else ""
        raise ValueError(f"{path}: cannot parse IFC: {errors[0]}{more}")
    schema = model.schema_identifier if hasattr(model, "schema_identifier") else model.schema
    if not any(str(schema).upper().startswith(s) for s in SUPPORTED_SCHEMAS):
        raise ValueError(f"{path}: IFC schema {schema!r} is not supported (supported: {SUPPORTED_SCHEMAS})")
    return model


def _check_step_text(path: Path, text: bytes) -> None:
    if b"ISO-10303-21" not in text[:256]:
        raise ValueError(f"{path}: not an IFC file (no ISO-10303-21 header)")
    if b"END-ISO-10303-21" not in text[-256:]:
        raise ValueError(f"{path}: truncated IFC file (no END-ISO-10303-21 trailer)")


def physical_elements(model) -> list:
    """IfcElement instances that can occlude: not openings, voids or virtual elements."""
    return [e for e in model.by_type("IfcElement") if not any(e.is_a(c) for c in NON_PHYSICAL)]


def read_models(paths: list[str | Path], settings: IngestSettings = IngestSettings()) -> BimModel:
    """Read one model made of one or more files (federated: all in one frame)."""
    if not paths:
        raise ValueError("no IFC file given")
    names = [Path(p).name for p in paths]
    if len(set(names)) != len(names):
        raise ValueError(f"IFC file names must be unique within a model: {names}")
    per_file = [_read_one(Path(p), settings) for p in paths]
    merged, warnings = _merge(per_file, names, settings.duplicate_priority)
    if not merged:
        raise ValueError(f"{', '.join(map(str, paths))}: the model holds no physical element")
    return _assemble(merged, tuple(names), tuple(warnings))


@dataclass
class _Element:
    row: dict
    vertices: np.ndarray
    faces: np.ndarray


def _read_one(path: Path, settings: IngestSettings) -> dict[str, _Element]:
    import ifcopenshell.geom

    model = open_ifc(path, settings.zip_limits)
    elements = physical_elements(model)
    out: dict[str, _Element] = {}
    geometry: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    with_rep = [e for e in elements if e.Representation is not None]
    if with_rep:
        geom_settings = ifcopenshell.geom.settings()
        geom_settings.set("use-world-coords", True)
        iterator = ifcopenshell.geom.iterator(
            geom_settings, model, settings.num_threads, include=with_rep,
            geometry_library=settings.geometry_library,
        )
        if iterator.initialize():
            while True:
                shape = iterator.get()
                verts = np.frombuffer(shape.geometry.verts_buffer, dtype=np.float64).reshape(-1, 3)
                faces = np.frombuffer(shape.geometry.faces_buffer, dtype=np.int32).reshape(-1, 3)
                geometry[shape.guid] = (verts.copy(), faces.copy())
                if not iterator.next():
                    break
    for element in elements:
        gid = element.GlobalId
        verts, faces = geometry.get(gid, (np.zeros((0, 3)), np.zeros((0, 3), np.int32)))
        if element.Representation is None:
            status = "no representation"
        elif len(faces) == 0:
            status = "representation gave no triangles"
            if getattr(element, "HasOpenings", None):
                status += " (its openings remove all of its body)"
        else:
            status = "ok"
        if gid in out:
            log.warning("%s: GlobalId %s occurs twice in the file; keeping the first", path, gid)
            continue
        facts = _facts(element, settings.categories)
        category = _category(element, facts, settings.categories)
        out[gid] = _Element(
            row=dict(
                global_id=gid,
                ifc_class=element.is_a(),
                predefined_type=facts.predefined_type,
                name=element.Name or "",
                storey=_storey(element),
                source_file=path.name,
                material=_material(element),
                category=category,
                triangle_count=len(faces),
                geometry_status=status,
            ),
            vertices=verts,
            faces=faces,
        )
    return out


def _facts(element, config: CategoryConfig) -> ElementFacts:
    import ifcopenshell.util.element as ue

    declaration = element.declaration
    classes = set()
    while declaration is not None:
        classes.add(declaration.name())
        declaration = declaration.supertype()
    element_type = ue.get_type(element)
    predefined = getattr(element, "PredefinedType", None) or ""
    if predefined in ("", "NOTDEFINED", "USERDEFINED") and element_type is not None:
        predefined = getattr(element_type, "PredefinedType", None) or predefined
    texts = [element.Name, getattr(element, "ObjectType", None), getattr(element, "Tag", None)]
    if element_type is not None:
        texts.append(element_type.Name)
    properties: dict[str, str] = {}
    if any(rule.property is not None for rule in config.rules):
        for pset, values in ue.get_psets(element).items():
            for key, value in values.items():
                if key != "id":
                    properties[f"{pset}.{key}"] = str(value)
    return ElementFacts(
        ifc_class=element.is_a(),
        classes=frozenset(classes),
        predefined_type=str(predefined),
        texts=tuple(t for t in texts if t),
        properties=properties,
    )


def _category(element, facts: ElementFacts, config: CategoryConfig) -> str:
    import ifcopenshell.util.element as ue

    category = match_rule(config.rules, facts)
    parent = ue.get_aggregate(element) if config.inherit_from_assembly else None
    while category is None and parent is not None and parent.is_a("IfcElement"):
        category = match_rule(config.rules, _facts(parent, config))
        parent = ue.get_aggregate(parent)
    if category is None or category == "ignore":
        return ""
    return category


def _storey(element) -> str:
    import ifcopenshell.util.element as ue

    container = ue.get_container(element)
    parent = ue.get_aggregate(element)
    while container is None and parent is not None:
        container = ue.get_container(parent)
        parent = ue.get_aggregate(parent)
    while container is not None and not container.is_a("IfcBuildingStorey"):
        container = ue.get_aggregate(container)
    return (container.Name or container.GlobalId) if container is not None else ""


def _material(element) -> str:
    import ifcopenshell.util.element as ue

    material = ue.get_material(element, should_skip_usage=True)
    if material is None:
        return ""
    for attribute in ("Name", "LayerSetName", "MaterialSetName"):
        value = getattr(material, attribute, None)
        if value:
            return str(value)
    materials = getattr(material, "Materials", None) or []
    return ";".join(m.Name or "" for m in materials)


def _merge(per_file, names, priority) -> tuple[dict[str, _Element], list[str]]:
    merged: dict[str, _Element] = {}
    warnings: list[str] = []
    rank = {n: i for i, n in enumerate(priority)}
    rank.update({Path(n).stem: i for i, n in enumerate(priority)})
    for elements in per_file:
        for gid, element in elements.items():
            if gid not in merged:
                merged[gid] = element
                continue
            first = merged[gid]
            a, b = first.row["source_file"], element.row["source_file"]
            if _same_geometry(first, element):
                warnings.append(f"GlobalId {gid} is in {a} and {b} with the same geometry; keeping {a}")
                continue
            ra, rb = rank.get(a, rank.get(Path(a).stem)), rank.get(b, rank.get(Path(b).stem))
            if ra is None and rb is None:
                raise ValueError(
                    f"GlobalId {gid} is in {a} and {b} with different geometry; "
                    "say which file wins with the duplicate priority option"
                )
            if rb is not None and (ra is None or rb < ra):
                merged[gid] = element
            winner = merged[gid].row["source_file"]
            warnings.append(f"GlobalId {gid} is in {a} and {b} with different geometry; {winner} wins")
    for warning in warnings:
        log.info(warning)
    return merged, warnings


def _same_geometry(a: _Element, b: _Element) -> bool:
    from scipy.spatial import cKDTree

    if (len(a.faces) == 0) != (len(b.faces) == 0):
        return False
    if len(a.faces) == 0:
        return True
    va, vb = np.unique(a.vertices, axis=0), np.unique(b.vertices, axis=0)
    da, _ = cKDTree(vb).query(va)
    db, _ = cKDTree(va).query(vb)
    return max(da.max(), db.max()) <= DUPLICATE_TOLERANCE_M


def _assemble(merged: dict[str, _Element], names: tuple[str, ...], warnings: tuple[str, ...]) -> BimModel:
    order = {n: i for i, n in enumerate(names)}
    elements = sorted(merged.values(), key=lambda e: (order[e.row["source_file"]], e.row["global_id"]))
    vertex_parts, face_parts, owner_parts = [], [], []
    offset = 0
    for index, element in enumerate(elements):
        if len(element.faces):
            vertex_parts.append(element.vertices)
            face_parts.append(element.faces + offset)
            owner_parts.append(np.full(len(element.faces), index, np.int32))
            offset += len(element.vertices)
    table = pa.Table.from_pylist([e.row for e in elements], schema=ELEMENT_SCHEMA)
    if not vertex_parts:
        vertex_parts, face_parts, owner_parts = [np.zeros((0, 3))], [np.zeros((0, 3))], [np.zeros(0)]
    return BimModel(
        elements=table,
        vertices_m=np.concatenate(vertex_parts).astype(np.float32),
        faces=np.concatenate(face_parts).astype(np.int32),
        face_element=np.concatenate(owner_parts).astype(np.int32),
        source_files=names,
        warnings=warnings,
    )
