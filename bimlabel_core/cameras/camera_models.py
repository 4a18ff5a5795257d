"""Lens models: camera-frame points to pixels and pixels to rays, exactly as COLMAP 4.2 defines them.

Conventions are COLMAP's (src/colmap/sensor/models.h): the camera frame has x right, y down, z forward;
pixel coordinates put the top-left image corner at (0, 0), so the centre of the top-left pixel is at
(0.5, 0.5). Parameters are in COLMAP's order (see ``PARAM_NAMES``). Every function is vectorised over
points. Undistortion is COLMAP's ``IterativeUndistortion`` (Newton, same start and trust region), compiled
with numba and run in parallel over points (bimlabel_core.cameras.distortion_kernels, imported when first
needed), or a closed form where COLMAP has one (FOV, DIVISION, EUCM,
EQUIRECTANGULAR).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import pycolmap

FloatArray = npt.NDArray[np.float64]

PARAM_NAMES: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "FOV": ("fx", "fy", "cx", "cy", "omega"),
    "SIMPLE_RADIAL_FISHEYE": ("f", "cx", "cy", "k"),
    "RADIAL_FISHEYE": ("f", "cx", "cy", "k1", "k2"),
    "THIN_PRISM_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1"),
    "RAD_TAN_THIN_PRISM_FISHEYE": ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5",
                                   "p0", "p1", "s0", "s1", "s2", "s3"),
    "SIMPLE_DIVISION": ("f", "cx", "cy", "k"),
    "DIVISION": ("fx", "fy", "cx", "cy", "k"),
    "SIMPLE_FISHEYE": ("f", "cx", "cy"),
    "FISHEYE": ("fx", "fy", "cx", "cy"),
    "EUCM": ("fx", "fy", "cx", "cy", "alpha", "beta"),
    "EQUIRECTANGULAR": ("w", "h"),
}
"""Parameter names of every supported model, in COLMAP's order (COLMAP's ``params_info``)."""

MODEL_NAMES: tuple[str, ...] = tuple(PARAM_NAMES)
NUM_PARAMS: dict[str, int] = {name: len(names) for name, names in PARAM_NAMES.items()}

# Models that map the ray angle theta (not tan(theta)) linearly before distortion (FisheyeFromNormal).
_FISHEYE = frozenset({"SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "OPENCV_FISHEYE", "THIN_PRISM_FISHEYE",
                      "RAD_TAN_THIN_PRISM_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE"})
_DIVISION = frozenset({"SIMPLE_DIVISION", "DIVISION"})
_PLANAR_POLYNOMIAL = frozenset({"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"})  # ray = (x, y, 1)
_SPHERICAL = frozenset({"EQUIRECTANGULAR"})
_EPS = float(np.finfo(np.float64).eps)
_REPROJECTION_TOL_PX = 1e-4  # a ray whose re-projection misses its pixel by more is not an inverse
_FOV_TAYLOR_EPS = 1e-4  # COLMAP's kEpsilon in FOVCameraModel
_CHUNK_PIXELS = 1 << 17
# numba's fallback threading layer (workqueue) aborts on concurrent parallel launches, e.g. from threads
# of a Prefect task runner; launches are cheap to serialise.
_KERNEL_LOCK = threading.Lock()


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics of one COLMAP camera; ``params`` is a read-only copy, validated on construction."""

    model: str
    """COLMAP model name, e.g. ``"OPENCV"``."""
    width: int
    """Image width [px]."""
    height: int
    """Image height [px]."""
    params: np.ndarray
    """(k,) float64 parameters in COLMAP order (``PARAM_NAMES[model]``); focal lengths in pixels."""

    def __post_init__(self) -> None:
        if self.model not in PARAM_NAMES:
            raise ValueError(_unsupported(self.model))
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
                raise ValueError(f"{self.model} camera: {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        params = np.array(self.params, dtype=np.float64)
        names = PARAM_NAMES[self.model]
        if params.ndim != 1 or params.size != len(names):
            raise ValueError(f"{self.model} camera needs {len(names)} params ({', '.join(names)}), "
                             f"got shape {params.shape}")
        if not np.all(np.isfinite(params)):
            raise ValueError(f"{self.model} camera has non-finite params {params.tolist()}")
        positive = [i for i, n in enumerate(names) if n in ("f", "fx", "fy", "w", "h")]
        if np.any(params[positive] <= 0):
            raise ValueError(f"{self.model} camera: {'/'.join(names[i] for i in positive)} must be > 0, "
                             f"got {params[positive].tolist()}")
        params.setflags(write=False)
        object.__setattr__(self, "params", params)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (self.model, self.width, self.height) == (other.model, other.width, other.height) and bool(
            np.array_equal(self.params, other.params))

    def __hash__(self) -> int:
        return hash((self.model, self.width, self.height, self.params.tobytes()))

    @classmethod
    def from_pycolmap(cls, cam: pycolmap.Camera) -> Camera:
        """Copy a ``pycolmap.Camera`` (model, size, params)."""
        return cls(cam.model.name, int(cam.width), int(cam.height), np.array(cam.params, dtype=np.float64))

    def to_pycolmap(self) -> pycolmap.Camera:
        """A new ``pycolmap.Camera`` with the same model, size and params (camera_id left unset)."""
        import pycolmap

        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=self.params.tolist())

    @property
    def is_pinhole(self) -> bool:
        """True if the model is a plain pinhole: no distortion, or distortion params that vanish exactly.

        Fisheye and spherical models are never pinhole, whatever their params.
        """
        if self.model in _FISHEYE or self.model in _SPHERICAL:
            return False
        if self.model == "EUCM":
            return bool(self.params[4] == 0.0)  # alpha = 0: den = w, beta has no effect
        return bool(np.all(self.params[_num_intrinsics(self.model):] == 0.0))

    def calibration_matrix(self) -> FloatArray:
        """(3, 3) float64 K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels; ValueError if spherical."""
        if self.model in _SPHERICAL:
            raise ValueError(f"{self.model} camera is spherical and has no calibration matrix")
        fx, fy, cx, cy = _intrinsics(self)
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def opencv_camera(width: int, height: int, fx: float, fy: float, cx: float, cy: float, k1: float = 0.0,
                  k2: float = 0.0, p1: float = 0.0, p2: float = 0.0, k3: float = 0.0) -> Camera:
    """The simplest COLMAP model that is exactly OpenCV's perspective model with these terms (pixels; the
    radial ``1 + k1 r^2 + k2 r^4 + k3 r^6``, the tangential ``p1``, ``p2`` in OpenCV's order): SIMPLE_PINHOLE,
    PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV or FULL_OPENCV. Another tool's camera converts through here, so a
    camera COLMAP would call SIMPLE_RADIAL gets that name whichever tool wrote it."""
    if k3 != 0.0:
        return Camera("FULL_OPENCV", width, height, [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0])
    if p1 != 0.0 or p2 != 0.0 or (fx != fy and (k1 != 0.0 or k2 != 0.0)):
        return Camera("OPENCV", width, height, [fx, fy, cx, cy, k1, k2, p1, p2])
    if fx != fy:
        return Camera("PINHOLE", width, height, [fx, fy, cx, cy])
    if k2 != 0.0:
        return Camera("RADIAL", width, height, [fx, cx, cy, k1, k2])
    if k1 != 0.0:
        return Camera("SIMPLE_RADIAL", width, height, [fx, cx, cy, k1])
    return Camera("SIMPLE_PINHOLE", width, height, [fx, cx, cy])


