"""Unmodelled occluders found from the points (labels.occluder_points) and from the neighbouring photos
(labels.multiview_occlusion), on a ray-cast scene whose occluded pixels are known exactly."""

import numpy as np
import pytest

from bimlabel_core.cameras.camera_models import world_to_pixels
from bimlabel_core.labels.multiview_occlusion import View, confirmed_share, photo_consistency
from bimlabel_core.labels.occluder_points import label_scores, occluder_mask, point_evidence
from bimlabel_core.labels.reduced_size import reduction, to_full_size
from bimlabel_core.labels.view_neighbours import view_neighbours
from tests.bimlabel_core.labels.occlusion_scene import (
    HEIGHT,
    WALL_Z_M,
    WIDTH,
    cam_from_world,
    camera,
    iou,
    photo,
    plate_points,
    wall_points,
)


def _view(x_m: float, gain: float = 1.0, with_plate: bool = True, depth: bool = True) -> View:
    shot = photo(x_m, with_plate=with_plate, gain=gain)
    wall_depth = np.full((HEIGHT // 2, WIDTH // 2), WALL_Z_M, np.float32) if depth else None
    return View(shot["image"], 1, camera(), cam_from_world(x_m), wall_depth)


def test_neighbours_see_the_plate_in_front_of_the_wall_as_an_occluder_whatever_their_exposure():
    shot = photo(0.0)
    found = photo_consistency(_view(0.0, depth=False), shot["element_index"], shot["depth_m"],
                              [_view(-1.0, gain=0.8), _view(1.0, gain=1.25)])
    occluded, confirmed = found.occluded(WIDTH, HEIGHT), found.confirmed(WIDTH, HEIGHT)
    assert shot["occluded"].sum() > 2000
    assert iou(occluded, shot["occluded"]) > 0.85
    assert (occluded & ~shot["occluded"]).sum() < 0.01 * (~shot["occluded"]).sum()
    assert not (confirmed & occluded).any()
    assert confirmed[~shot["occluded"]].mean() > 0.8  # the open wall is confirmed


def test_without_an_occluder_nothing_is_taken_out_and_every_view_alike_confirms():
    shot = photo(0.0, with_plate=False)
    found = photo_consistency(_view(0.0, with_plate=False, depth=False), shot["element_index"], shot["depth_m"],
                              [_view(-1.0, with_plate=False), _view(1.0, with_plate=False)])
    assert found.occluded(WIDTH, HEIGHT).sum() < 0.005 * WIDTH * HEIGHT
    assert confirmed_share(found, shot["element_index"], [0])[0] > 0.9


def test_a_neighbour_whose_rendered_surface_hides_the_point_is_not_compared():
    """A neighbour whose depth says another element stands in front of the wall sees nothing to compare:
    with no other neighbour, no pixel is called occluded (nothing could tell)."""
    shot = photo(0.0)
    blocked = _view(1.0)
    blocked = View(blocked.image_bgr, 1, blocked.camera, blocked.cam_from_world,
                   np.full_like(blocked.depth_m, 2.0))  # something rendered 2 m in front of it everywhere
    found = photo_consistency(_view(0.0, depth=False), shot["element_index"], shot["depth_m"], [blocked])
    assert not found.occluded_small.any() and not found.confirmed_small.any()


def _observed(points: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """(n,) bool: the wall points the photo from x = 0 observes (not behind the plate) and every plate point."""
    pixels = world_to_pixels(camera(), cam_from_world(0.0), points)
    inside = np.isfinite(pixels).all(axis=1) & (pixels[:, 0] >= 0) & (pixels[:, 0] < WIDTH) \
        & (pixels[:, 1] >= 0) & (pixels[:, 1] < HEIGHT)
    observed = np.ones(len(points), bool)
    px = pixels[inside].astype(int)
    observed[np.flatnonzero(inside)] = ~occluded[px[:, 1], px[:, 0]] | (points[inside, 2] < WALL_Z_M)
    return observed


def test_points_in_front_of_the_rendered_wall_seed_the_mask_and_points_on_it_confirm():
    shot = photo(0.0)
    points = np.vstack([plate_points(), wall_points()])
    evidence = point_evidence(camera(), cam_from_world(0.0), points, shot["element_index"], shot["depth_m"],
                              seen=_observed(points, shot["occluded"]))
    front = shot["occluded"][evidence.occluder_px[:, 1], evidence.occluder_px[:, 0]]
    assert len(evidence.occluder_px) > 50 and front.all()
    assert len(evidence.surface_px) > 100 and (evidence.surface_element == 0).all()
    hidden = occluder_mask(shot["image"], 1, shot["element_index"], evidence)
    assert iou(hidden, shot["occluded"]) > 0.8
    index = np.where(hidden, -1, shot["element_index"])
    assert 0.8 < label_scores(evidence, index, [0])[0] <= 1.0


def test_wall_points_behind_the_occluder_that_other_photos_see_would_stop_the_mask():
    """Without the photo's own observations, the wall points that other photos see behind the plate
    count as surface: they hold the mask back (which is why the tracks are kept)."""
    shot = photo(0.0)
    points = np.vstack([plate_points(), wall_points()])
    blind = point_evidence(camera(), cam_from_world(0.0), points, shot["element_index"], shot["depth_m"])
    told = point_evidence(camera(), cam_from_world(0.0), points, shot["element_index"], shot["depth_m"],
                          seen=_observed(points, shot["occluded"]))
    assert len(blind.surface_px) > len(told.surface_px)
    assert iou(occluder_mask(shot["image"], 1, shot["element_index"], blind), shot["occluded"]) < \
        iou(occluder_mask(shot["image"], 1, shot["element_index"], told), shot["occluded"])


def test_wall_points_that_this_photo_does_not_observe_do_not_confirm_the_wall():
    shot = photo(0.0)
    points = wall_points()
    seen = np.zeros(len(points), bool)
    evidence = point_evidence(camera(), cam_from_world(0.0), points, shot["element_index"], shot["depth_m"], seen=seen)
    assert len(evidence.surface_px) == 0 and len(evidence.occluder_px) == 0
    assert label_scores(evidence, shot["element_index"], [0]) == {0: None}  # nothing tells


@pytest.mark.parametrize("reduced", [2, 4])
def test_the_mask_grown_on_a_reduced_photo_is_scaled_back_to_the_full_size(reduced):
    import cv2

    shot = photo(0.0)
    points = np.vstack([plate_points(), wall_points()])
    evidence = point_evidence(camera(), cam_from_world(0.0), points, shot["element_index"], shot["depth_m"],
                              seen=_observed(points, shot["occluded"]))
    small = cv2.resize(shot["image"], (-(-WIDTH // reduced), -(-HEIGHT // reduced)), interpolation=cv2.INTER_AREA)
    hidden = occluder_mask(small, reduced, shot["element_index"], evidence)
    assert hidden.shape == (HEIGHT, WIDTH)
    assert iou(hidden, shot["occluded"]) > 0.7
    with pytest.raises(ValueError, match="not 1/3"):
        occluder_mask(small, 3, shot["element_index"], evidence)


@pytest.mark.parametrize("width, height, factor", [(5472, 3648, 8), (1001, 777, 4), (1001, 777, 1)])
def test_a_reduced_mask_scales_back_to_the_pixels_each_reduced_pixel_covers(width, height, factor):
    rng = np.random.default_rng(0)
    for small in ((-(-height // factor), -(-width // factor)), (height // factor, width // factor)):  # JPEG, PNG
        mask = rng.random(small) < 0.3
        full = to_full_size(mask, width, height, factor)
        rows = np.minimum(np.arange(height) // factor, small[0] - 1)
        cols = np.minimum(np.arange(width) // factor, small[1] - 1)
        assert full.shape == (height, width) and np.array_equal(full, mask[np.ix_(rows, cols)])


def test_the_reduction_brings_the_long_side_under_the_limit_in_powers_of_two():
    assert reduction(5472, 3648, 2048) == 4
    assert reduction(1280, 960, 2048) == 1
    assert reduction(20000, 100, 1400) == 8  # JPEG reduces at most 8 times


def test_neighbours_are_the_nearest_photos_looking_the_same_way_with_a_baseline():
    names = ["a", "b", "c", "d", "e"]
    turned = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])  # looking along -z
    poses = [cam_from_world(0.0), cam_from_world(1.0), cam_from_world(3.0), cam_from_world(0.1),
             np.column_stack([turned, [0.0, 0.0, 0.0]])]
    found = view_neighbours(names, poses, 2)
    assert found["a"] == ("b", "c")  # d stands 10 cm away: no parallax; e looks the other way
    assert found["e"] == ()
    assert found["d"] == ("b", "c")
