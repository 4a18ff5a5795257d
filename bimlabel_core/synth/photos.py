"""Photo-like JPEGs of a model: solid texture at each pixel's surface point, per-category base colours,
a sun, a textured ground and a sky, through the camera's own lens model (distortion included, since
the exact renderer casts each pixel's true ray)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bimlabel_core.cameras.camera_models import Camera, pixel_grid_rays
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.render.base import Scene, pose_matrix
from bimlabel_core.render.numba_zbuffer import NumbaRenderer
from bimlabel_core.synth.texture import OCTAVES_M, solid_noise

CATEGORY_BGR: dict[str, tuple[int, int, int]] = {
    "column": (178, 176, 170), "wall": (96, 120, 178), "slab": (190, 188, 182), "roof": (70, 72, 140),
    "stair": (150, 165, 175), "beam": (135, 150, 165), "formwork": (40, 140, 215),
    "scaffolding": (30, 200, 230), "": (160, 160, 160),
}
"""Base colour per label category ("" = unmapped), BGR."""
GROUND_BGR = (95, 120, 125)


@dataclass(frozen=True)
class PhotoSettings:
    """Lighting and surroundings of the synthetic photos."""

    sun_direction: tuple[float, float, float] = (0.45, 0.3, 0.84)
    """Direction towards the sun, world frame (normalised here)."""
    ambient: float = 0.32
    """Light on surfaces facing away from the sun, fraction of full."""
    ground_margin_m: float = 40.0
    """The ground extends this far beyond the model's footprint."""
    ground_z_m: float | None = None
    """Ground height; None: the model's lowest point."""
    jpeg_quality: int = 92
    seed: int = 7


@dataclass(frozen=True)
class PhotoEffects:
    """What a real camera adds, drawn per photo: exposure, blur, sensor noise, JPEG quality."""

    exposure: tuple[float, float] = (0.75, 1.25)
    """Range of the gain on every pixel."""
    blur_sigma_px: tuple[float, float] = (0.3, 1.0)
    """Range of the Gaussian blur's sigma (focus, shake)."""
    noise_sigma: float = 3.0
    """Sensor noise, grey levels (1 sigma)."""
    jpeg_quality: tuple[int, int] = (75, 92)


class PhotoRenderer:
    """Renders photos of one model; each face is its own id so its normal is known per pixel."""

    def __init__(self, model, settings: PhotoSettings = PhotoSettings(), element_bgr: np.ndarray | None = None):
        """element_bgr: (elements, 3) BGR base colours overriding the category's (NaN rows keep it)."""
        self.settings = settings
        (x0, y0, z0), (x1, y1, _) = model.bbox_m()
        gz = z0 if settings.ground_z_m is None else settings.ground_z_m
        m = settings.ground_margin_m
        ground_v = np.array([[x0 - m, y0 - m, gz], [x1 + m, y0 - m, gz], [x1 + m, y1 + m, gz],
                             [x0 - m, y1 + m, gz]], np.float32)
        n_v = len(model.vertices_m)
        vertices = np.concatenate([model.vertices_m, ground_v])
        faces = np.concatenate([model.faces, np.array([[0, 1, 2], [0, 2, 3]], np.int32) + n_v])
        element = np.concatenate([model.face_element, np.full(2, model.num_elements, np.int32)])
        tri = vertices[faces].astype(np.float64)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        categories = model.column("category")
        base = np.array([CATEGORY_BGR.get(c, CATEGORY_BGR[""]) for c in categories], float).reshape(-1, 3)
        if element_bgr is not None:
            base = np.where(np.isnan(element_bgr), base, element_bgr)
        palette = np.concatenate([base, np.array([GROUND_BGR], float)])
        self.face_colour = palette[element] / 255.0
        priority = np.append(np.arange(model.num_elements), model.num_elements).astype(np.int32)
        self.scene = Scene(vertices, faces, np.arange(len(faces), dtype=np.int32), priority[element])
        self.renderer = NumbaRenderer(self.scene)
        self._rays: dict = {}

    def render(self, camera: Camera, cam_from_world) -> np.ndarray:
        """(height, width, 3) uint8 BGR photo."""
        matrix = pose_matrix(cam_from_world)
        rendering = self.renderer.render(camera, matrix)
        face = rendering.element_index
        hit = face >= 0
        if camera not in self._rays:
            self._rays[camera] = pixel_grid_rays(camera, (0, 0), np.float64)
        rays = self._rays[camera][hit]
        z = rendering.depth_m[hit].astype(np.float64)
        points_cam = np.concatenate([rays * z[:, None], z[:, None]], axis=1)
        rotation, t = matrix[:, :3], matrix[:, 3]
        points_world = (points_cam - t) @ rotation
        focal = float(np.mean(np.diag(camera.calibration_matrix())[:2]))
        footprint = z * np.sqrt(1 + (rays ** 2).sum(axis=1)) / focal
        noise = solid_noise(points_world, footprint, np.array(OCTAVES_M), self.settings.seed)
        normals = self.normals[face[hit]]
        view = points_world - (-rotation.T @ t)
        normals = np.where(((normals * view).sum(axis=1) > 0)[:, None], -normals, normals)
        sun = np.asarray(self.settings.sun_direction, float)
        sun /= np.linalg.norm(sun)
        light = self.settings.ambient + (1 - self.settings.ambient) * np.clip(normals @ sun, 0, 1)
        colour = self.face_colour[face[hit]] * (1.0 + 1.6 * (noise - 0.5))[:, None] * light[:, None]
        rows = np.linspace(0.0, 1.0, camera.height)[:, None, None]
        sky = np.array([235.0, 205.0, 170.0]) / 255.0 * (1.0 - 0.3 * rows)
        image = np.broadcast_to(sky, (camera.height, camera.width, 3)).copy()
        image[hit] = colour
        return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def write(self, camera: Camera, cam_from_world, path: str | Path, effects: PhotoEffects | None = None,
              seed: int = 0) -> Path:
        """The photo as a JPEG; with effects, drawn from `seed`, as a real camera would take it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        image, quality = self.render(camera, cam_from_world), self.settings.jpeg_quality
        if effects is not None:
            rng = np.random.default_rng(seed)
            sigma = rng.uniform(*effects.blur_sigma_px)
            blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma) * rng.uniform(*effects.exposure)
            noisy = blurred + rng.normal(0.0, effects.noise_sigma, image.shape)
            image = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
            quality = int(rng.integers(effects.jpeg_quality[0], effects.jpeg_quality[1] + 1))
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise ValueError(f"{path}: JPEG encoding failed")
        return write_bytes_atomically(path, data.tobytes())
