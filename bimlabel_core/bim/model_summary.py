"""What a model holds: counts per class and category, elements without geometry, extent in metres."""

from __future__ import annotations

from collections import Counter

from bimlabel_core.bim.ifc_model import BimModel


def summarise_model(model: BimModel) -> dict:
    """The `bimlabel inspect --json` object (see CONTRACT.md); keys sorted, counts as ints."""
    classes = model.column("ifc_class")
    statuses = model.column("geometry_status")
    categories = model.column("category")
    with_geometry = [s == "ok" for s in statuses]
    by_class = Counter(c for c, ok in zip(classes, with_geometry, strict=True) if ok)
    by_category = Counter(
        (cat or "unmapped") for cat, ok in zip(categories, with_geometry, strict=True) if ok
    )
    no_triangles = Counter(
        c for c, s in zip(classes, statuses, strict=True) if s.startswith("representation gave no triangles")
    )
    no_rep = Counter(c for c, s in zip(classes, statuses, strict=True) if s == "no representation")
    return {
        "files": list(model.source_files),
        "elements": sum(by_class.values()),
        "elements_total": model.num_elements,
        "triangles": int(len(model.faces)),
        "by_class": dict(sorted(by_class.items())),
        "by_category": dict(sorted(by_category.items())),
        "without_geometry": sum(no_triangles.values()),
        "without_geometry_by_class": dict(sorted(no_triangles.items())),
        "without_representation": sum(no_rep.values()),
        "without_representation_by_class": dict(sorted(no_rep.items())),
        "bbox_m": model.bbox_m().round(6).tolist(),
        "warnings": list(model.warnings),
    }


def format_summary(summary: dict) -> str:
    """A short human-readable table of a summarise_model() result."""
    (x0, y0, z0), (x1, y1, z1) = summary["bbox_m"]
    lines = [
        f"files: {', '.join(summary['files'])}",
        f"elements with geometry: {summary['elements']} of {summary['elements_total']} physical "
        f"({summary['triangles']} triangles)",
        f"extent: {x1 - x0:.2f} x {y1 - y0:.2f} x {z1 - z0:.2f} m",
        "by category: " + ", ".join(f"{k} {v}" for k, v in summary["by_category"].items()),
        "by class:",
        *(f"  {k:32s} {v:6d}" for k, v in summary["by_class"].items()),
    ]
    if summary["without_geometry"]:
        lines.append("representation but no triangles: " + ", ".join(
            f"{k} {v}" for k, v in summary["without_geometry_by_class"].items()))
    if summary["without_representation"]:
        lines.append("no representation: " + ", ".join(
            f"{k} {v}" for k, v in summary["without_representation_by_class"].items()))
    if summary["warnings"]:
        lines.append(f"warnings: {len(summary['warnings'])} (first: {summary['warnings'][0]})")
    return "\n".join(lines)
