"""Undistorted pinhole framebuffers that cover a camera's pixel rays, and which pixel each one resolves.

The `opengl` backend rasterises through pinhole *views* that share the camera centre and samples them
along every pixel's true ray. A view is the camera frame turned by `view_from_cam`: the front view (the
camera's own axes) when that needs fewer texels, else the faces of a cube around the camera (front,
right, left, down, up; rays with z <= 0 have no pixel in any backend, so the back face is never needed).
A pixel belongs to the view its ray points into most directly. A view's texel grid is dense enough that
neighbouring pixel rays are at least `supersample` texels apart everywhere, and a view wider or taller
than the largest framebuffer is cut into tiles; each tile renders a guard band of texels around its core,
so the neighbourhood a pixel reads lies inside the tile that holds it.

Frames and coordinates (the only place they are defined): camera = COLMAP (x right, y down, z forward);
view = view_from_cam @ camera. In a tile, window coordinates are (fx X/Z + cx, fy Y/Z + cy) of a view
point (X, Y, Z) and texel (i, j) has its centre at window (i + 0.5, j + 0.5), as GL rasterises; GL's
window y axis is taken as the view's y axis, so row j of a read-back array is texel row j (no flip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

VIEW_FROM_CAM = np.array([
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]],     # front: the camera's own axes
    [[0, 0, -1], [0, 1, 0], [1, 0, 0]],    # right: looks along camera +x
    [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],    # left: camera -x
    [[1, 0, 0], [0, 0, -1], [0, 1, 0]],    # down: camera +y
    [[1, 0, 0], [0, 0, 1], [0, -1, 0]],    # up: camera -y
], np.float64)
"""(5, 3, 3) rotations of the cube faces; index 0 is also the single front view."""

MAX_TEXELS_PER_PIXEL = 8.0
"""A layout never has more texels than this times supersample^2 per pixel (strong pincushion or a wide
single view): the density is lowered instead and the exact per-pixel pass repairs what it misses."""


@dataclass(frozen=True)
class Tile:
    """One pinhole framebuffer: a rectangle of a view's texel grid."""

    view: int
    """Index into VIEW_FROM_CAM."""
    fx: float
    """Texels per unit of the view's image plane (X/Z), horizontally."""
    fy: float
    """Texels per unit of Y/Z, vertically."""
    cx: float
    """Window x of the view's axis, texels (tile coordinates, guard band included)."""
    cy: float
    """Window y of the view's axis, texels."""
    width: int
    """Texels, guard band included."""
    height: int
    """Texels, guard band included."""


@dataclass(frozen=True, eq=False)
class RenderLayout:
    """The tiles that resolve every pixel of one camera's image."""

    tiles: list[Tile]
    pixels: list[npt.NDArray[np.int32]]
    """Per tile, (n,) int32 flat indices (row * width + column) of the pixels it resolves; every pixel
    with a ray is in exactly one tile."""
    view_texels: int
    """Texels of all views before tiling (guard bands not counted)."""


@numba.njit(cache=True, inline="always")
def _view_of(x, y):
    """Cube face a camera ray (x, y, 1) points into most directly (-1 for a NaN ray)."""
    if not (np.isfinite(x) and np.isfinite(y)):
        return -1
    ax, ay = abs(x), abs(y)
    if ax <= 1.0 and ay <= 1.0:
        return 0
    if ax >= ay:
        return 1 if x > 0 else 2
    return 3 if y > 0 else 4


@numba.njit(cache=True, inline="always")
def _plane(rot, v, x, y):
    """(X/Z, Y/Z) in view v of the camera ray (x, y, 1)."""
    px = rot[v, 0, 0] * x + rot[v, 0, 1] * y + rot[v, 0, 2]
    py = rot[v, 1, 0] * x + rot[v, 1, 1] * y + rot[v, 1, 2]
    pz = rot[v, 2, 0] * x + rot[v, 2, 1] * y + rot[v, 2, 2]
    return px / pz, py / pz


@numba.njit(cache=True)
def _sample_spacing(rays, cube, rot):
    """Per view: the smallest distance between neighbouring rays of the grid `rays` (h, w, 2) in that
    view's image plane, and the bounding box (xmin, xmax, ymin, ymax) of the rays assigned to it."""
    spacing = np.full(5, np.inf)
    box = np.empty((5, 4))
    box[:, 0], box[:, 1], box[:, 2], box[:, 3] = np.inf, -np.inf, np.inf, -np.inf
    h, w = rays.shape[0], rays.shape[1]
    for r in range(h):
        for c in range(w):
            x, y = np.float64(rays[r, c, 0]), np.float64(rays[r, c, 1])
            v = _view_of(x, y)
            if v < 0:
                continue
            v = v if cube else 0
            qx, qy = _plane(rot, v, x, y)
            box[v, 0], box[v, 1] = min(box[v, 0], qx), max(box[v, 1], qx)
            box[v, 2], box[v, 3] = min(box[v, 2], qy), max(box[v, 3], qy)
            for dr, dc in ((0, 1), (1, 0)):
                if r + dr < h and c + dc < w:
                    nx, ny = np.float64(rays[r + dr, c + dc, 0]), np.float64(rays[r + dr, c + dc, 1])
                    if _view_of(nx, ny) >= 0 and rot[v, 2, 0] * nx + rot[v, 2, 1] * ny + rot[v, 2, 2] > 0:
                        ux, uy = _plane(rot, v, nx, ny)
                        spacing[v] = min(spacing[v], np.hypot(ux - qx, uy - qy))
    return spacing, box


