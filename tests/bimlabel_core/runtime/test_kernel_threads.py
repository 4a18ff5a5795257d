"""Tests of bimlabel_core.runtime.kernel_threads: one-core kernels give the parallel kernels' outputs, and the
compute slot hands out all cores only to a photo computing alone."""

import threading

import numpy as np
import pytest

from bimlabel_core.render.base import Scene, get_renderer
from bimlabel_core.runtime import kernel_threads
from bimlabel_core.runtime.kernel_threads import PhotoComputeSlots, one_core_per_kernel
from tests.bimlabel_core.render.render_cases import CAMERAS, site_poses


@pytest.fixture(scope="module")
def renderer(schependomlaan_model):
    return get_renderer("numba", Scene.from_model(schependomlaan_model))


def test_one_core_kernels_render_and_count_silhouettes_exactly_as_the_parallel_ones(renderer,
                                                                                    schependomlaan_model):
    for camera, pose in zip(CAMERAS, site_poses(schependomlaan_model, 6, 4)[::2], strict=False):
        parallel = renderer.render(camera, pose)
        elements = sorted(parallel.visible_px)
        full = renderer.full_silhouette_px(camera, pose, elements)
        with one_core_per_kernel():
            alone = renderer.render(camera, pose)
            alone_full = renderer.full_silhouette_px(camera, pose, elements)
        np.testing.assert_array_equal(alone.element_index, parallel.element_index)
        np.testing.assert_array_equal(alone.depth_m, parallel.depth_m)
        assert alone.visible_px == parallel.visible_px and alone_full == full
        assert len(elements) > 3
    from bimlabel_core.render.numba_zbuffer import _render_kernel, _silhouette_kernel

    assert _render_kernel._one_core is not None and _silhouette_kernel._one_core is not None  # they ran


def test_the_one_core_block_restores_the_threads_parallel_kernels_use():
    import numba

    threads = numba.get_num_threads()
    with one_core_per_kernel():
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == threads


def test_photos_share_cores_only_on_few_cores_and_a_thread_safe_layer(monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 2)
    numba.get_num_threads()
    assert kernel_threads.photos_share_cores() == (numba.threading_layer() in ("omp", "tbb"))
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 8)
    assert not kernel_threads.photos_share_cores()


def test_the_one_core_mode_is_per_thread_and_nests():
    seen = {}

    def other():
        seen["other"] = getattr(kernel_threads._THREAD, "one_core", False)

    with one_core_per_kernel():
        with one_core_per_kernel():
            pass
        assert kernel_threads._THREAD.one_core
        thread = threading.Thread(target=other)
        thread.start()
        thread.join()
    assert seen == {"other": False} and not kernel_threads._THREAD.one_core


def test_a_photo_gets_all_cores_only_while_no_other_photo_computes(monkeypatch):
    monkeypatch.setattr(kernel_threads, "photos_share_cores", lambda: True)
    slots = PhotoComputeSlots()
    entered, release, got = threading.Event(), threading.Event(), {}

    def first():
        with slots.slot() as all_cores:
            got["first"] = all_cores
            entered.set()
            release.wait(10)

    thread = threading.Thread(target=first)
    thread.start()
    entered.wait(10)
    with slots.slot() as all_cores:
        got["second"] = all_cores
        got["second_one_core"] = kernel_threads._THREAD.one_core
    release.set()
    thread.join()
    with slots.slot() as all_cores:
        got["third"] = all_cores
    assert got == {"first": True, "second": False, "second_one_core": True, "third": True}


def test_without_sharing_photos_compute_one_at_a_time_with_all_cores(monkeypatch):
    monkeypatch.setattr(kernel_threads, "photos_share_cores", lambda: False)
    slots = PhotoComputeSlots()
    inside, order = threading.Event(), []

    def first():
        with slots.slot() as all_cores:
            inside.set()
            order.append(("first", all_cores))
            threading.Event().wait(0.2)
            order.append(("first done", all_cores))

    thread = threading.Thread(target=first)
    thread.start()
    inside.wait(10)
    with slots.slot() as all_cores:
        order.append(("second", all_cores))
    thread.join()
    assert order == [("first", True), ("first done", True), ("second", True)]


def test_the_photos_of_two_slot_objects_do_not_count_each_other(monkeypatch):
    monkeypatch.setattr(kernel_threads, "photos_share_cores", lambda: True)
    mine, other = PhotoComputeSlots(), PhotoComputeSlots()
    with other.slot() as other_all_cores, mine.slot() as all_cores:
        assert other_all_cores and all_cores