def unsupported_for_rendering(camera: Camera) -> str | None:
    """Why a planar rasteriser cannot render through ``camera``, or None when it can."""
    if camera.model in _SPHERICAL:
        return f"{camera.model} is a spherical (360 degree) model: there is no image plane to rasterise onto"
    return None


def rescaled(camera: Camera, width: int, height: int) -> Camera:
    """The camera of the same lens at another image size (``pycolmap.Camera.rescale``: focal lengths and
    principal point scaled per axis, distortion kept): a point projects to its pixel scaled by
    width / camera.width and height / camera.height."""
    colmap_camera = camera.to_pycolmap()
    colmap_camera.rescale(int(width), int(height))
    return Camera.from_pycolmap(colmap_camera)


def img_from_cam(camera: Camera, points_cam: npt.ArrayLike) -> FloatArray:
    """Project camera-frame points to pixels, as ``pycolmap.Camera.img_from_cam`` (cheirality checked).

    Parameters
    ----------
    camera : Camera
    points_cam : (n, 3) float
        Points in the camera frame (x right, y down, z forward), any unit.

    Returns
    -------
    (n, 2) float64
        Pixel coordinates; NaN where COLMAP cannot project: z < eps for every perspective and fisheye
        model except DIVISION/SIMPLE_DIVISION (which COLMAP projects on both sides), the zero vector for
        EQUIRECTANGULAR, and where a model's formula has no real value.
    """
    points = _as_points(points_cam, 3, "points_cam")
    pixels = _pixels_from_ray(camera, points)
    if camera.model not in _DIVISION and camera.model not in _SPHERICAL:
        pixels[~(points[:, 2] >= _EPS)] = np.nan
    return pixels


