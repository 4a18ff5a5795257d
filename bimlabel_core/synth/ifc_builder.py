"""Small IFC models built with ifcopenshell.api: boxes, openings, and a concrete frame building.

All sizes given here are metres; the file's length unit may be metres or millimetres (the api converts).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from bimlabel_core.files.atomic_files import write_file_atomically


@dataclass
class ModelBuilder:
    """An IFC file under construction with its body context and one storey."""

    file: object
    body: object
    storey: object

    @classmethod
    def new(cls, schema: str = "IFC4", length_unit: Literal["METRE", "MILLIMETRE"] = "METRE") -> ModelBuilder:
        import ifcopenshell
        import ifcopenshell.api

        run = ifcopenshell.api.run
        file = ifcopenshell.file(schema=schema)
        project = run("root.create_entity", file, ifc_class="IfcProject", name="bimlabel synthetic")
        prefix = "MILLI" if length_unit == "MILLIMETRE" else None
        length = run("unit.add_si_unit", file, unit_type="LENGTHUNIT", prefix=prefix)
        run("unit.assign_unit", file, units=[length])
        model_ctx = run("context.add_context", file, context_type="Model")
        body = run("context.add_context", file, context_type="Model", context_identifier="Body",
                   target_view="MODEL_VIEW", parent=model_ctx)
        site = run("root.create_entity", file, ifc_class="IfcSite", name="Site")
        building = run("root.create_entity", file, ifc_class="IfcBuilding", name="Building")
        storey = run("root.create_entity", file, ifc_class="IfcBuildingStorey", name="Level 0")
        run("aggregate.assign_object", file, products=[site], relating_object=project)
        run("aggregate.assign_object", file, products=[building], relating_object=site)
        run("aggregate.assign_object", file, products=[storey], relating_object=building)
        return cls(file=file, body=body, storey=storey)

    def box(self, ifc_class: str, name: str, min_corner_m, size_m, predefined_type: str | None = None,
            contained: bool = True):
        """An element whose body is an axis-aligned box [min_corner, min_corner + size], metres."""
        import ifcopenshell.api

        run = ifcopenshell.api.run
        kwargs = {"predefined_type": predefined_type} if predefined_type else {}
        element = run("root.create_entity", self.file, ifc_class=ifc_class, name=name, **kwargs)
        self._place_box(element, min_corner_m, size_m)
        if contained:
            run("spatial.assign_container", self.file, products=[element], relating_structure=self.storey)
        return element

    def opening(self, host, min_corner_m, size_m):
        """An IfcOpeningElement box voiding `host`."""
        import ifcopenshell.api

        opening = ifcopenshell.api.run("root.create_entity", self.file, ifc_class="IfcOpeningElement",
                                       name="Opening")
        self._place_box(opening, min_corner_m, size_m)
        ifcopenshell.api.run("feature.add_feature", self.file, feature=opening, element=host)
        return opening

    def _place_box(self, element, min_corner_m, size_m) -> None:
        import ifcopenshell.api

        sx, sy, sz = (float(v) for v in size_m)
        matrix = np.eye(4)
        matrix[:3, 3] = np.asarray(min_corner_m, dtype=float)
        ifcopenshell.api.run("geometry.edit_object_placement", self.file, product=element, matrix=matrix,
                             is_si=True)
        representation = ifcopenshell.api.run(
            "geometry.add_wall_representation", self.file, context=self.body, length=sx, height=sz,
            thickness=sy, offset=0.0,
        )
        ifcopenshell.api.run("geometry.assign_representation", self.file, product=element,
                             representation=representation)

    def write(self, path: str | Path) -> Path:
        return write_file_atomically(path, lambda tmp: self.file.write(str(tmp)))


def frame_building(builder: ModelBuilder, bays: tuple[int, int] = (3, 2), bay_m: float = 5.0,
                   storeys: int = 2, storey_m: float = 3.0) -> dict[str, list]:
    """A concrete frame: columns on a grid, slabs, perimeter walls with window openings, a stair,
    a roof slab and formwork panels around the top storey's columns. Returns elements by category."""
    nx, ny = bays
    col, slab_t, wall_t = 0.4, 0.25, 0.24
    width, depth = nx * bay_m, ny * bay_m
    out: dict[str, list] = {k: [] for k in ("column", "slab", "wall", "stair", "roof", "formwork", "beam")}
    for level in range(storeys):
        z0 = level * storey_m
        out["slab"].append(builder.box("IfcSlab", f"Slab L{level}", (-0.2, -0.2, z0 - slab_t),
                                       (width + 0.4, depth + 0.4, slab_t), predefined_type="FLOOR"))
        for i in range(nx + 1):
            for j in range(ny + 1):
                out["column"].append(builder.box("IfcColumn", f"C{level}-{i}{j}",
                                                 (i * bay_m - col / 2, j * bay_m - col / 2, z0),
                                                 (col, col, storey_m - slab_t)))
        for i in range(nx):
            out["beam"].append(builder.box("IfcBeam", f"B{level}-{i}",
                                           (i * bay_m + col / 2, -0.15, z0 + storey_m - slab_t - 0.4),
                                           (bay_m - col, 0.3, 0.4)))
        wall = builder.box("IfcWall", f"W{level}-north", (0.2, depth - wall_t / 2, z0),
                           (width - 0.4, wall_t, storey_m - slab_t))
        for i in range(nx):
            builder.opening(wall, (i * bay_m + 1.5, depth - 0.5, z0 + 0.9), (2.0, 1.0, 1.2))
        out["wall"].append(wall)
        out["wall"].append(builder.box("IfcWall", f"W{level}-west", (-wall_t / 2, 0.2, z0),
                                       (wall_t, depth - 0.4, storey_m - slab_t)))
    for step in range(8):
        out["stair"].append(builder.box("IfcStairFlight", f"Stair step {step}",
                                        (width - 2.5 + step * 0.28, 1.0, step * 0.35), (0.28, 1.2, 0.35)))
    top = storeys * storey_m
    out["roof"].append(builder.box("IfcSlab", "Roof", (-0.4, -0.4, top - slab_t),
                                   (width + 0.8, depth + 0.8, slab_t), predefined_type="ROOF"))
    for i in range(nx + 1):  # column formwork on the first floor, in front of the south columns
        out["formwork"].append(builder.box("IfcBuildingElementProxy", f"Formwork panel {i}",
                                           (i * bay_m - 0.35, -0.45, storey_m), (0.7, 0.05, 1.8)))
    return out
