"""Camera trajectories around and inside a model: drone orbits, eye-level walks, interior views.

Poses are cam_from_world (3, 4) float64 in COLMAP's camera convention (x right, y down, z forward);
world z is up.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

PoseArray = npt.NDArray[np.float64]


def look_at(eye_m: npt.ArrayLike, target_m: npt.ArrayLike, up: npt.ArrayLike = (0.0, 0.0, 1.0)) -> PoseArray:
    """cam_from_world (3, 4) of a camera at eye_m looking at target_m, image up along world `up`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye_m, target_m, up))
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm == 0:
        raise ValueError("look_at: eye and target coincide")
    forward /= norm
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`: pick any right vector
        right = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return np.hstack([rotation, (-rotation @ eye)[:, None]])


def orbit(center_m: npt.ArrayLike, radius_m: float, heights_m: list[float], per_ring: int,
          phase: float = 0.0, target_height_m: float | None = None) -> list[PoseArray]:
    """Drone orbits: per_ring cameras on a circle at each height, all looking at the centre."""
    center = np.asarray(center_m, dtype=np.float64)
    target = center.copy()
    if target_height_m is not None:
        target[2] = target_height_m
    poses = []
    for ring, height in enumerate(heights_m):
        for k in range(per_ring):
            angle = phase + 2 * np.pi * (k + 0.5 * (ring % 2)) / per_ring
            eye = center + [radius_m * np.cos(angle), radius_m * np.sin(angle), 0.0]
            eye[2] = height
            poses.append(look_at(eye, target))
    return poses


def interior_views(points_m: list, per_point: int, height_m: float = 1.6,
                   pitch: float = 0.0) -> list[PoseArray]:
    """Cameras standing at each (x, y) point at eye height, turning through per_point headings."""
    poses = []
    for x, y in points_m:
        eye = np.array([x, y, height_m], dtype=np.float64)
        for k in range(per_point):
            angle = 2 * np.pi * k / per_point
            target = eye + [np.cos(angle), np.sin(angle), np.tan(pitch)]
            poses.append(look_at(eye, target))
    return poses


def camera_centre(cam_from_world: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """World position of the camera centre, metres."""
    matrix = np.asarray(cam_from_world, dtype=np.float64)
    return -matrix[:3, :3].T @ matrix[:3, 3]
