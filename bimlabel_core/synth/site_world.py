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

import zlib
from dataclasses import dataclass, field

import numpy as np

from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building

OCCLUDER_BGR: dict[str, tuple[int, int, int]] = {
    "Crane": (20, 180, 230), "Truck": (40, 60, 200), "Van": (210, 210, 215), "Worker": (30, 140, 250),
    "Material": (60, 110, 150), "Fence": (150, 160, 160), "Tree trunk": (40, 60, 90), "Tree crown": (50, 130, 60),
}
"""Base colour of each kind of occluder (by the start of its name), BGR."""


MAX_TURN_DEG = 1.0
"""The largest turn of an element (a short one's ends then move less than a centimetre)."""


@dataclass(frozen=True)
class WorldSettings:
    """What the world adds to the design, seeded."""

    moved_fraction: float = 0.2
    """Share of the elements moved by 1 to 5 cm in x and y."""
    turned_fraction: float = 0.05
    """Share of the elements turned about the centre of their footprint, their far ends moving 1 to 5 cm
    (by at most MAX_TURN_DEG)."""
    part_height_walls: tuple[str, ...] = ("W1-west",)
    """Walls built to part height (half to four fifths of it)."""
    missing: tuple[str, ...] = ("C1-10", "B1-1")
    """Due elements not built at all."""
    occluders: bool = True
    """Add the crane, vehicles, workers, material, fence and trees (add_occluders)."""
    seed: int = 3
    """With an element's name, the seed of what happens to it."""


@dataclass
class DeviatingBuilder(ModelBuilder):
    """A ModelBuilder that builds the world's version of each element: the design's GlobalId, moved,
    turned, cut to part height or left out as WorldSettings say. Each element draws from a generator of
    its own (seed and name), so what happens to one does not depend on any other; an opening moves and
    turns with its host."""

    guids: dict[str, str] = field(default_factory=dict)
    settings: WorldSettings = field(default_factory=WorldSettings)
    deviations: dict[str, list[str]] = field(default_factory=dict)
    """Element name -> what was done to it (the realistic site's record)."""
    _moves: dict[int, np.ndarray] = field(default_factory=dict)
    """IFC entity id of a built element -> the (4, 4) world-from-design transform of its placement."""
    _move: np.ndarray = field(default_factory=lambda: np.eye(4))

    def box(self, ifc_class, name, min_corner_m, size_m, predefined_type=None, contained=True):
        if name in self.settings.missing:
            self.deviations.setdefault(name, []).append("missing")
            return None
        corner, size = np.asarray(min_corner_m, float), np.asarray(size_m, float).copy()
        move = np.eye(4)
        if name in self.guids:
            rng = np.random.default_rng([self.settings.seed, zlib.crc32(name.encode())])
            draw, shift_m, direction = rng.random(), rng.uniform(0.01, 0.05), rng.uniform(0, 2 * np.pi)
            far_end_m, sign = rng.uniform(0.01, 0.05), rng.choice([-1.0, 1.0])
            if draw < self.settings.moved_fraction:
                move[:2, 3] = shift_m * np.cos(direction), shift_m * np.sin(direction)
                self.deviations.setdefault(name, []).append(f"moved {shift_m * 100:.1f} cm")
            elif draw < self.settings.moved_fraction + self.settings.turned_fraction:
                # about the centre of its footprint, its far ends moving 1 to 5 cm, by at most a degree
                half_m = 0.5 * max(size[0], size[1])
                angle = sign * min(far_end_m / half_m, np.radians(MAX_TURN_DEG))
                far_end_m = abs(angle) * half_m
                centre = corner[:2] + size[:2] / 2
                c, s = np.cos(angle), np.sin(angle)
                move[:2, :2] = [[c, -s], [s, c]]
                move[:2, 3] = centre - move[:2, :2] @ centre
                self.deviations.setdefault(name, []).append(f"turned {np.degrees(angle):.3f} deg, far ends "
                                                            f"{far_end_m * 100:.1f} cm")
        if name in self.settings.part_height_walls:
            rng = np.random.default_rng([self.settings.seed, zlib.crc32(name.encode()), 1])
            size[2] *= rng.uniform(0.5, 0.8)
            self.deviations.setdefault(name, []).append(f"built to {size[2]:.2f} m")
        self._move = move
        try:
            element = super().box(ifc_class, name, corner, size, predefined_type, contained)
        finally:
            self._move = np.eye(4)
        self._moves[element.id()] = move
        if name in self.guids:
            element.GlobalId = self.guids[name]
        return element

    def opening(self, host, min_corner_m, size_m):
        if host is None:
            return None
        self._move = self._moves.get(host.id(), np.eye(4))
        try:
            return super().opening(host, min_corner_m, size_m)
        finally:
            self._move = np.eye(4)

    def _place_box(self, element, min_corner_m, size_m) -> None:
        super()._place_box(element, min_corner_m, size_m)
        if not np.array_equal(self._move, np.eye(4)):
            import ifcopenshell.api
            import ifcopenshell.util.placement

            matrix = self._move @ ifcopenshell.util.placement.get_local_placement(element.ObjectPlacement)
            ifcopenshell.api.run("geometry.edit_object_placement", self.file, product=element, matrix=matrix,
                                 is_si=True)


def design_guids(builder: ModelBuilder) -> dict[str, str]:
    """Name -> GlobalId of the design's named elements (openings aside: they are not labelled); a name
    given twice is an error (the world would give two elements one GlobalId)."""
    elements = [e for e in builder.file.by_type("IfcElement") if e.Name and not e.is_a("IfcOpeningElement")]
    guids = {e.Name: e.GlobalId for e in elements}
    if len(guids) != len(elements):
        raise ValueError("design_guids: two elements of the design share a name")
    return guids


def world_building(guids: dict[str, str], settings: WorldSettings = WorldSettings()) -> DeviatingBuilder:
    """The world: frame_building as built, then the occluders around it."""
    base = ModelBuilder.new()
    builder = DeviatingBuilder(base.file, base.body, base.storey, guids=dict(guids), settings=settings)
    frame_building(builder)
    unknown = sorted(set(settings.missing + settings.part_height_walls) - set(guids))
    if unknown:
        raise ValueError(f"WorldSettings name elements the design does not have: {', '.join(unknown)}")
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


def occluder_colours(names: list[str]) -> np.ndarray:
    """(n, 3) BGR per element for the occluders among `names`, NaN for the others."""
    out = np.full((len(names), 3), np.nan)
    for k, name in enumerate(names):
        for prefix, bgr in OCCLUDER_BGR.items():
            if name.startswith(prefix):
                out[k] = bgr
    return out
