"""Tests of bimlabel_core.runtime.scratch_buffers and of a rendering into them."""

import numpy as np

from bimlabel_core.render.base import Scene, camera_tables_for, get_renderer, visible_counts
from bimlabel_core.runtime.scratch_buffers import ScratchBuffers
from tests.bimlabel_core.render.render_cases import CAMERAS, site_poses


def test_an_array_is_handed_back_while_its_shape_and_dtype_stay_the_same():
    scratch = ScratchBuffers()
    a = scratch.array("index", (4, 5), np.int32)
    assert a.shape == (4, 5) and a.dtype == np.int32 and a.flags.c_contiguous
    a[:] = 7
    b = scratch.array("index", (4, 5), np.int32)
    assert b is a and (b == 7).all()  # the same memory, left as the last user left it
    assert scratch.array("index", (5, 4), np.int32) is not a
    assert scratch.array("index", (5, 4), np.int64).dtype == np.int64
    assert scratch.array("other", (5, 4), np.int64) is not scratch.array("index", (5, 4), np.int64)
    assert scratch.nbytes == 2 * 5 * 4 * 8


def test_renderings_into_scratch_equal_fresh_ones_and_reuse_its_memory(schependomlaan_model):
    renderer = get_renderer("numba", Scene.from_model(schependomlaan_model))
    scratch = ScratchBuffers()
    poses = site_poses(schependomlaan_model, 4, 2)
    camera = CAMERAS[1]
    first = renderer.render(camera, poses[0], scratch)
    kept = first.element_index.copy(), dict(first.visible_px)
    for pose in poses[1:]:
        into = renderer.render(camera, pose, scratch)
        fresh = renderer.render(camera, pose)
        assert into.element_index is first.element_index  # the same buffer, drawn over
        np.testing.assert_array_equal(into.element_index, fresh.element_index)
        np.testing.assert_array_equal(into.depth_m, fresh.depth_m)
        assert into.visible_px == fresh.visible_px == visible_counts(fresh.element_index)
    np.testing.assert_array_equal(renderer.render(camera, poses[0], scratch).element_index, kept[0])
    assert renderer.render(camera, poses[0], scratch).visible_px == kept[1]


def test_a_render_without_depth_draws_the_same_index_and_keeps_no_depth(schependomlaan_model):
    renderer = get_renderer("numba", Scene.from_model(schependomlaan_model))
    for camera, pose in zip(CAMERAS[:3], site_poses(schependomlaan_model, 4, 2), strict=False):
        full = renderer.render(camera, pose)
        bare = renderer.render(camera, pose, ScratchBuffers(), with_depth=False)
        assert bare.depth_m is None and np.isfinite(full.depth_m[full.element_index >= 0]).all()
        np.testing.assert_array_equal(bare.element_index, full.element_index)
        assert bare.visible_px == full.visible_px


def test_cleared_buffers_and_forgotten_ray_tables_are_made_again_the_same(schependomlaan_model):
    tables = camera_tables_for("numba")
    renderer = get_renderer("numba", Scene.from_model(schependomlaan_model), tables)
    other = get_renderer("numba", Scene.from_model(schependomlaan_model, priority=None), tables)
    scratch = ScratchBuffers()
    camera, pose = CAMERAS[1], site_poses(schependomlaan_model, 4, 2)[0]
    before = renderer.render(camera, pose, scratch).element_index.copy()
    assert scratch.nbytes > 0 and len(tables) == 1
    other.render(camera, pose, ScratchBuffers())
    assert len(tables) == 1  # a second renderer of the same camera builds no tables of its own
    scratch.clear()
    tables.clear()
    assert scratch.nbytes == 0 and len(tables) == 0
    again = renderer.render(camera, pose, scratch).element_index
    np.testing.assert_array_equal(again, before)
    assert scratch.nbytes > 0 and len(tables) == 1
