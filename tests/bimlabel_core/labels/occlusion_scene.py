"""A scene whose photos are ray-cast exactly, for the occlusion tests: a textured wall (the BIM's one
element) at z = WALL_Z_M, and in front of it a textured plate the BIM does not hold (the occluder), seen
by pinhole cameras on a line parallel to the wall, all looking along +z."""

from __future__ import annotations

import numpy as np

from bimlabel_core.cameras.camera_models import Camera

WALL_Z_M = 10.0
PLATE_Z_M = 7.0
PLATE_X_M, PLATE_Y_M = (-0.8, 0.4), (-0.6, 0.6)
"""The occluder's extent, metres."""
WIDTH, HEIGHT, FOCAL_PX = 320, 240, 300.0


def camera() -> Camera:
    return Camera("PINHOLE", WIDTH, HEIGHT, np.array([FOCAL_PX, FOCAL_PX, WIDTH / 2, HEIGHT / 2]))


def cam_from_world(x_m: float) -> np.ndarray:
    """A camera at (x_m, 0, 0) looking along +z (no rotation)."""
    return np.column_stack([np.eye(3), [-x_m, 0.0, 0.0]])


def _texture(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """A smooth random texture fixed to the surface (grey levels 30-225), wavelengths 8-60 cm."""
    rng = np.random.default_rng(seed)
    value = np.zeros_like(x)
    for _ in range(12):
        wavelength = rng.uniform(0.08, 0.6)
        angle, phase = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        value += np.sin(2 * np.pi * (np.cos(angle) * x + np.sin(angle) * y) / wavelength + phase)
    return 127.5 + 97.5 * value / np.abs(value).max()


def photo(x_m: float, with_plate: bool = True, gain: float = 1.0) -> dict[str, np.ndarray]:
    """The photo from the camera at x_m: ``image`` (h, w, 3) uint8, the BIM's ``element_index`` (0 on the
    wall, which fills the frame) and ``depth_m``, and the true ``occluded`` pixels (the plate in front)."""
    cols, rows = np.meshgrid(np.arange(WIDTH) + 0.5, np.arange(HEIGHT) + 0.5)
    ray_x, ray_y = (cols - WIDTH / 2) / FOCAL_PX, (rows - HEIGHT / 2) / FOCAL_PX
    wall = _texture(x_m + ray_x * WALL_Z_M, ray_y * WALL_Z_M, seed=1)
    plate_x, plate_y = x_m + ray_x * PLATE_Z_M, ray_y * PLATE_Z_M
    on_plate = with_plate & (plate_x >= PLATE_X_M[0]) & (plate_x <= PLATE_X_M[1]) & (plate_y >= PLATE_Y_M[0]) \
        & (plate_y <= PLATE_Y_M[1])
    grey = np.where(on_plate, _texture(plate_x, plate_y, seed=2), wall) * gain
    image = np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return {"image": image, "element_index": np.zeros((HEIGHT, WIDTH), np.int32),
            "depth_m": np.full((HEIGHT, WIDTH), WALL_Z_M, np.float32), "occluded": on_plate}


def plate_points(step_m: float = 0.1) -> np.ndarray:
    """(n, 3) points on the occluder, world frame."""
    xs = np.arange(PLATE_X_M[0] + step_m / 2, PLATE_X_M[1], step_m)
    ys = np.arange(PLATE_Y_M[0] + step_m / 2, PLATE_Y_M[1], step_m)
    x, y = np.meshgrid(xs, ys)
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, PLATE_Z_M)])


def wall_points(step_m: float = 0.25) -> np.ndarray:
    """(n, 3) points on the wall, world frame."""
    xs = np.arange(-6.0, 6.0, step_m)
    ys = np.arange(-4.0, 4.0, step_m)
    x, y = np.meshgrid(xs, ys)
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, WALL_Z_M)])


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))
