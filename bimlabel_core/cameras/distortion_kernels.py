"""The numba kernels of the polynomial lens models (bimlabel_core.cameras.camera_models): a chain of distortion
stages applied to normalised coordinates, and its inverse, COLMAP's IterativeUndistortion. A stage row
is laid out by camera_models._stage: numerator and denominator coefficients in r^2, tangential p1 p2,
thin-prism terms and the two polynomial lengths. Kept apart so that reading camera tables, checking a
site file or rerunning a cached job does not import numba."""

from __future__ import annotations

import numba
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# COLMAP's IterativeUndistortion: at most 100 steps, |step| <= max(0.1 |x|, 0.1), stop at |step| < 1e-5.
# We stop at |step| < 1e-8: Newton converges quadratically, so the error left is ~|step|^2 = 1e-16.
_MAX_ITERATIONS = 100
_STEP_RADIUS = 0.1
_STEP_TOL_SQ = 1e-16


@numba.njit(cache=True, error_model="numpy")
def _distort_point(stages: FloatArray, x: float, y: float) -> tuple[float, float, float, float, float, float]:
    """Distorted (x, y) and the Jacobian (j00, j01, j10, j11) of the whole chain of stages."""
    j00, j01, j10, j11 = 1.0, 0.0, 0.0, 1.0
    for k in range(stages.shape[0]):
        r2, xy = x * x + y * y, x * y
        n, dn, d, dd = 0.0, 0.0, 0.0, 0.0
        for i in range(int(stages[k, 17]) - 1, -1, -1):  # Horner for the value and the derivative in r2
            dn = dn * r2 + n
            n = n * r2 + stages[k, i]
        for i in range(6 + int(stages[k, 18]), 6, -1):
            dd = dd * r2 + d
            d = d * r2 + stages[k, i]
        inv_d = 1.0 / d
        s = n * inv_d
        ds = (dn - s * dd) * inv_d
        p1, p2, a1, a2 = stages[k, 11], stages[k, 12], stages[k, 13], stages[k, 14]
        b1, b2 = stages[k, 15], stages[k, 16]
        xd = x * s + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x) + (a1 + a2 * r2) * r2
        yd = y * s + 2.0 * p2 * xy + p1 * (r2 + 2.0 * y * y) + (b1 + b2 * r2) * r2
        ga, gb = 2.0 * (a1 + 2.0 * a2 * r2), 2.0 * (b1 + 2.0 * b2 * r2)
        k00 = s + 2.0 * x * x * ds + 2.0 * p1 * y + 6.0 * p2 * x + ga * x
        k01 = 2.0 * xy * ds + 2.0 * p1 * x + 2.0 * p2 * y + ga * y
        k10 = 2.0 * xy * ds + 2.0 * p2 * y + 2.0 * p1 * x + gb * x
        k11 = s + 2.0 * y * y * ds + 2.0 * p2 * x + 6.0 * p1 * y + gb * y
        j00, j01, j10, j11 = (k00 * j00 + k01 * j10, k00 * j01 + k01 * j11,  # chain rule: J <- K J
                              k10 * j00 + k11 * j10, k10 * j01 + k11 * j11)
        x, y = xd, yd
    return x, y, j00, j01, j10, j11


@numba.njit(cache=True, parallel=True, error_model="numpy")
def distort_kernel(stages: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    ud, vd = np.empty_like(u), np.empty_like(v)
    for i in numba.prange(u.size):
        ud[i], vd[i], _, _, _, _ = _distort_point(stages, u[i], v[i])
    return ud, vd


@numba.njit(cache=True, error_model="numpy")
def _undistort_point(stages: FloatArray, ud: float, vd: float, x: float, y: float) -> tuple[float, float]:
    """COLMAP's IterativeUndistortion of one point, starting from (x, y); NaN if it does not converge."""
    for _ in range(_MAX_ITERATIONS):
        fx, fy, j00, j01, j10, j11 = _distort_point(stages, x, y)
        rx, ry, inv_det = fx - ud, fy - vd, 1.0 / (j00 * j11 - j01 * j10)
        sx, sy = (j11 * rx - j01 * ry) * inv_det, (j00 * ry - j10 * rx) * inv_det
        step_sq, radius_sq = sx * sx + sy * sy, max(x * x + y * y, 1.0) * _STEP_RADIUS**2
        if not np.isfinite(step_sq):
            break
        if step_sq > radius_sq:
            shrink = np.sqrt(radius_sq / step_sq)
            sx, sy = sx * shrink, sy * shrink
        x, y = x - sx, y - sy
        if step_sq < _STEP_TOL_SQ:
            return x, y
    return np.nan, np.nan


@numba.njit(cache=True, parallel=True, error_model="numpy")
def undistort_kernel(stages: FloatArray, ud: FloatArray, vd: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Undistort each point starting from itself, as COLMAP does."""
    u, v = np.empty_like(ud), np.empty_like(vd)
    for i in numba.prange(ud.size):
        u[i], v[i] = _undistort_point(stages, ud[i], vd[i], ud[i], vd[i])
    return u, v


@numba.njit(cache=True, parallel=True, error_model="numpy")
def undistort_grid_kernel(stages: FloatArray, xs: FloatArray, ys: FloatArray, out: np.ndarray) -> None:
    """out[r, c] = undistorted (xs[c], ys[r]), each point starting from its left neighbour's correction."""
    for r in numba.prange(ys.size):
        du, dv = 0.0, 0.0
        for c in range(xs.size):
            x, y = _undistort_point(stages, xs[c], ys[r], xs[c] + du, ys[r] + dv)
            out[r, c, 0], out[r, c, 1] = x, y
            du, dv = (x - xs[c], y - ys[r]) if np.isfinite(x) else (0.0, 0.0)
