"""Tests of bimlabel_core.synth.site_world: the realistic site's world beside its design."""

import dataclasses

import ifcopenshell.util.placement
import numpy as np
import pytest

from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building
from bimlabel_core.synth.site_world import WorldSettings, design_guids, world_building


@pytest.fixture(scope="module")
def design():
    builder = ModelBuilder.new()
    frame_building(builder)
    return builder


def _placements(builder) -> dict[str, np.ndarray]:
    return {e.Name: ifcopenshell.util.placement.get_local_placement(e.ObjectPlacement)
            for e in builder.file.by_type("IfcElement") if e.Name and not e.is_a("IfcOpeningElement")}


def test_the_world_keeps_the_designs_global_ids_and_leaves_out_the_missing(design):
    guids = design_guids(design)
    world = world_building(guids, WorldSettings(occluders=False))
    built = {e.Name: e.GlobalId for e in world.file.by_type("IfcElement") if not e.is_a("IfcOpeningElement")}
    assert set(built) == set(guids) - set(WorldSettings.missing)
    assert all(built[n] == guids[n] for n in built)
    with pytest.raises(ValueError, match="C9-99"):
        world_building(guids, WorldSettings(missing=("C9-99",), occluders=False))


def test_what_happens_to_an_element_depends_only_on_the_seed_and_its_name(design):
    guids = design_guids(design)
    first = world_building(guids, WorldSettings(occluders=False)).deviations
    other = world_building(guids, WorldSettings(missing=("C1-10",), occluders=False)).deviations
    assert {n: d for n, d in first.items() if n != "B1-1"} == other  # B1-1 built now, nothing else changed
    more = world_building(guids, WorldSettings(moved_fraction=0.4, occluders=False)).deviations
    assert {n for n, d in first.items() if d[0].startswith("moved")} <= {n for n, d in more.items()
                                                                         if d[0].startswith("moved")}


def test_moves_and_turns_stay_within_5_cm_and_openings_go_with_their_wall(design):
    guids = design_guids(design)
    settings = WorldSettings(moved_fraction=0.5, turned_fraction=0.5, occluders=False)
    world = world_building(guids, settings)
    before, after = _placements(design), _placements(world)
    for name, what in world.deviations.items():
        if what[0].startswith(("moved", "turned")):
            corner = after[name][:3, 3] - before[name][:3, 3]
            assert 0 < np.linalg.norm(corner[:2]) <= 0.05 + 1e-9 or what[0].startswith("turned"), (name, what)
    walls = {e.Name: e for e in world.file.by_type("IfcWall")}
    for name, wall in walls.items():
        move = after[name] @ np.linalg.inv(before[name])
        for rel in wall.HasOpenings:
            opening = rel.RelatedOpeningElement
            design_wall = next(e for e in design.file.by_type("IfcWall") if e.Name == name)
            design_opening = [r.RelatedOpeningElement for r in design_wall.HasOpenings]
            placed = ifcopenshell.util.placement.get_local_placement(opening.ObjectPlacement)
            expected = [move @ ifcopenshell.util.placement.get_local_placement(o.ObjectPlacement)
                        for o in design_opening]
            assert any(np.allclose(placed, e, atol=1e-9) for e in expected), name
    assert dataclasses.replace(settings).seed == 3
