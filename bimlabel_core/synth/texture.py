"""A solid 3D value-noise texture, evaluated at surface points, so that SIFT finds the same features in
every view: the pattern is fixed to the surface in world coordinates, not to the image."""

from __future__ import annotations

import numba
import numpy as np

OCTAVES_M = (0.5, 0.25, 0.12, 0.05, 0.02)
"""Feature sizes of the five octaves, metres (50 cm down to 2 cm)."""


@numba.njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = h & 0xFFFFFFFF
    h ^= h >> 16
    h = (h * 0x7FEB352D) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x846CA68B) & 0xFFFFFFFF
    h ^= h >> 16
    return h / 4294967295.0


@numba.njit(cache=True, inline="always")
def _value_noise(x, y, z, seed):
    ix, iy, iz = np.floor(x), np.floor(y), np.floor(z)
    fx, fy, fz = x - ix, y - iy, z - iz
    fx, fy, fz = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy), fz * fz * (3 - 2 * fz)
    i, j, k = np.int64(ix), np.int64(iy), np.int64(iz)
    c000, c100 = _hash(i, j, k, seed), _hash(i + 1, j, k, seed)
    c010, c110 = _hash(i, j + 1, k, seed), _hash(i + 1, j + 1, k, seed)
    c001, c101 = _hash(i, j, k + 1, seed), _hash(i + 1, j, k + 1, seed)
    c011, c111 = _hash(i, j + 1, k + 1, seed), _hash(i + 1, j + 1, k + 1, seed)
    x00, x10 = c000 + fx * (c100 - c000), c010 + fx * (c110 - c010)
    x01, x11 = c001 + fx * (c101 - c001), c011 + fx * (c111 - c011)
    y0, y1 = x00 + fy * (x10 - x00), x01 + fy * (x11 - x01)
    return y0 + fz * (y1 - y0)


@numba.njit(cache=True, parallel=True)
def solid_noise(points_m, footprint_m, octaves_m, seed):
    """Noise around 0.5 (standard deviation about 0.17 whatever the number of octaves) at each point
    (n, 3) metres; an octave fades out below two pixel footprints (footprint_m (n,): metres per pixel
    at that point) and is gone at one, so nothing aliases."""
    n = points_m.shape[0]
    out = np.empty(n)
    for p in numba.prange(n):
        total, weight = 0.0, 0.0
        for o in range(octaves_m.shape[0]):
            size = octaves_m[o]
            w = min(1.0, max(0.0, size / max(footprint_m[p], 1e-9) - 1.0))
            if w > 0:
                total += w * (_value_noise(points_m[p, 0] / size, points_m[p, 1] / size,
                                           points_m[p, 2] / size, seed + o) - 0.5)
                weight += w * w
        out[p] = 0.5 + total / np.sqrt(weight) if weight > 0 else 0.5
    return out
