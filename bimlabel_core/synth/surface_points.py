"""The sparse points a perfect SfM would give of a synthetic site: samples of the scene's surfaces (the
world as built, occluders included), each with the photos that see it, for a reconstruction written
with the true poses (demo_site.write_reconstruction), where no SfM ran."""

from __future__ import annotations

import numpy as np

from bimlabel_core.cameras.camera_models import Camera, world_to_pixels
from bimlabel_core.cameras.poses import ImagePose
from bimlabel_core.fourd.detection import render_depth_maps, surface_samples

DEPTH_TOLERANCE_M = 0.02
"""A sample is seen where it lies this close to the rendered surface of its pixel (or nearer)."""


def seen_surface_points(model, camera: Camera, names: list[str], poses: list[np.ndarray], spacing_m: float = 0.25,
                        min_views: int = 3, seed: int = 0) -> tuple[np.ndarray, list[list[tuple[int, np.ndarray]]]]:
    """Surface samples about spacing_m apart that at least min_views photos see.

    Returns
    -------
    xyz : (n, 3) float64, world frame, metres
    views : per point, [(photo index, (2,) pixel)] of the photos that see it
    """
    images = [ImagePose(name, camera, pose) for name, pose in zip(names, poses, strict=True)]
    samples, normals, _ = surface_samples(model.vertices_m, model.faces, model.face_element, spacing_m, seed)
    depth = render_depth_maps(model.vertices_m, model.faces, model.face_element, images)
    seen = np.zeros((len(images), len(samples)), bool)
    pixels = np.zeros((len(images), len(samples), 2))
    for k, image in enumerate(images):
        px = world_to_pixels(camera, image.cam_from_world, samples)
        ok = np.isfinite(px).all(axis=1)
        ok[ok] = (px[ok, 0] >= 0) & (px[ok, 1] >= 0) & (px[ok, 0] < camera.width) & (px[ok, 1] < camera.height)
        ok &= np.einsum("sd,sd->s", normals, image.center_world - samples) > 0
        idx = np.flatnonzero(ok)
        z = samples[idx] @ image.cam_from_world[2, :3] + image.cam_from_world[2, 3]
        front = depth[image.name][px[idx, 1].astype(np.int64), px[idx, 0].astype(np.int64)]
        seen[k, idx[z <= front + DEPTH_TOLERANCE_M]] = True
        pixels[k] = px
    keep = np.flatnonzero(seen.sum(axis=0) >= min_views)
    views = [[(int(k), pixels[k, p]) for k in np.flatnonzero(seen[:, p])] for p in keep]
    return samples[keep], views