def plan_views(sample_rays: np.ndarray, stride: int, supersample: float, pixels: int,
               pinhole_focal: tuple[float, float] | None = None, view_cost_texels: float = 0.0
               ) -> tuple[bool, np.ndarray]:
    """Single front view or cube faces, and the texel density of each view.

    Parameters
    ----------
    sample_rays : (h, w, 2) float
        Normalised rays (x/z, y/z) of every `stride`-th pixel (NaN: no ray).
    stride : int
        Pixels between neighbouring samples.
    supersample : float
        Texels per pixel spacing (1: the densest pixels get one texel each).
    pixels : int
        Pixels of the canvas (caps the total texel count, MAX_TEXELS_PER_PIXEL).
    pinhole_focal : (fx, fy) or None
        Focal lengths [px] of an undistorted camera: one front view of exactly that density.
    view_cost_texels : float
        What drawing the scene once more costs, in texels: the cube is chosen only when its texels and
        views cost less than the single view's.

    Returns
    -------
    cube : bool
    focal : (5, 2) float64
        (fx, fy) texels per image-plane unit of each view (0 where a view holds no ray).
    """
    focal = np.zeros((5, 2))
    if pinhole_focal is not None:
        focal[0] = np.asarray(pinhole_focal, float) * supersample
        return False, focal
    options = []
    for cube in (False, True):
        spacing, box = _sample_spacing(sample_rays, cube, VIEW_FROM_CAM)
        used = np.isfinite(spacing) & (box[:, 1] >= box[:, 0])
        f = np.zeros(5)
        f[used] = supersample * stride / spacing[used]
        texels = float(np.sum(((box[used, 1] - box[used, 0]) * f[used] + 1)
                              * ((box[used, 3] - box[used, 2]) * f[used] + 1)))
        options.append((texels + view_cost_texels * used.sum(), texels, cube, f))
    _, texels, cube, f = min(options, key=lambda o: o[0])
    f[f == 0] = f.max()  # a view that no sample fell into may still hold a few pixels
    budget = MAX_TEXELS_PER_PIXEL * supersample ** 2 * pixels
    if texels > budget:
        f = f * np.sqrt(budget / texels)
    focal[:, 0] = focal[:, 1] = f
    return cube, focal


@numba.njit(cache=True, parallel=True)
def _assign_views(rays, cube, rot):
    """View of every ray of `rays` (n, 2) (-1: none) and its image-plane point in that view (float32)."""
    n = rays.shape[0]
    view = np.empty(n, np.int8)
    plane = np.empty((n, 2), np.float32)
    for k in numba.prange(n):
        x, y = np.float64(rays[k, 0]), np.float64(rays[k, 1])
        v = _view_of(x, y)
        if v >= 0 and not cube:
            v = 0
        view[k] = v
        if v >= 0:
            qx, qy = _plane(rot, v, x, y)
            plane[k, 0], plane[k, 1] = qx, qy
    return view, plane


@numba.njit(cache=True)
def _counting_sort(keys, n_keys):
    """Indices of keys (n,) grouped by key (order kept within a key; keys < 0 dropped) and the start of
    each key's run (n_keys + 1,)."""
    counts = np.zeros(n_keys + 1, np.int64)
    for k in keys:
        if k >= 0:
            counts[k + 1] += 1
    starts = np.cumsum(counts)
    out = np.empty(starts[-1], np.int32)
    fill = starts[:-1].copy()
    for i in range(keys.shape[0]):
        k = keys[i]
        if k >= 0:
            out[fill[k]] = i
            fill[k] += 1
    return out, starts


def texel_grid(lo: float, hi: float, focal: float) -> tuple[float, int]:
    """(c, n): window coordinate of the plane origin and texel count so that the plane interval [lo, hi]
    maps to texel centres 0 .. n - 1 (the nearest texel of lo is 0)."""
    return -focal * lo + 0.5, int(np.floor(focal * (hi - lo) + 0.5)) + 1


