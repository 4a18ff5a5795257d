"""Unmodelled occluders found by comparing a photo with its neighbours (``[labels] occlusion = "multiview"``).

Each element pixel of a photo is taken along its ray to the rendered BIM surface and from there into
the neighbouring photos (labels.view_neighbours). Where the photo shows that surface, a neighbour that
sees the same surface point shows the same patch (normalised cross-correlation, which ignores exposure);
where something the BIM does not hold stands in front of it, the neighbours look past it at another
place, by parallax, and the patches differ. A pixel is occluded when at least one neighbour sees its
point and none agrees; it is confirmed when one agrees. The comparison runs on the photos decoded at
reduced size (JPEG decodes them at a fraction of the cost).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.camera_models import Camera, grid_rays, world_to_pixels
from bimlabel_core.labels.reduced_size import check_reduced, sampled_pixels, to_full_size


@dataclass(frozen=True)
class MultiviewSettings:
    """How photos are compared."""

    neighbours: int = 4
    """Photos each photo is compared with."""
    window_px: int = 5
    """Side of the compared patches, pixels of the reduced photo."""
    min_ncc: float = 0.6
    """Patches agree when their normalised cross-correlation is at least this ..."""
    flat_std: float = 1.5
    """... or, where both are flatter than this standard deviation (grey levels, where correlation means
    nothing), when their means (exposure matched) differ by at most max_flat_difference."""
    max_flat_difference: float = 12.0
    max_obliquity: float = 2.0
    """A neighbour is compared at a pixel only where it sees the surface at most this many times more
    obliquely (or more squarely) than the photo, by the ratio of the cosines of the viewing angles to the
    surface normal: patches under a strong foreshortening disagree wherever they come from."""
    blur_sigma_px: float = 0.7
    """Both photos are smoothed by a Gaussian of this sigma (reduced pixels) before they are compared, so
    that the shift of a few pixels that an element built a few centimetres off the model makes between
    the views leaves the patches alike."""
    depth_step_m: float = 0.04
    depth_steps: int = 0
    """The surface is also tried this many steps of depth_step_m in front of and behind the rendered depth
    (the best match counts): an element built a few centimetres from the model still matches, while an
    occluder stands much further in front."""
    min_views: int = 2
    """A pixel is taken as occluded only where at least this many neighbours see its surface point (one
    that sees it at a grazing angle alone disagrees too often), or all of them do where fewer see it."""
    close_px: int = 9
    """Holes in an occluded region up to about this size (reduced pixels) are closed: an occluder's flat
    parts agree by chance."""
    min_region_fraction: float = 2e-4
    """Occluded regions smaller than this share of the photo are noise, not an occluder."""
    work_px: int = 800
    """The photos are decoded at 1/2, 1/4 or 1/8 size until the long side is at most this."""
    depth_px: int = 400
    """The neighbours' depth (which surface points they see) is rendered with the long side at most this."""
    hidden_margin_m: float = 0.05
    """A neighbour sees a surface point when it lies at most this (plus 1% of its depth) behind the
    neighbour's rendered surface."""


@dataclass(frozen=True)
class View:
    """A photo as the comparison needs it."""

    image_bgr: npt.NDArray[np.uint8]
    """Decoded at 1/factor of its size."""
    factor: int
    camera: Camera
    cam_from_world: npt.NDArray[np.float64]
    depth_m: npt.NDArray[np.float32] | None = None
    """A neighbour's rendered camera-frame depth at a reduced size (inf: no element; camera_models.rescaled
    to its shape): a surface point it does not see (another element stands in front) is not compared
    there. None: not checked."""


@dataclass(frozen=True)
class Consistency:
    """What the neighbours say about one photo's element pixels, on its reduced grid."""

    occluded_small: npt.NDArray[np.bool_]
    """(h / f, w / f) element pixels that a neighbour sees and none agrees with."""
    confirmed_small: npt.NDArray[np.bool_]
    """(h / f, w / f) element pixels that at least one neighbour agrees with."""
    factor: int
    """f: the reduced pixel (i, j) stands for the full-size pixels (i f .., j f ..)."""

    def occluded(self, width: int, height: int) -> npt.NDArray[np.bool_]:
        """(height, width) the occluded pixels at full size (element pixels or not: the caller's index
        says which are elements)."""
        return to_full_size(self.occluded_small, width, height, self.factor)

    def confirmed(self, width: int, height: int) -> npt.NDArray[np.bool_]:
        """(height, width) the confirmed pixels at full size."""
        return to_full_size(self.confirmed_small, width, height, self.factor)


def _grey(image_bgr: npt.NDArray[np.uint8], sigma_px: float = 0.0) -> npt.NDArray[np.float32]:
    import cv2

    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return cv2.GaussianBlur(grey, (0, 0), sigma_px) if sigma_px > 0 else grey


