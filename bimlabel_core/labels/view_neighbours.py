"""The photos of an observation that look at what a photo looks at from a little aside: the views that
``[labels] occlusion = "multiview"`` compares each photo with."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MAX_AXIS_ANGLE_DEG = 50.0
"""A neighbour's optical axis is at most this far from the photo's."""
MIN_BASELINE_M = 0.3
"""A neighbour stands at least this far from the photo's centre (without a baseline there is no parallax:
an occluder looks the same from both)."""


def view_neighbours(names: Sequence[str], cam_from_world: Sequence[np.ndarray], count: int
                    ) -> dict[str, tuple[str, ...]]:
    """Per photo, up to ``count`` other photos, nearest camera centre first, whose optical axis is within
    MAX_AXIS_ANGLE_DEG of its own and whose centre is at least MIN_BASELINE_M away; ties by name.

    cam_from_world: each photo's (3, 4) pose in one metric frame.
    """
    poses = np.asarray(cam_from_world, np.float64).reshape(-1, 3, 4)
    if len(poses) != len(names):
        raise ValueError(f"view_neighbours: {len(names)} names for {len(poses)} poses")
    rotation, translation = poses[:, :, :3], poses[:, :, 3]
    centres = -np.einsum("nji,nj->ni", rotation, translation)
    axes = rotation[:, 2, :]  # the camera's z axis in the world frame
    order = np.argsort(np.asarray(names, dtype=object), kind="stable")
    cos_limit = np.cos(np.radians(MAX_AXIS_ANGLE_DEG))
    neighbours = {}
    for i, name in enumerate(names):
        distance = np.linalg.norm(centres - centres[i], axis=1)
        ok = (axes @ axes[i] >= cos_limit) & (distance >= MIN_BASELINE_M)
        ok[i] = False
        candidates = [j for j in order if ok[j]]
        candidates.sort(key=lambda j: distance[j])  # stable: equal distances keep name order
        neighbours[name] = tuple(names[j] for j in candidates[:count])
    return neighbours