def plan_tiles(boxes: np.ndarray, focal: np.ndarray, max_tile: int, guard: int
               ) -> tuple[list[Tile], np.ndarray, np.ndarray]:
    """Tiles of at most `max_tile` texels a side (guard band included) covering each used view.

    Parameters
    ----------
    boxes : (5, 4) float
        (xmin, xmax, ymin, ymax) image-plane box of the rays of each view (xmin > xmax: unused).
    focal : (5, 2) float
        (fx, fy) texels per image-plane unit of each view.

    Returns
    -------
    tiles : list of Tile
    grid : (5, 6) float64
        Per view (cx, cy, texels x, texels y, first tile, tiles x) of its untiled texel grid.
    core : int
        Core texels a side of a full tile.
    """
    core = max_tile - 2 * guard
    if core < 1:
        raise ValueError(f"tile size {max_tile} leaves no core inside a guard band of {guard} texels")
    tiles, grid = [], np.zeros((5, 6))
    for v in range(5):
        if not boxes[v, 0] <= boxes[v, 1]:
            continue
        fx, fy = focal[v]
        cx, nx = texel_grid(boxes[v, 0], boxes[v, 1], fx)
        cy, ny = texel_grid(boxes[v, 2], boxes[v, 3], fy)
        tiles_x = -(-nx // core)
        grid[v] = cx, cy, nx, ny, len(tiles), tiles_x
        for ty in range(-(-ny // core)):
            for tx in range(tiles_x):
                x0, y0 = tx * core - guard, ty * core - guard
                tiles.append(Tile(v, float(fx), float(fy), float(cx - x0), float(cy - y0),
                                  min(core, nx - tx * core) + 2 * guard, min(core, ny - ty * core) + 2 * guard))
    return tiles, grid, core


@numba.njit(cache=True, parallel=True)
def _tile_of_pixels(view_of, plane, focal, grid, core):
    """Tile of every pixel (-1: no ray): the one whose core holds the pixel's nearest texel."""
    n = view_of.shape[0]
    out = np.full(n, -1, np.int64)
    for k in numba.prange(n):
        v = view_of[k]
        if v < 0:
            continue
        i = min(max(np.floor(focal[v, 0] * plane[k, 0] + grid[v, 0]), 0.0), grid[v, 2] - 1)
        j = min(max(np.floor(focal[v, 1] * plane[k, 1] + grid[v, 1]), 0.0), grid[v, 3] - 1)
        out[k] = np.int64(grid[v, 4]) + (np.int64(j) // core) * np.int64(grid[v, 5]) + np.int64(i) // core
    return out


def render_layout(rays: np.ndarray, supersample: float, max_tile: int, guard: int,
                  pinhole_focal: tuple[float, float] | None = None, view_cost_texels: float = 0.0) -> RenderLayout:
    """The tiles that resolve every pixel of the image whose rays (height, width, 2) float32 are given.

    pinhole_focal (fx, fy) [px] of an undistorted camera: one front view with a texel centre on every
    pixel ray (supersample is not used then). view_cost_texels: see plan_views.
    """
    height, width = rays.shape[:2]
    if pinhole_focal is not None:
        supersample = 1.0
    stride = max(1, int(np.sqrt(height * width / 250_000)))
    cube, focal = plan_views(_strided(rays, stride), stride, supersample, height * width, pinhole_focal,
                             view_cost_texels)
    view_of, plane = _assign_views(rays.reshape(-1, 2), cube, VIEW_FROM_CAM)
    boxes = _boxes(view_of, plane)
    tiles, grid, core = plan_tiles(boxes, focal, max_tile, guard)
    order, starts = _counting_sort(_tile_of_pixels(view_of, plane, focal, grid, core), len(tiles))
    pixels = [order[starts[k]:starts[k + 1]] for k in range(len(tiles))]
    keep = [k for k in range(len(tiles)) if len(pixels[k])]
    view_texels = int(sum(grid[v, 2] * grid[v, 3] for v in range(5)))
    return RenderLayout([tiles[k] for k in keep], [pixels[k] for k in keep], view_texels)


@numba.njit(cache=True)
def _boxes(view_of, plane):
    """(5, 4) image-plane box (xmin, xmax, ymin, ymax) of the points of each view."""
    box = np.empty((5, 4))
    box[:, 0], box[:, 1], box[:, 2], box[:, 3] = np.inf, -np.inf, np.inf, -np.inf
    for k in range(view_of.shape[0]):
        v = view_of[k]
        if v >= 0:
            x, y = np.float64(plane[k, 0]), np.float64(plane[k, 1])
            box[v, 0], box[v, 1] = min(box[v, 0], x), max(box[v, 1], x)
            box[v, 2], box[v, 3] = min(box[v, 2], y), max(box[v, 3], y)
    return box


def canvas_tiles(fx: float, fy: float, cx: float, cy: float, canvas_w: int, canvas_h: int, mx: int, my: int,
                 max_tile: int) -> list[Tile]:
    """Tiles (no guard band) that cover the canvas of an undistorted camera texel for pixel: canvas pixel
    (r, c) is texel (r - y0, c - x0) of the tile whose corner is (x0, y0). fx, fy, cx, cy [px] are the
    camera's, (mx, my) the margin on each side."""
    tiles = []
    for y0 in range(0, canvas_h, max_tile):
        for x0 in range(0, canvas_w, max_tile):
            tiles.append(Tile(0, fx, fy, cx + mx - x0, cy + my - y0, min(max_tile, canvas_w - x0),
                              min(max_tile, canvas_h - y0)))
    return tiles


def _strided(grid: np.ndarray, stride: int) -> np.ndarray:
    """Every stride-th row and column of grid (evenly spaced, so neighbours are stride pixels apart)."""
    return np.ascontiguousarray(grid[::stride, ::stride])
