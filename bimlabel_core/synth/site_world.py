"""The world a realistic synthetic site's photos show, beside the model that labels them (#23).

The labelling model is the design (frame_building). The world is the same building as built, with
the same GlobalIds, plus what the model does not hold:
- construction deviations: some elements moved by 1-5 cm or turned by a fraction of a degree, a wall
  built to part height, a few due elements missing;
- unmodelled occluders: a crane (mast and boom), vehicles, people, stacked material, a fence and trees,
  as IfcBuildingElementProxy boxes, a category no rule maps, so that labelling the world (the truth
  site) lets them occlude without labelling them.
The photos are rendered from the world; labels from the design with the true poses are the naive labels,
labels from the world with the true poses the truth to validate them against.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building

OCCLUDER_BGR: dict[str, tuple[int, int, int]] = {
    "Crane": (20, 180, 230), "Truck": (40, 60, 200), "Van": (210, 210, 215), "Worker": (30, 140, 250),
    "Material": (60, 110, 150), "Fence": (150, 160, 160), "Tree trunk": (40, 60, 90), "Tree crown": (50, 130, 60),
}
"""Base colour of each kind of occluder (by the start of its name), BGR."""


@dataclass(frozen=True)
class WorldSettings:
    """What the world adds to the design, seeded."""

    moved_fraction: float = 0.2
    """Share of the elements moved by 1 to 5 cm in x and y."""
    turned_fraction: float = 0.05
    """Share of the elements turned about their vertical edge by up to 0.5 degrees."""
    part_height_walls: tuple[str, ...] = ("W1-west",)
    """Walls built to part height (half to four fifths of it)."""
    missing: tuple[str, ...] = ("C1-10", "B1-1")
    """Due elements not built at all."""
    occluders: bool = True
    seed: int = 3


@dataclass
class DeviatingBuilder(ModelBuilder):
    """A ModelBuilder that builds the world's version of each element: the design's GlobalId, moved,
    turned, cut to part height or left out as WorldSettings say."""

    guids: dict[str, str] = field(default_factory=dict)
    settings: WorldSettings = field(default_factory=WorldSettings)
    rng: Any = None
    deviations: dict[str, str] = field(default_factory=dict)
    """Element name -> what was done to it (the realistic site's record)."""

    def box(self, ifc_class, name, min_corner_m, size_m, predefined_type=None, contained=True):
        if name in self.settings.missing:
            self.deviations[name] = "missing"
            return None
        corner, size = np.asarray(min_corner_m, float).copy(), np.asarray(size_m, float).copy()
        turn_rad = 0.0
        draw = self.rng.random(2)
        if name in self.guids and draw[0] < self.settings.moved_fraction:
            shift = self.rng.uniform(0.01, 0.05) * np.exp(1j * self.rng.uniform(0, 2 * np.pi))
            corner[:2] += (shift.real, shift.imag)
            self.deviations[name] = f"moved {abs(shift) * 100:.1f} cm"
        elif name in self.guids and draw[1] < self.settings.turned_fraction:
            turn_rad = np.radians(self.rng.uniform(-0.5, 0.5))
            self.deviations[name] = f"turned {np.degrees(turn_rad):.2f} deg"
        if name in self.settings.part_height_walls:
            size[2] *= self.rng.uniform(0.5, 0.8)
            self.deviations[name] = f"built to {size[2]:.2f} m"
        self._turn_rad = turn_rad
        element = super().box(ifc_class, name, corner, size, predefined_type, contained)
        if name in self.guids:
            element.GlobalId = self.guids[name]
        return element

    def opening(self, host, min_corner_m, size_m):
        return None if host is None else super().opening(host, min_corner_m, size_m)

    def _place_box(self, element, min_corner_m, size_m) -> None:
        turn = getattr(self, "_turn_rad", 0.0)
        super()._place_box(element, min_corner_m, size_m)
        if turn:
            import ifcopenshell.api
            import ifcopenshell.util.placement

            matrix = ifcopenshell.util.placement.get_local_placement(element.ObjectPlacement)
            c, s = np.cos(turn), np.sin(turn)
            rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            matrix = matrix.copy()
            matrix[:3, :3] = rotation @ matrix[:3, :3]
            ifcopenshell.api.run("geometry.edit_object_placement", self.file, product=element, matrix=matrix,
                                 is_si=True)


def design_guids(builder: ModelBuilder) -> dict[str, str]:
    """Name -> GlobalId of the design's named elements (openings aside: they are not labelled)."""
    return {e.Name: e.GlobalId for e in builder.file.by_type("IfcElement")
            if e.Name and not e.is_a("IfcOpeningElement")}


def world_building(guids: dict[str, str], settings: WorldSettings = WorldSettings()) -> DeviatingBuilder:
    """The world: frame_building as built, then the occluders around it."""
    base = ModelBuilder.new()
    builder = DeviatingBuilder(base.file, base.body, base.storey, guids=dict(guids), settings=settings,
                               rng=np.random.default_rng(settings.seed))
    frame_building(builder)
    if settings.occluders:
        add_occluders(builder)
    return builder


def add_occluders(builder: ModelBuilder, width_m: float = 15.0, depth_m: float = 10.0) -> None:
    """A crane, vehicles, workers, stacked material, a fence and trees around a building of the given
    footprint (x 0..width, y 0..depth), between it and cameras circling it at 18 m from its centre."""
    proxy = "IfcBuildingElementProxy"
    cx, cy = width_m / 2, depth_m / 2
    builder.box(proxy, "Crane mast", (width_m + 3.0, cy - 0.8, 0.0), (1.6, 1.6, 22.0))
    builder.box(proxy, "Crane boom", (width_m + 3.0 - 18.0, cy - 0.5, 21.0), (24.0, 1.0, 1.2))
    builder.box(proxy, "Truck", (2.0, -7.5, 0.0), (6.5, 2.4, 3.0))
    builder.box(proxy, "Van", (-7.0, cy + 1.0, 0.0), (2.0, 4.8, 2.2))
    for k, (x, y) in enumerate([(1.0, -2.0), (6.5, -1.8), (11.0, -2.6), (-2.2, 3.0), (16.5, 7.0), (8.0, 12.0)]):
        builder.box(proxy, f"Worker {k}", (x, y, 0.0), (0.5, 0.4, 1.8))
    for k, (x, y) in enumerate([(9.0, -4.0), (-3.5, 7.5), (13.0, 12.5)]):
        builder.box(proxy, f"Material stack {k}", (x, y, 0.0), (2.2, 1.2, 0.9 + 0.3 * k))
    fence_y = depth_m + 5.0
    for k in range(9):  # posts and two rails along the north side
        builder.box(proxy, f"Fence post {k}", (-3.0 + 2.6 * k, fence_y, 0.0), (0.1, 0.1, 2.0))
    for k, z in enumerate((0.9, 1.9)):
        builder.box(proxy, f"Fence rail {k}", (-3.0, fence_y, z), (2.6 * 8 + 0.1, 0.06, 0.08))
    for k, (x, y) in enumerate([(-6.0, -5.0), (cx + 12.0, cy - 9.0)]):
        builder.box(proxy, f"Tree trunk {k}", (x, y, 0.0), (0.35, 0.35, 3.2))
        builder.box(proxy, f"Tree crown {k}", (x - 1.4, y - 1.4, 3.0), (3.2, 3.2, 3.0))


def occluder_colours(names: list[str]) -> np.ndarray | None:
    """(n, 3) BGR per element for the occluders among `names`, NaN for the others."""
    out = np.full((len(names), 3), np.nan)
    for k, name in enumerate(names):
        for prefix, bgr in OCCLUDER_BGR.items():
            if name.startswith(prefix):
                out[k] = bgr
    return out