def cam_ray_from_img(camera: Camera, pixels: npt.ArrayLike) -> FloatArray:
    """Unit ray directions of pixels: the inverse of the lens model, without the hemisphere limit.

    Parameters
    ----------
    camera : Camera
    pixels : (n, 2) float
        Pixel coordinates [px] (top-left pixel centre at (0.5, 0.5)); may lie outside the image.

    Returns
    -------
    (n, 3) float64
        Unit vectors in the camera frame; z <= 0 is possible for wide fisheye, EUCM, DIVISION and
        EQUIRECTANGULAR. NaN where the model has no inverse, the iteration does not converge, or the ray
        does not re-project onto its pixel within 1e-4 px.
    """
    rays = _checked_rays(camera, _as_points(pixels, 2, "pixels"))
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def cam_from_img(camera: Camera, pixels: npt.ArrayLike) -> FloatArray:
    """Normalised image-plane coordinates (x/z, y/z) of pixels, as ``pycolmap.Camera.cam_from_img``.

    Parameters
    ----------
    camera : Camera
    pixels : (n, 2) float
        Pixel coordinates [px].

    Returns
    -------
    (n, 2) float64
        (x/z, y/z) of each pixel's ray; NaN where the ray has z <= 0 or there is no inverse.
    """
    return _normalised_from_rays(_checked_rays(camera, _as_points(pixels, 2, "pixels")))


def world_to_pixels(camera: Camera, cam_from_world: npt.ArrayLike, points_world: npt.ArrayLike) -> FloatArray:
    """Project world points to pixels.

    Parameters
    ----------
    camera : Camera
    cam_from_world : (3, 4) or (4, 4) float
        Rigid transform [R | t] taking world points into the camera frame (``Rigid3d.matrix()``).
    points_world : (n, 3) float
        World points, same unit as t.

    Returns
    -------
    (n, 2) float64
        Pixels; NaN where ``img_from_cam`` cannot project.
    """
    pose = np.asarray(cam_from_world, dtype=np.float64)
    if pose.shape not in ((3, 4), (4, 4)) or (pose.shape == (4, 4) and np.any(pose[3] != [0, 0, 0, 1])):
        raise ValueError(f"cam_from_world must be a (3, 4) [R|t] or (4, 4) rigid matrix, got {pose.shape}")
    points = _as_points(points_world, 3, "points_world")
    return img_from_cam(camera, points @ pose[:3, :3].T + pose[:3, 3])


def pixel_grid_rays(camera: Camera, margin_px: tuple[int, int] = (0, 0), dtype: npt.DTypeLike = np.float32
                    ) -> np.ndarray:
    """Normalised image-plane coordinates (x/z, y/z) of every pixel centre of a canvas around the image.

    Parameters
    ----------
    camera : Camera
    margin_px : (int, int)
        (mx, my): extra pixels on the left/right and top/bottom of the image.
    dtype : float32 or float64
        Output dtype; the computation is float64 (in chunks of rows where it needs temporaries).

    Returns
    -------
    (height + 2 my, width + 2 mx, 2) dtype
        Element [r, c] is ``cam_from_img`` of the pixel centre (c - mx + 0.5, r - my + 0.5); NaN where
        undefined (z <= 0 or no inverse).
    """
    mx, my = (int(m) for m in margin_px)
    if mx < 0 or my < 0 or (mx, my) != tuple(margin_px):
        raise ValueError(f"margin_px must be two non-negative integers, got {margin_px!r}")
    cols = np.arange(camera.width + 2 * mx, dtype=np.float64) - mx + 0.5
    rows = np.arange(camera.height + 2 * my, dtype=np.float64) - my + 0.5
    return grid_rays(camera, cols, rows, dtype)


