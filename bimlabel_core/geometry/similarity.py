"""Similarity transforms ``[[s R, t], [0, 1]]`` between frames (SfM to BIM): compose, check and split, apply."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

MatrixType = npt.NDArray[np.float64]


def transform_points(world_from_sfm: npt.ArrayLike, points_sfm: npt.ArrayLike) -> MatrixType:
    """Apply a (4, 4) affine transform to (n, 3) points; returns (n, 3) float64."""
    matrix = np.asarray(world_from_sfm, dtype=np.float64)
    return np.asarray(points_sfm, dtype=np.float64).reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]


def similarity_matrix(scale: float, rotation: npt.ArrayLike, translation: npt.ArrayLike) -> MatrixType:
    """Compose ``[[s R, t], [0, 1]]`` as a (4, 4) float64 matrix."""
    matrix = np.eye(4)
    matrix[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    matrix[:3, 3] = np.asarray(translation, dtype=np.float64)
    return matrix


def decompose_similarity(
    matrix: npt.ArrayLike, tolerance: float = 1e-4, what: str = "world_from_sfm"
) -> tuple[float, MatrixType, MatrixType]:
    """Split a (4, 4) similarity ``[[s R, t], [0, 1]]`` into s, R (3, 3) and t (3,), checking it.

    ``tolerance`` bounds the deviation of ``A^T A / s^2`` from I and of the last row from 0 0 0 1;
    R is re-orthonormalised (SVD) and s is the cube root of det A. ValueError, naming ``what``, for
    a non-finite or non-4x4 matrix, a wrong last row, a shear or anisotropic scale, or a mirror.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{what}: expected a finite 4x4 matrix, got {m.tolist()}")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=tolerance):
        raise ValueError(f"{what}: last row must be 0 0 0 1, got {m[3].tolist()}")
    det = np.linalg.det(m[:3, :3])
    if det <= 0.0:
        raise ValueError(f"{what}: linear part has determinant {det:.6g}; a similarity has det > 0")
    scale = float(np.cbrt(det))
    deviation = float(np.abs(m[:3, :3].T @ m[:3, :3] / scale**2 - np.eye(3)).max())
    if deviation > tolerance:
        raise ValueError(f"{what}: not a similarity (R^T R deviates from s^2 I by {deviation:.3g} relative)")
    u, _, vt = np.linalg.svd(m[:3, :3] / scale)
    return scale, u @ vt, m[:3, 3].copy()