def _small_grid(size_px: int, small: int, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """(full-size pixel index sampled, pixel position of the reduced pixel's centre) per reduced pixel."""
    return sampled_pixels(size_px, small, factor), (np.arange(small) + 0.5) * factor


def photo_consistency(view: View, element_index: npt.NDArray[np.int32], depth_m: npt.NDArray[np.float32],
                      neighbours: list[View], settings: MultiviewSettings = MultiviewSettings()) -> Consistency:
    """The occluded and the confirmed element pixels of ``view`` (its element_index and camera-frame
    depth_m at full size), from its ``neighbours``."""
    import cv2

    height, width = element_index.shape
    small_h, small_w = view.image_bgr.shape[:2]
    check_reduced(view.image_bgr.shape, width, height, view.factor)
    rows, rows_px = _small_grid(height, small_h, view.factor)
    cols, cols_px = _small_grid(width, small_w, view.factor)
    index_small = element_index[np.ix_(rows, cols)]
    on_element = index_small >= 0
    kernel = np.ones((settings.window_px, settings.window_px), np.uint8)
    as_float = index_small.astype(np.float32)  # exact for element numbers below 2**24
    uniform = on_element & (cv2.erode(as_float, kernel) == cv2.dilate(as_float, kernel))
    depth = depth_m[np.ix_(rows, cols)].astype(np.float64)
    rays = grid_rays(view.camera, cols_px, rows_px)
    where = np.flatnonzero(on_element & np.isfinite(depth) & np.isfinite(rays).all(axis=2))
    d = depth.reshape(-1)[where]
    pose = view.cam_from_world
    centre = -pose[:, :3].T @ pose[:, 3]
    normals_world = _normals(rays, depth, small_h, small_w)[where] @ pose[:, :3]
    grey = _grey(view.image_bgr, settings.blur_sigma_px)
    window = (settings.window_px, settings.window_px)
    mean_i = cv2.boxFilter(grey, -1, window)
    var_i = np.maximum(cv2.boxFilter(grey * grey, -1, window) - mean_i * mean_i, 0)
    patches = _Patches(grey, mean_i, var_i, window, uniform, settings)
    seen = np.zeros((small_h, small_w), np.int32)
    agreed = np.zeros((small_h, small_w), bool)
    offsets = settings.depth_step_m * np.arange(-settings.depth_steps, settings.depth_steps + 1)
    for other in neighbours:
        grey_j = _grey(other.image_bgr, settings.blur_sigma_px)
        for offset in sorted(offsets, key=abs):  # the rendered depth first: it decides what the neighbour sees
            z = d + offset
            points_cam = np.column_stack([rays.reshape(-1, 2)[where] * z[:, None], z])
            points_world = (points_cam - pose[:, 3]) @ pose[:, :3]
            valid, alike = patches.compare(other, grey_j, points_world, where, normals_world,
                                           _cosines(normals_world, centre - points_world))
            if offset == 0:
                seen += valid
            agreed |= valid & alike
    needed = min(settings.min_views, max(len(neighbours), 1))
    occluded = ((seen >= needed) & ~agreed).astype(np.uint8)
    occluded = cv2.morphologyEx(occluded, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    if settings.close_px > 1:
        occluded = cv2.morphologyEx(occluded, cv2.MORPH_CLOSE, np.ones((settings.close_px, settings.close_px),
                                                                      np.uint8)) & on_element
    count, labels, stats, _ = cv2.connectedComponentsWithStats(occluded, connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= settings.min_region_fraction * small_h * small_w
    big[0] = False
    occluded_small = big[labels]
    # pixels no patch compared (a window across an element's edge) take the state of an occluded neighbour
    occluded_small |= (cv2.dilate(occluded_small.astype(np.uint8), kernel) > 0) & on_element & (seen == 0)
    return Consistency(occluded_small & on_element, agreed & ~occluded_small & on_element, view.factor)


class _Patches:
    """The photo's patches, compared with a neighbour's at given surface points."""

    def __init__(self, grey, mean_i, var_i, window, uniform, settings: MultiviewSettings):
        self.grey, self.mean_i, self.var_i, self.window = grey, mean_i, var_i, window
        self.uniform, self.settings = uniform, settings

    def compare(self, other: View, grey_j, points_world, where, normals_world, cos_here
                ) -> tuple[np.ndarray, np.ndarray]:
        """(valid, alike) per reduced pixel: the neighbour sees the point squarely enough, and its patch
        there is like the photo's."""
        import cv2

        settings, window = self.settings, self.window
        small_h, small_w = self.grey.shape
        pixels = world_to_pixels(other.camera, other.cam_from_world, points_world)
        ok = np.isfinite(pixels).all(axis=1)
        if other.depth_m is not None:
            ok &= _visible(other, pixels, points_world, settings)
        cos_there = _cosines(normals_world, -other.cam_from_world[:, :3].T @ other.cam_from_world[:, 3] - points_world)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = cos_there / cos_here
        ok &= (ratio <= settings.max_obliquity) & (ratio >= 1 / settings.max_obliquity)
        map_x = np.full(small_h * small_w, -1e6, np.float32)
        map_y = np.full(small_h * small_w, -1e6, np.float32)
        map_x[where[ok]] = pixels[ok, 0] / other.factor - 0.5
        map_y[where[ok]] = pixels[ok, 1] / other.factor - 0.5
        map_x, map_y = map_x.reshape(small_h, small_w), map_y.reshape(small_h, small_w)
        warped = cv2.remap(grey_j, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        inside = cv2.remap(np.ones(grey_j.shape, np.float32), map_x, map_y, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = (cv2.boxFilter(inside, -1, window) > 0.999) & self.uniform
        mean_i, var_i = self.mean_i, self.var_i
        mean_j = cv2.boxFilter(warped, -1, window)
        var_j = np.maximum(cv2.boxFilter(warped * warped, -1, window) - mean_j * mean_j, 0)
        cov = cv2.boxFilter(self.grey * warped, -1, window) - mean_i * mean_j
        ncc = cov / np.sqrt(var_i * var_j + 1e-6)
        both = valid & (var_i > 0)
        gain = float(np.median(mean_i[both]) / max(np.median(mean_j[both]), 1e-6)) if both.any() else 1.0
        flat = (var_i < settings.flat_std ** 2) & (var_j * gain * gain < settings.flat_std ** 2)
        alike = np.where(flat, np.abs(mean_i - gain * mean_j) <= settings.max_flat_difference,
                         ncc >= settings.min_ncc)
        return valid, alike


def _normals(rays: np.ndarray, depth: np.ndarray, small_h: int, small_w: int) -> np.ndarray:
    """(h w, 3) unit surface normals in the camera frame from the depth of neighbouring pixels (NaN where
    a neighbour has no surface)."""
    with np.errstate(invalid="ignore", divide="ignore"):  # inf depth (no surface) gives NaN normals
        points = np.concatenate([rays * depth[..., None], depth[..., None]], axis=2)
        du = np.full_like(points, np.nan)
        dv = np.full_like(points, np.nan)
        du[:, 1:-1] = points[:, 2:] - points[:, :-2]
        dv[1:-1] = points[2:] - points[:-2]
        normal = np.cross(du, dv)
        normal /= np.linalg.norm(normal, axis=2, keepdims=True)
    return normal.reshape(small_h * small_w, 3)


def _cosines(normals: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """|cos| of the angle between each normal and the direction to a camera."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(np.einsum("nd,nd->n", normals, towards)) / np.linalg.norm(towards, axis=1)


def _visible(other: View, pixels: np.ndarray, points_world: np.ndarray, settings: MultiviewSettings) -> np.ndarray:
    """(n,) bool: the points that ``other`` sees (none of its rendered surfaces in front of them)."""
    depth_h, depth_w = other.depth_m.shape
    scale_x, scale_y = depth_w / other.camera.width, depth_h / other.camera.height
    cols = np.floor(np.clip(np.nan_to_num(pixels[:, 0] * scale_x, nan=-1), -1, depth_w)).astype(np.int64)
    rows = np.floor(np.clip(np.nan_to_num(pixels[:, 1] * scale_y, nan=-1), -1, depth_h)).astype(np.int64)
    inside = (cols >= 0) & (cols < depth_w) & (rows >= 0) & (rows < depth_h)
    z = points_world @ other.cam_from_world[2, :3] + other.cam_from_world[2, 3]
    front = np.full(len(z), np.inf)
    front[inside] = other.depth_m[rows[inside], cols[inside]]
    return inside & (z <= front + settings.hidden_margin_m + 0.01 * np.abs(z))


def confirmed_share(consistency: Consistency, element_index: npt.NDArray[np.int32], elements) -> dict[int, float]:
    """Per element: the share of its pixels in element_index (full size, occluded pixels taken out) that
    another view confirms (its score), counted on the reduced grid."""
    height, width = element_index.shape
    small_h, small_w = consistency.confirmed_small.shape
    rows = sampled_pixels(height, small_h, consistency.factor)
    cols = sampled_pixels(width, small_w, consistency.factor)
    index = element_index[np.ix_(rows, cols)]
    size = max([int(index.max()) + 1 if index.size else 0, *(int(e) + 1 for e in elements)])
    total = np.bincount(index[index >= 0], minlength=size)
    good = np.bincount(index[consistency.confirmed_small & (index >= 0)], minlength=size)
    return {int(e): round(float(good[e]) / int(total[e]), 4) if total[e] else 0.0 for e in elements}