def grid_rays(camera: Camera, cols_px: npt.ArrayLike, rows_px: npt.ArrayLike, dtype: npt.DTypeLike = np.float64
              ) -> np.ndarray:
    """Normalised image-plane coordinates (x/z, y/z) of the pixel positions of a grid of columns and rows.

    Parameters
    ----------
    camera : Camera
    cols_px, rows_px : (w,), (h,) float
        Pixel coordinates [px] of the grid's columns and rows (a pixel centre is at k + 0.5).
    dtype : float32 or float64
        Output dtype; the computation is float64 (in chunks of rows where it needs temporaries).

    Returns
    -------
    (h, w, 2) dtype
        Element [r, c] is ``cam_from_img`` of (cols_px[c], rows_px[r]); NaN where undefined.
    """
    if np.dtype(dtype) not in (np.float32, np.float64):
        raise ValueError(f"grid_rays: dtype must be float32 or float64, got {np.dtype(dtype)}")
    cols = np.ascontiguousarray(cols_px, np.float64)
    rows = np.ascontiguousarray(rows_px, np.float64)
    out = np.empty((rows.size, cols.size, 2), dtype=dtype)
    if camera.is_pinhole or camera.model in _PLANAR_POLYNOMIAL:
        fx, fy, cx, cy = _intrinsics(camera)
        xs, ys = (cols - cx) / fx, (rows - cy) / fy
        if camera.is_pinhole:  # closed form; what pycolmap gives for an undistorted model
            out[..., 0], out[..., 1] = xs[None, :], ys[:, None]
        else:  # the ray is (x, y, 1): undistortion is the whole inverse, written straight into out
            from bimlabel_core.cameras.distortion_kernels import undistort_grid_kernel

            stages = _stages(camera.model, camera.params[_num_intrinsics(camera.model):])
            with _KERNEL_LOCK:
                undistort_grid_kernel(stages, xs, ys, out)
        return out
    step = max(1, _CHUNK_PIXELS // max(cols.size, 1))
    for start in range(0, rows.size, step):
        pixels = np.stack(np.broadcast_arrays(cols[None, :], rows[start:start + step, None]), axis=-1)
        rays = _checked_rays(camera, pixels.reshape(-1, 2))
        out[start:start + step] = _normalised_from_rays(rays).reshape(-1, cols.size, 2)
    return out


# --------------------------------------------------------------------------------------------------
# Internals: (pixels <-> rays) per model family.


def _unsupported(model: str) -> str:
    return f"camera model {model!r} is not supported (supported: {', '.join(MODEL_NAMES)})"


def _as_points(a: npt.ArrayLike, k: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != k:
        raise ValueError(f"{name} must have shape (n, {k}), got {arr.shape}")
    return arr


def _num_intrinsics(model: str) -> int:
    """Number of focal + principal-point params (3 for one focal length, 4 for fx, fy)."""
    return 3 if PARAM_NAMES[model][0] == "f" else 4


def _intrinsics(camera: Camera) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) [px] of a perspective model."""
    p = camera.params
    if _num_intrinsics(camera.model) == 3:
        return float(p[0]), float(p[0]), float(p[1]), float(p[2])
    return float(p[0]), float(p[1]), float(p[2]), float(p[3])


def _normalised_from_rays(rays: FloatArray) -> FloatArray:
    z = rays[:, 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = rays[:, :2] / z
    out[~(z[:, 0] > 0)] = np.nan
    return out


def _checked_rays(camera: Camera, pixels: FloatArray) -> FloatArray:
    """Unnormalised rays of pixels; NaN rows where re-projecting misses the pixel by > 1e-4 px."""
    rays = _ray_from_pixels(camera, pixels)
    error = _pixels_from_ray(camera, rays) - pixels
    if camera.model in _SPHERICAL:  # azimuth wraps: x and x + w are the same column
        error[:, 0] = (error[:, 0] + camera.params[0] / 2) % camera.params[0] - camera.params[0] / 2
    rays[~(np.hypot(error[:, 0], error[:, 1]) <= _REPROJECTION_TOL_PX)] = np.nan
    return rays


def _pixels_from_ray(camera: Camera, rays: FloatArray) -> FloatArray:
    """COLMAP's ImgFromCam for (n, 3) rays without the z > 0 check (scale invariant in the ray)."""
    model, p = camera.model, camera.params
    x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if model == "EQUIRECTANGULAR":
            horizontal = np.hypot(x, z)
            theta, phi = np.arctan2(x, z), np.arctan2(-y, horizontal)
            out = np.stack([(theta / (2 * np.pi) + 0.5) * p[0], (0.5 - phi / np.pi) * p[1]], axis=1)
            out[~(horizontal + np.abs(y) >= _EPS)] = np.nan
            return out
        extra = p[_num_intrinsics(model):]
        if model in _FISHEYE:  # FisheyeFromNormal: (u, v) * atan(r) / r, written with atan2 for z <= 0
            rho = np.hypot(x, y)
            scale = np.where(rho > 0, np.arctan2(rho, z) / rho, np.where(z > 0, 1.0 / z, np.nan))
            u, v = x * scale, y * scale
        elif model in _DIVISION:  # r = 2 / (w + sqrt(w^2 - 4 k rho^2)); NaN where the root is complex
            r = 2.0 / (z + np.sqrt(z * z - 4.0 * extra[0] * (x * x + y * y)))
            u, v = r * x, r * y
        elif model == "EUCM":
            alpha, beta = extra
            den = alpha * np.sqrt(beta * (x * x + y * y) + z * z) + (1.0 - alpha) * z
            den[~(den >= _EPS)] = np.nan
            u, v = x / den, y / den
        elif model == "FOV" and extra[0] ** 2 >= _FOV_TAYLOR_EPS:  # else a polynomial stage (below)
            u, v = x / z, y / z
            factor = _fov_distortion_factor(extra[0], u * u + v * v)
            u, v = u * factor, v * factor
        else:
            u, v = x / z, y / z
        u, v = _distort(_stages(model, extra), u, v)
        fx, fy, cx, cy = _intrinsics(camera)
        return np.stack([fx * u + cx, fy * v + cy], axis=1)


def _ray_from_pixels(camera: Camera, pixels: FloatArray) -> FloatArray:
    """COLMAP's CamFromImg / CamRayFromImg as (n, 3) unnormalised rays; NaN where no inverse."""
    model, p = camera.model, camera.params
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if model == "EQUIRECTANGULAR":
            theta = 2.0 * np.pi * (pixels[:, 0] / p[0] - 0.5)
            phi = np.pi * (0.5 - pixels[:, 1] / p[1])
            return np.stack([np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)], axis=1)
        fx, fy, cx, cy = _intrinsics(camera)
        u, v = (pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy
        extra = p[_num_intrinsics(model):]
        u, v = _undistort(_stages(model, extra), u, v)
        one, r2 = np.ones_like(u), u * u + v * v
        if model in _FISHEYE:  # NormalFromFisheye, as a ray: angle theta = |(u, v)| from the axis
            theta = np.sqrt(r2)
            sinc = np.sinc(theta / np.pi)
            return np.stack([u * sinc, v * sinc, np.cos(theta)], axis=1)
        if model in _DIVISION:
            return np.stack([u, v, 1.0 + extra[0] * r2], axis=1)
        if model == "EUCM":
            alpha, beta = extra
            helper_den = alpha * np.sqrt(1.0 - (2.0 * alpha - 1.0) * beta * r2) + (1.0 - alpha)
            helper_den[~(helper_den >= _EPS)] = np.nan
            return np.stack([u, v, (1.0 - alpha * alpha * beta * r2) / helper_den], axis=1)
        if model == "FOV" and extra[0] ** 2 >= _FOV_TAYLOR_EPS:
            factor = _fov_undistortion_factor(extra[0], r2)
            return np.stack([u * factor, v * factor, one], axis=1)
        return np.stack([u, v, one], axis=1)


def _fov_distortion_factor(omega: float, r2: FloatArray) -> FloatArray:
    """FOVCameraModel::Distortion's factor for omega^2 >= 1e-4, with COLMAP's small-radius Taylor branch."""
    t = np.tan(omega / 2.0)
    r = np.sqrt(r2)
    exact = np.arctan(r * 2.0 * t) / (r * omega)
    return np.where(r2 < _FOV_TAYLOR_EPS, -2.0 * t * (4.0 * r2 * t * t - 3.0) / (3.0 * omega), exact)


def _fov_undistortion_factor(omega: float, r2: FloatArray) -> FloatArray:
    """FOVCameraModel::Undistortion's factor for omega^2 >= 1e-4 (the closed-form inverse)."""
    t = np.tan(omega / 2.0)
    r = np.sqrt(r2)
    exact = np.tan(r * omega) / (r * 2.0 * t)
    return np.where(r2 < _FOV_TAYLOR_EPS, omega * (omega * omega * r2 + 3.0) / (6.0 * t), exact)


# --------------------------------------------------------------------------------------------------
# Polynomial distortion: a chain of stages d(x) = x s(r2) + tangential + thin prism, where s is a ratio
# of polynomials in r2. Each stage is a row of 19 numbers:
#   [n0..n6 | d0..d3 | p1 p2 | sx0 sx1 sy0 sy1 | #n #d],  s = sum n_i r2^i / sum d_i r2^i,
#   dx = 2 p1 x y + p2 (r2 + 2 x^2) + sx0 r2 + sx1 r2^2,  dy = 2 p2 x y + p1 (r2 + 2 y^2) + sy0 r2 + sy1 r2^2.


def _stage(num: tuple[float, ...] = (1.0,), den: tuple[float, ...] = (1.0,), p1: float = 0.0, p2: float = 0.0,
           sx: tuple[float, ...] = (0.0, 0.0), sy: tuple[float, ...] = (0.0, 0.0)) -> FloatArray:
    row = np.zeros(19)
    row[:len(num)], row[7:7 + len(den)], row[11:13], row[13:15], row[15:17] = num, den, (p1, p2), sx, sy
    row[17:19] = len(num), len(den)  # so that Horner skips the unused terms
    return row


def _stages(model: str, e: FloatArray) -> FloatArray:
    """(k, 19) float64: the distortion of ``model`` as k stages applied in order (e: its extra params)."""
    if model in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_FISHEYE", "FISHEYE", "EUCM", "EQUIRECTANGULAR") or (
            model in _DIVISION):
        rows = []
    elif model in ("SIMPLE_RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL", "RADIAL_FISHEYE", "OPENCV_FISHEYE"):
        rows = [_stage(num=(1.0, *e))]
    elif model == "OPENCV":
        rows = [_stage(num=(1.0, e[0], e[1]), p1=e[2], p2=e[3])]
    elif model == "FULL_OPENCV":
        rows = [_stage(num=(1.0, e[0], e[1], e[4]), den=(1.0, e[5], e[6], e[7]), p1=e[2], p2=e[3])]
    elif model == "THIN_PRISM_FISHEYE":
        rows = [_stage(num=(1.0, e[0], e[1], e[4], e[5]), p1=e[2], p2=e[3], sx=(e[6], 0.0), sy=(e[7], 0.0))]
    elif model == "RAD_TAN_THIN_PRISM_FISHEYE":  # radial in theta, then tangential and prism on the result
        rows = [_stage(num=(1.0, *e[:6])), _stage(p1=e[7], p2=e[6], sx=e[8:10], sy=e[10:12])]
    elif model == "FOV":  # COLMAP's small-omega Taylor branch is a polynomial; otherwise closed form
        omega2 = e[0] ** 2
        rows = [_stage(num=(1.0 - omega2 / 12.0, omega2 / 3.0))] if omega2 < _FOV_TAYLOR_EPS else []
    else:
        raise ValueError(_unsupported(model))
    return np.array(rows, dtype=np.float64).reshape(-1, 19)


def _distort(stages: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Apply the stages to (n,) normalised coordinates."""
    if stages.shape[0] == 0:
        return u, v
    from bimlabel_core.cameras.distortion_kernels import distort_kernel

    with _KERNEL_LOCK:
        return distort_kernel(stages, np.ascontiguousarray(u), np.ascontiguousarray(v))


def _undistort(stages: FloatArray, ud: FloatArray, vd: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Invert the stages (COLMAP's IterativeUndistortion); NaN where Newton does not converge."""
    if stages.shape[0] == 0:
        return ud, vd
    from bimlabel_core.cameras.distortion_kernels import undistort_kernel

    with _KERNEL_LOCK:
        return undistort_kernel(stages, np.ascontiguousarray(ud), np.ascontiguousarray(vd))
