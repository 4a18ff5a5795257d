"""The default backend: an exact ray-cone z-buffer in numba, for every lens model.

Each pixel centre's true ray d = (x, y, 1) comes from the camera model (`pixel_grid_rays`, computed once
per camera); a pixel is inside a triangle (v0, v1, v2, camera frame) when d lies in the cone the
triangle spans from the camera centre, i.e. the three signed volumes d . (v1 x v2), d . (v2 x v0),
d . (v0 x v1) share the sign of det = v0 . (v1 x v2); its depth is z = det / sum of the three.
That is the first surface along the pixel's own ray, so lens distortion is exact, and triangles that
cross the camera plane need no clipping (only their bounding box is clipped, at NEAR_M).

Which pixels a triangle can touch is found through a pyramid of tiles (8 x 8 pixels) that stores the
bounding box of its pixel rays in the normalised image plane; the pyramid is built once per camera and
kept by the renderer (CameraTables). Rows of tiles are split into bands rendered in parallel, each band
writing only its own rows.

The kernels take their inputs as a few records (NamedTuples, each one argument): Canvas (the pixel grid
and how its rays are found), TileTable (the ray boxes of its tiles), PhotoFaces (one photo's faces in the
camera frame) and DepthRule (which surface a pixel shows), beside the canvas's ray arrays. A kernel
unpacks its records of arrays before its parallel loop, so that the loop indexes plain arrays: an array
taken out of a record inside a loop costs a reference count at every use. The Canvas holds scalars only
and is read anywhere.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.camera_models import Camera, cam_from_img, pixel_grid_rays
from bimlabel_core.render.base import (
    DEFAULT_AMODAL_MARGIN,
    NEAR_M,
    Rendering,
    Scene,
    canvas_margin_px,
    check_renderable,
    pose_matrix,
)
from bimlabel_core.render.camera_cache import CameraCache
from bimlabel_core.runtime.kernel_threads import two_way_kernel
from bimlabel_core.runtime.scratch_buffers import ScratchBuffers

TILE = 8
"""Tile side, pixels: a tile's pixels are the 64 bits of one mask (full silhouettes)."""
BOX_MARGIN_M = 0.01
"""A camera this close to a solid's bounding box draws all of its faces (it may be inside)."""
WELD_M = 1e-5
"""Vertices this close are one vertex when deciding whether an element's mesh is a closed solid."""
PINHOLE_RAYS = 0
"""Canvas.kind of an undistorted camera: a pixel's ray is an affine function of its centre (fx, fy, cx, cy)."""
TABULATED_RAYS = 1
"""Canvas.kind of a distorted camera: the rays of the image's pixels are a table (_Rays.grid); outside the
image they are interpolated between the exact rays at the tile corners (_Rays.corners)."""


class Canvas(NamedTuple):
    """The pixel grid a kernel draws on and how its rays are found: the image widened by (mx, my) pixels
    on each side, canvas pixel (r, c) being image pixel (r - my, c - mx)."""

    kind: int
    """PINHOLE_RAYS or TABULATED_RAYS."""
    fx: float
    """Focal length [px] of an undistorted camera, horizontal (0 for a distorted camera)."""
    fy: float
    """Focal length [px] of an undistorted camera, vertical (0 for a distorted camera)."""
    cx: float
    """Principal point [px] of an undistorted camera, horizontal (0 for a distorted camera)."""
    cy: float
    """Principal point [px] of an undistorted camera, vertical (0 for a distorted camera)."""
    mx: int
    """Canvas margin left and right of the image, pixels."""
    my: int
    """Canvas margin above and below the image, pixels."""
    height: int
    """Image height, pixels."""
    width: int
    """Image width, pixels."""
    canvas_h: int
    """height + 2 my."""
    canvas_w: int
    """width + 2 mx."""


class TileTable(NamedTuple):
    """The ray boxes of a canvas's tiles, by which the kernels skip the tiles and rows a face misses."""

    nodes: npt.NDArray[np.float64]
    """(n, 4) float64 ray boxes (xmin, xmax, ymin, ymax) of a pyramid of tiles, finest level first:
    tile (ti, tj) is node ti * tiles_w + tj (_pyramid)."""
    level_info: npt.NDArray[np.int64]
    """(levels, 4) int64 per pyramid level: first node, rows, columns, tile rows per node."""
    rows: npt.NDArray[np.float32]
    """(tiles_h * TILE, tiles_w, 4) float32 ray box of each tile's row of pixels, widened by a float32
    step (for the main pass of a distorted camera; (1, 1, 4) otherwise)."""
    valid: npt.NDArray[np.uint64]
    """(tiles_h, tiles_w) uint64 mask of each tile's pixels that have a ray (bit (r % TILE) * TILE + c % TILE)."""
    deviation: npt.NDArray[np.float32]
    """(height, tj_end - tj_first, 2) float32 per image row and tile column over the image: how far the
    row's true rays stray from the line between its end rays (_row_deviation; with a margin and
    distortion only, (1, 1, 2) zeros otherwise)."""
    tj_first: int
    """First canvas tile column lying wholly over the image."""
    tj_end: int
    """End (exclusive) of the canvas tile columns lying wholly over the image."""


class PhotoFaces(NamedTuple):
    """One photo's faces as the kernels read them: in its camera frame, placed on a canvas's tiles."""

    tri: npt.NDArray[np.float64]
    """(m, 11) float64 per face: edge-cone normals c0, c1, c2, det and the nearest z in front
    (_setup_triangles)."""
    bbox: npt.NDArray[np.float64]
    """(m, 4) float64 normalised-plane box (xmin, xmax, ymin, ymax) of the part in front of z = near."""
    tile_ranges: npt.NDArray[np.int64]
    """(m, 4) int64 rectangle of tiles [r0, r1) x [c0, c1) whose ray boxes meet the face's box
    (_tile_ranges)."""


class DepthRule(NamedTuple):
    """Which surface a pixel shows (base.TIE_TOLERANCE_M): the nearest at or beyond `near`; within tie_m
    of it, the element of best (lowest) priority, then the nearer."""

    face_element: npt.NDArray[np.int32]
    """(m,) int32 element of every face."""
    priority: npt.NDArray[np.int32]
    """(n_elements + 1,) int32 tie rank per element, lower wins; the last slot is read for index -1
    (an empty pixel, whose depth inf is never within tie_m)."""
    tie_m: float
    """Tie tolerance, metres of camera z."""
    near: float
    """Nearest camera z drawn, metres."""


class _Rays:
    """The ray tables of one camera on a canvas: its image widened by margin_px (mx, my) on each side.

    canvas: the Canvas; grid: (height, width, 2) float32 rays of the image pixels of a distorted camera,
    NaN where a pixel has none ((1, 1, 2) zeros for an undistorted one); corners: (tiles_h + 1,
    tiles_w + 1, 2) float64 exact rays at the canvas tile corners, for the pixels outside the image of a
    distorted camera ((1, 1, 2) zeros without a margin or distortion); tiles: the TileTable.
    """

    def __init__(self, camera: Camera, margin_px: tuple[int, int], image_grid: np.ndarray | None):
        mx, my = (int(m) for m in margin_px)
        canvas_w, canvas_h = camera.width + 2 * mx, camera.height + 2 * my
        self.tiles_h, tiles_w = -(-canvas_h // TILE), -(-canvas_w // TILE)
        corners = np.zeros((1, 1, 2), np.float64)
        if camera.is_pinhole:
            kind, affine, self.grid = PINHOLE_RAYS, _pinhole(camera), np.zeros((1, 1, 2), np.float32)
        else:
            kind, affine, self.grid = TABULATED_RAYS, (0.0, 0.0, 0.0, 0.0), image_grid
            if mx or my:
                # Outside the image, rays are interpolated bilinearly between the exact rays of every
                # 8th pixel (used only for full-silhouette counts; error far below a pixel).
                rows = np.arange(self.tiles_h + 1) * TILE - my + 0.5
                cols = np.arange(tiles_w + 1) * TILE - mx + 0.5
                uu, vv = np.meshgrid(cols, rows)
                pts = np.stack([uu.ravel(), vv.ravel()], axis=1)
                corners = cam_from_img(camera, pts).reshape(len(rows), len(cols), 2)
        self.corners = corners
        self.canvas = Canvas(kind, *affine, mx, my, camera.height, camera.width, canvas_h, canvas_w)
        # row boxes only where they are used: the main pass of a distorted camera (not the canvas)
        bounds, rows, valid = _tile_bounds(self.canvas, self.grid, corners, kind == TABULATED_RAYS and not (mx or my))
        nodes, level_info = _pyramid(bounds)
        # canvas tile columns lying wholly over the image, and how far each of their rows' true rays
        # stray from the straight line between the row's end rays (silhouettes fill rows by intervals)
        tj_first = -(-mx // TILE)
        tj_end = max(tj_first, (mx + camera.width) // TILE)
        if kind == TABULATED_RAYS and (mx or my):
            deviation = _row_deviation(self.grid, mx, tj_first, tj_end)
        else:
            deviation = np.zeros((1, 1, 2), np.float32)
        self.tiles = TileTable(nodes, level_info, rows, valid, deviation, tj_first, tj_end)


class CameraTables:
    """The ray tables the numba backend keeps per camera, each built once and kept while among the
    CameraCache's most recently used: a distorted camera's image rays (pixel_grid_rays), and per canvas
    (the image, or the image with a full-silhouette margin) its _Rays. About 350 MB for a 20 MP
    distorted camera. They depend on the camera alone, so renderers of several scenes may share one."""

    def __init__(self) -> None:
        self._image_rays = CameraCache()
        self._canvases = CameraCache()

    def canvas(self, camera: Camera, margin_px: tuple[int, int]) -> _Rays:
        """The tables of camera's image widened by margin_px (mx, my) pixels on each side."""
        return self._canvases.get((camera, margin_px), lambda: _Rays(camera, margin_px, self._image_grid(camera)))

    def _image_grid(self, camera: Camera) -> np.ndarray | None:
        """(height, width, 2) float32 rays of a distorted camera's pixels; None for an undistorted one."""
        if camera.is_pinhole:
            return None
        return self._image_rays.get(camera, lambda: pixel_grid_rays(camera, (0, 0), np.float32))

    def clear(self) -> None:
        """Drop every camera's tables (the next photo of a camera builds them again)."""
        self._image_rays.clear()
        self._canvases.clear()

    def __len__(self) -> int:
        """Canvases whose tables are kept."""
        return len(self._canvases)


class NumbaRenderer:
    """Exact z-buffer for every lens model; prepare once per scene, render per photo.

    camera_tables: where the per-camera ray tables are kept; by default the renderer's own. Renderers of
    several scenes seen by the same cameras may share one, so that each camera's tables are built once.
    """

    def __init__(self, scene: Scene, camera_tables: CameraTables | None = None):
        self.scene = scene
        self.camera_tables = CameraTables() if camera_tables is None else camera_tables
        self.vertices = np.ascontiguousarray(scene.vertices_m, np.float64)
        self.faces = np.ascontiguousarray(scene.faces, np.int64)
        self.face_element = np.ascontiguousarray(scene.face_element, np.int32)
        self.ranges = scene.element_ranges()
        # one slot more, read for index -1 (empty pixel: priority never compared since depth is inf)
        priority = np.append(scene.priorities(), np.int32(0)).astype(np.int32)
        self.depth_rule = DepthRule(self.face_element, priority, float(scene.tie_tolerance_m), NEAR_M)
        self.face_cull, self.element_box = closed_solids(self.vertices, self.faces, self.face_element)
        # many more bands than threads: the work of a view is far from even over its rows (one near
        # element can hold most of it), and numba hands out loop iterations in equal static chunks
        self.bands = max(1, numba.get_num_threads()) * 16

    def _camera_rays(self, camera: Camera, margin_px: tuple[int, int]) -> _Rays:
        """The ray tables of camera's canvas (built on first use)."""
        return self.camera_tables.canvas(camera, margin_px)

    def _triangles(self, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Faces in the camera frame (_setup_triangles), back faces of closed solids removed (their
        box emptied) unless the camera is inside the solid's box."""
        matrix = pose_matrix(cam_from_world)
        vertices_cam = self.vertices @ matrix[:, :3].T + matrix[:, 3]
        tri, bbox = _setup_triangles(vertices_cam, self.faces, NEAR_M)
        centre = -matrix[:, :3].T @ matrix[:, 3]
        lo, hi = self.element_box[:, 0], self.element_box[:, 1]
        around = ((lo - BOX_MARGIN_M <= centre) & (centre <= hi + BOX_MARGIN_M)).all(axis=1)
        cull = np.where(around[self.face_element], np.int8(0), self.face_cull)
        _drop_back_faces(vertices_cam, self.faces, cull, bbox)
        return tri, bbox

    def render(self, camera: Camera, cam_from_world: npt.ArrayLike, scratch: ScratchBuffers | None = None,
               with_depth: bool = True) -> Rendering:
        check_renderable(camera)
        rays = self._camera_rays(camera, (0, 0))
        tri, bbox = self._triangles(cam_from_world)
        faces = PhotoFaces(tri, bbox, _tile_ranges(bbox, rays.tiles))
        order = np.argsort(tri[:, 10], kind="stable")
        shape = (camera.height, camera.width)
        index = (scratch or ScratchBuffers()).array("element_index", shape, np.int32)  # the kernel fills it
        depth = np.empty(shape if with_depth else (0, 0), np.float32)
        _render_kernel(faces, order, self.depth_rule, rays.canvas, rays.grid, rays.tiles, index, depth,
                       min(self.bands, rays.tiles_h))
        return Rendering(index, depth if with_depth else None)

    def full_silhouette_px(self, camera: Camera, cam_from_world: npt.ArrayLike, elements: list[int],
                           margin: float = DEFAULT_AMODAL_MARGIN) -> dict[int, int]:
        check_renderable(camera)
        rays = self._camera_rays(camera, canvas_margin_px(camera, margin))
        tri, bbox = self._triangles(cam_from_world)
        wanted = [e for e in sorted(set(int(e) for e in elements)) if e in self.ranges]
        spans = np.array([self.ranges[e] for e in wanted], np.int64).reshape(-1, 2)
        if len(wanted):  # only the faces of the wanted elements, one run after the other
            picked = np.concatenate([np.arange(a, b) for a, b in spans])
            tri, bbox = tri[picked], bbox[picked]
            ends = np.cumsum(spans[:, 1] - spans[:, 0])
            spans = np.stack([ends - (spans[:, 1] - spans[:, 0]), ends], axis=1)
        faces = PhotoFaces(tri, bbox, _tile_ranges(bbox, rays.tiles))
        counts = _silhouette_kernel(faces, spans, rays.canvas, rays.grid, rays.corners, rays.tiles, NEAR_M,
                                    min(self.bands, rays.tiles_h))
        out = {int(e): 0 for e in elements}
        out.update({e: int(c) for e, c in zip(wanted, counts, strict=True)})
        return out


def closed_solids(vertices: np.ndarray, faces: np.ndarray, face_element: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per face, which of its sides is never the first surface seen from outside its element: +1 when
    a face with det = v0 . (v1 x v2) > 0 in the camera frame faces away (the element is a closed,
    consistently oriented mesh of positive volume), -1 for such a mesh of negative volume, 0 for
    every face of an element that is not closed (never culled). And per element its bounding box
    (n, 2, 3) in the world frame.

    From outside a closed solid, a ray meets a face turned towards the camera before any turned away,
    so dropping the turned-away faces changes no pixel of the z-buffer or of a full silhouette; from
    inside its bounding box nothing is dropped. Closed: every directed edge occurs once and its reverse
    once, vertices welded within WELD_M."""
    n_el = int(face_element.max()) + 1 if len(face_element) else 0
    box = np.zeros((n_el, 2, 3))
    if not len(faces):
        return np.zeros(0, np.int8), box
    used = faces.reshape(-1)
    corners = vertices[used].reshape(-1, 3, 3)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    box[:, 0], box[:, 1] = np.inf, -np.inf
    np.minimum.at(box[:, 0], face_element, lo)
    np.maximum.at(box[:, 1], face_element, hi)
    _, weld = np.unique(np.round(vertices / WELD_M).astype(np.int64), axis=0, return_inverse=True)
    ids = weld.reshape(-1)[faces]
    closed = np.ones(n_el, bool)
    degenerate = (ids[:, 0] == ids[:, 1]) | (ids[:, 1] == ids[:, 2]) | (ids[:, 2] == ids[:, 0])
    closed[face_element[degenerate]] = False
    element = np.repeat(face_element, 3)
    start, end = ids.reshape(-1), ids[:, [1, 2, 0]].reshape(-1)
    forward = np.stack([element, start, end], axis=1)
    backward = np.stack([element, end, start], axis=1)
    forward = forward[np.lexsort(forward.T[::-1])]
    backward = backward[np.lexsort(backward.T[::-1])]
    closed[forward[(forward != backward).any(axis=1), 0]] = False
    repeated = (forward[1:] == forward[:-1]).all(axis=1)
    closed[forward[1:][repeated, 0]] = False
    present = np.isfinite(box[:, 0, 0])
    centre = np.where(present[:, None], (np.where(present[:, None, None], box, 0.0)).sum(axis=1) / 2, 0.0)
    a, b, c = (corners[:, k] - centre[face_element] for k in range(3))
    volume = np.zeros(n_el)
    np.add.at(volume, face_element, np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0)
    size = np.prod(np.maximum(box[:, 1] - box[:, 0], 1e-9), axis=1)
    sign = np.where(volume > 1e-9 * size, 1, np.where(volume < -1e-9 * size, -1, 0))
    return np.where(closed, sign, 0).astype(np.int8)[face_element], box


@two_way_kernel(cache=True)
def _drop_back_faces(v, faces, cull, bbox):
    """Empty the box (so no tile is ever visited) of faces turned away: sign(det) == cull[f] != 0."""
    for f in numba.prange(faces.shape[0]):
        if cull[f] == 0:
            continue
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        det = (v[a, 0] * (v[b, 1] * v[c, 2] - v[b, 2] * v[c, 1]) + v[a, 1] * (v[b, 2] * v[c, 0] - v[b, 0] * v[c, 2])
               + v[a, 2] * (v[b, 0] * v[c, 1] - v[b, 1] * v[c, 0]))
        if (det > 0.0 and cull[f] > 0) or (det < 0.0 and cull[f] < 0):
            bbox[f, 0], bbox[f, 1], bbox[f, 2], bbox[f, 3] = np.inf, -np.inf, np.inf, -np.inf


@numba.njit(cache=True, inline="always")
def _ray(canvas, grid, corners, r, c):
    """Normalised-plane ray (x/z, y/z) of canvas pixel (r, c) (grid, corners: see _Rays); NaN where
    undefined."""
    if canvas.kind == PINHOLE_RAYS:
        return (c - canvas.mx + 0.5 - canvas.cx) / canvas.fx, (r - canvas.my + 0.5 - canvas.cy) / canvas.fy
    ir, ic = r - canvas.my, c - canvas.mx
    if 0 <= ir < canvas.height and 0 <= ic < canvas.width:
        return np.float64(grid[ir, ic, 0]), np.float64(grid[ir, ic, 1])
    i, j = r // TILE, c // TILE
    a, b = (r - i * TILE) / TILE, (c - j * TILE) / TILE
    x = ((1 - a) * ((1 - b) * corners[i, j, 0] + b * corners[i, j + 1, 0])
         + a * ((1 - b) * corners[i + 1, j, 0] + b * corners[i + 1, j + 1, 0]))
    y = ((1 - a) * ((1 - b) * corners[i, j, 1] + b * corners[i, j + 1, 1])
         + a * ((1 - b) * corners[i + 1, j, 1] + b * corners[i + 1, j + 1, 1]))
    return x, y


@numba.njit(cache=True, parallel=True)
def _tile_bounds(canvas, grid, corners, with_rows):
    """Ray boxes (xmin, xmax, ymin, ymax) of every tile of the canvas, and of every tile's
    row of pixels (rows, only with_rows), so a face can skip the rows of a tile its box or edges miss
    (float32: only compared, never interpolated; widened by one float32 step so the boxes stay
    conservative); and per tile the 64-bit mask of its pixels that have a ray (valid), for tiles a face
    covers whole."""
    canvas_h, canvas_w = canvas.canvas_h, canvas.canvas_w
    tiles_h, tiles_w = -(-canvas_h // TILE), -(-canvas_w // TILE)
    bounds = np.empty((tiles_h, tiles_w, 4))
    valid = np.zeros((tiles_h, tiles_w), np.uint64)
    rows = np.empty((tiles_h * TILE if with_rows else 1, tiles_w if with_rows else 1, 4), np.float32)
    for ti in numba.prange(tiles_h):
        for tj in range(tiles_w):
            x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
            for r in range(ti * TILE, (ti + 1) * TILE):
                rx0, rx1, ry0, ry1 = np.inf, -np.inf, np.inf, -np.inf
                if r < canvas_h:
                    for c in range(tj * TILE, min((tj + 1) * TILE, canvas_w)):
                        x, y = _ray(canvas, grid, corners, r, c)
                        if np.isfinite(x) and np.isfinite(y):
                            rx0, rx1, ry0, ry1 = min(rx0, x), max(rx1, x), min(ry0, y), max(ry1, y)
                            bit = (r - ti * TILE) * TILE + c - tj * TILE
                            valid[ti, tj] |= np.uint64(1) << np.uint64(bit)
                x0, x1, y0, y1 = min(x0, rx0), max(x1, rx1), min(y0, ry0), max(y1, ry1)
                if not with_rows:
                    continue
                rows[r, tj, 0] = np.nextafter(np.float32(rx0), np.float32(-np.inf))
                rows[r, tj, 1] = np.nextafter(np.float32(rx1), np.float32(np.inf))
                rows[r, tj, 2] = np.nextafter(np.float32(ry0), np.float32(-np.inf))
                rows[r, tj, 3] = np.nextafter(np.float32(ry1), np.float32(np.inf))
            bounds[ti, tj, 0], bounds[ti, tj, 1], bounds[ti, tj, 2], bounds[ti, tj, 3] = x0, x1, y0, y1
    return bounds, rows, valid


@numba.njit(cache=True, parallel=True)
def _row_deviation(grid, mx, tj_first, tj_end):
    """Per image row and canvas tile column over the image: the largest |x - line| and |y - line| of
    the tile row's rays, line being the straight interpolation between its first and last ray
    (float32, rounded up)."""
    height = grid.shape[0]
    out = np.zeros((height, max(0, tj_end - tj_first), 2), np.float32)
    for r in numba.prange(height):
        for k in range(tj_end - tj_first):
            c0 = (tj_first + k) * TILE - mx
            x0, y0 = np.float64(grid[r, c0, 0]), np.float64(grid[r, c0, 1])
            dx = (np.float64(grid[r, c0 + TILE - 1, 0]) - x0) / (TILE - 1)
            dy = (np.float64(grid[r, c0 + TILE - 1, 1]) - y0) / (TILE - 1)
            ex, ey = 0.0, 0.0
            for u in range(TILE):
                ex = max(ex, abs(np.float64(grid[r, c0 + u, 0]) - (x0 + dx * u)))
                ey = max(ey, abs(np.float64(grid[r, c0 + u, 1]) - (y0 + dy * u)))
            if not (np.isfinite(ex) and np.isfinite(ey)):
                ex, ey = np.inf, np.inf
            out[r, k, 0] = np.nextafter(np.float32(ex), np.float32(np.inf))
            out[r, k, 1] = np.nextafter(np.float32(ey), np.float32(np.inf))
    return out


def _pinhole(camera: Camera) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a camera without distortion."""
    k = camera.calibration_matrix()
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def _pyramid(bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Levels of (xmin, xmax, ymin, ymax) boxes, finest first, flattened; level_info rows are
    (offset, rows, cols, tile rows per node)."""
    levels, info, offset, span = [], [], 0, 1
    level = bounds
    while True:
        rows, cols = level.shape[:2]
        levels.append(level.reshape(-1, 4))
        info.append((offset, rows, cols, span))
        offset += rows * cols
        if rows == 1 and cols == 1:
            break
        pr, pc = rows + rows % 2, cols + cols % 2
        padded = np.empty((pr, pc, 4))
        padded[..., 0::2], padded[..., 1::2] = np.inf, -np.inf
        padded[:rows, :cols] = level
        blocks = padded.reshape(pr // 2, 2, pc // 2, 2, 4)
        level = np.empty((pr // 2, pc // 2, 4))
        level[..., 0::2] = blocks[..., 0::2].min(axis=(1, 3))
        level[..., 1::2] = blocks[..., 1::2].max(axis=(1, 3))
        span *= 2
    return np.concatenate(levels), np.array(info, np.int64)


@two_way_kernel(cache=True)
def _setup_triangles(v, faces, near):
    """Per face: oriented edge-cone normals c0, c1, c2, det and the nearest z in front of the camera
    (11 floats), and the normalised-plane bounding box of the part in front of z = near
    (xmin = inf when nothing is)."""
    m = faces.shape[0]
    tri = np.zeros((m, 11))
    bbox = np.empty((m, 4))
    for f in numba.prange(m):
        bbox[f, 0], bbox[f, 1], bbox[f, 2], bbox[f, 3] = np.inf, -np.inf, np.inf, -np.inf
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = v[a, 0], v[a, 1], v[a, 2]
        bx, by, bz = v[b, 0], v[b, 1], v[b, 2]
        cx, cy, cz = v[c, 0], v[c, 1], v[c, 2]
        if az < near and bz < near and cz < near:
            continue
        c0x, c0y, c0z = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx  # b x c
        det = ax * c0x + ay * c0y + az * c0z
        if det == 0.0:
            continue
        c1x, c1y, c1z = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax  # c x a
        c2x, c2y, c2z = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # a x b
        sign = 1.0 if det > 0 else -1.0
        tri[f, 0], tri[f, 1], tri[f, 2] = sign * c0x, sign * c0y, sign * c0z
        tri[f, 3], tri[f, 4], tri[f, 5] = sign * c1x, sign * c1y, sign * c1z
        tri[f, 6], tri[f, 7], tri[f, 8] = sign * c2x, sign * c2y, sign * c2z
        tri[f, 9] = sign * det
        tri[f, 10] = max(near, min(az, min(bz, cz)))
        x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
        for k in range(3):  # clip the polygon a-b-c against z >= near, one edge at a time
            p, q = faces[f, k], faces[f, (k + 1) % 3]
            px, py, pz = v[p, 0], v[p, 1], v[p, 2]
            qx, qy, qz = v[q, 0], v[q, 1], v[q, 2]
            if pz >= near:
                x0, x1 = min(x0, px / pz), max(x1, px / pz)
                y0, y1 = min(y0, py / pz), max(y1, py / pz)
            if (pz >= near) != (qz >= near):
                t = (near - pz) / (qz - pz)
                ix, iy = px + t * (qx - px), py + t * (qy - py)
                x0, x1 = min(x0, ix / near), max(x1, ix / near)
                y0, y1 = min(y0, iy / near), max(y1, iy / near)
        bbox[f, 0], bbox[f, 1], bbox[f, 2], bbox[f, 3] = x0, x1, y0, y1
    return tri, bbox


@numba.njit(cache=True, inline="always")
def _box(boxes, k):
    """Row k of an (n, 4) float64 array of boxes (xmin, xmax, ymin, ymax), as a tuple."""
    return boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]


@numba.njit(cache=True, inline="always")
def _boxes_meet(box, other):
    x0, x1, y0, y1 = box
    bx0, bx1, by0, by1 = other
    return not (x0 > bx1 or x1 < bx0 or y0 > by1 or y1 < by0)


@two_way_kernel(cache=True)
def _tile_ranges(bbox, tiles):
    """Per face, the rectangle of tiles [r0, r1) x [c0, c1) whose ray boxes (the TileTable's pyramid)
    meet its box, found by a descent from the root, once per face; r0 = r1 = 0 when none does."""
    nodes, level_info = tiles.nodes, tiles.level_info
    m = bbox.shape[0]
    top = level_info.shape[0] - 1
    ranges = np.zeros((m, 4), np.int64)
    chunks = 64
    for chunk in numba.prange(chunks):
        stack = np.empty((4 * top + 8, 3), np.int64)
        for f in range(chunk * m // chunks, (chunk + 1) * m // chunks):
            face_box = _box(bbox, f)
            if face_box[0] > face_box[1]:
                continue
            stack[0, 0], stack[0, 1], stack[0, 2] = top, 0, 0
            sp = 1
            r0, r1, c0, c1 = 1 << 40, -1, 1 << 40, -1
            while sp > 0:
                sp -= 1
                lv, i, j = stack[sp, 0], stack[sp, 1], stack[sp, 2]
                offset, rows, cols = level_info[lv, 0], level_info[lv, 1], level_info[lv, 2]
                if i >= rows or j >= cols or not _boxes_meet(_box(nodes, offset + i * cols + j), face_box):
                    continue
                span = level_info[lv, 3]
                if i * span >= r0 and (i + 1) * span <= r1 and j * span >= c0 and (j + 1) * span <= c1:
                    continue  # already inside the rectangle found so far
                if lv == 0:
                    r0, r1, c0, c1 = min(r0, i), max(r1, i + 1), min(c0, j), max(c1, j + 1)
                    continue
                for di in range(2):
                    for dj in range(2):
                        stack[sp, 0], stack[sp, 1], stack[sp, 2] = lv - 1, 2 * i + di, 2 * j + dj
                        sp += 1
            if r1 > r0:
                ranges[f, 0], ranges[f, 1], ranges[f, 2], ranges[f, 3] = r0, r1, c0, c1
    return ranges


@numba.njit(cache=True, inline="always")
def _cone_test(e, x, y):
    """The edge test, the one place it is written: whether the point (x, y) is inside a face whose three
    edge functions are a x + b y + c with (a, b, c) = e[0:3], e[3:6], e[6:9] (all >= 0, not all 0),
    and the sum of the three, by which the face's det divides to give the depth.

    e is a face's row of tri (_setup_triangles) with (x, y) a ray (x/z, y/z), or the same functions
    over pixel indices (_pixel_edges) with (x, y) = (column, row)."""
    w0 = e[0] * x + e[1] * y + e[2]
    w1 = e[3] * x + e[4] * y + e[5]
    w2 = e[6] * x + e[7] * y + e[8]
    if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
        s = w0 + w1 + w2
        if s > 0.0:
            return True, s
    return False, 0.0


@numba.njit(cache=True, inline="always")
def cone_depth(t, x, y, near):
    """Camera z [m] where the ray (x, y, 1) meets the face set up in t (_setup_triangles): inside its
    three edge planes and at or beyond `near`; inf when it misses."""
    inside, s = _cone_test(t, x, y)
    if inside:
        z = t[9] / s
        if z >= near:
            return z
    return np.inf


@numba.njit(cache=True, inline="always")
def _box_may_hit(ray_box, t, face_box):
    """False when the ray box (xmin, xmax, ymin, ymax) misses the face's box or lies outside one of its
    edge planes (the plane's value is largest at one corner of the box)."""
    if not _boxes_meet(ray_box, face_box):
        return False
    x0, x1, y0, y1 = ray_box
    return _edge_planes_hold(t, x1, x0, y1, y0)


@numba.njit(cache=True, inline="always")
def _box_inside(nodes, n, t):
    """True when tile n's whole ray box lies inside all three edge planes of the face (each plane's
    value is smallest at one corner of the box)."""
    x0, x1, y0, y1 = _box(nodes, n)
    if x0 > x1:
        return False
    return _edge_planes_hold(t, x0, x1, y0, y1)


@numba.njit(cache=True, inline="always")
def _edge_planes_hold(t, x_rising, x_falling, y_rising, y_falling):
    """Every edge plane a x + b y + c of the face is >= 0 at its own corner of a box: x_rising where a > 0,
    else x_falling; y_rising where b > 0, else y_falling."""
    for k in range(3):
        a, b, c = t[3 * k], t[3 * k + 1], t[3 * k + 2]
        if a * (x_rising if a > 0 else x_falling) + b * (y_rising if b > 0 else y_falling) + c < 0.0:
            return False
    return True


@numba.njit(cache=True, inline="always")
def _tile_may_hit(nodes, n, t, face_box):
    return _box_may_hit(_box(nodes, n), t, face_box)


@numba.njit(cache=True, inline="always")
def _row_may_hit(rows, r, tj, t, face_box):
    return _box_may_hit((np.float64(rows[r, tj, 0]), np.float64(rows[r, tj, 1]), np.float64(rows[r, tj, 2]),
                         np.float64(rows[r, tj, 3])), t, face_box)


@numba.njit(cache=True, inline="always")
def _pixel_edges(t, canvas):
    """Undistorted camera only: the three edge functions as a * col + b * row + c over image pixel
    indices (the same functions as over normalised rays, so their sum, hence the depth, is unchanged)."""
    fx, fy, cx, cy = canvas.fx, canvas.fy, canvas.cx, canvas.cy
    ox, oy = (0.5 - cx) / fx, (0.5 - cy) / fy
    return (t[0] / fx, t[1] / fy, t[2] + t[0] * ox + t[1] * oy,
            t[3] / fx, t[4] / fy, t[5] + t[3] * ox + t[4] * oy,
            t[6] / fx, t[7] / fy, t[8] + t[6] * ox + t[7] * oy)


@numba.njit(cache=True, inline="always")
def _pixel_window(face_box, canvas):
    """Undistorted camera only: the image columns [col0, col1) and rows [row0, row1) the face's box can
    cover, a pixel wider on each side (-1 at least)."""
    fx, fy, cx, cy = canvas.fx, canvas.fy, canvas.cx, canvas.cy
    bx0, bx1, by0, by1 = face_box
    col0 = np.floor(bx0 * fx + cx - 0.5) - 1.0
    col1 = np.ceil(bx1 * fx + cx - 0.5) + 2.0
    row0 = np.floor(by0 * fy + cy - 0.5) - 1.0
    row1 = np.ceil(by1 * fy + cy - 0.5) + 2.0
    big = 1e15
    return (np.int64(max(-1.0, min(col0, big))), np.int64(max(-1.0, min(col1, big))),
            np.int64(max(-1.0, min(row0, big))), np.int64(max(-1.0, min(row1, big))))


@two_way_kernel(cache=True)
def _render_kernel(faces, order, rule, canvas, grid, tiles, index, depth, bands):
    """Draw the PhotoFaces in `order` (nearest first) into index (height, width) int32 and, unless it
    is empty ((0, 0): not wanted), depth (same shape) float32 under the DepthRule: a surface wins a
    pixel when it is nearer by more than tie_m, or within tie_m and of better (lower) element priority,
    or of equal priority and nearer. canvas, grid and tiles are the image's (_Rays).

    A tile whose farthest drawn depth is nearer than a face's nearest point (less the tie tolerance) is
    skipped for that face (hierarchical z), which the exact per-pixel test would reject anyway. Every
    band starts its rows of index at -1 and keeps its depths in a buffer of its own rows, copied to
    depth only when depth is wanted: no full-frame depth buffer is needed."""
    height, width = index.shape
    tiles_h, tiles_w = -(-height // TILE), -(-width // TILE)
    keep_depth = depth.shape[0] > 0
    tri, bbox, tile_ranges = faces
    face_element, priority, tie_m, near = rule
    nodes, row_boxes = tiles.nodes, tiles.rows
    pinhole = canvas.kind == PINHOLE_RAYS
    for band in numba.prange(bands):
        tr0, tr1 = band * tiles_h // bands, (band + 1) * tiles_h // bands
        rb0, rb1 = min(tr0 * TILE, height), min(tr1 * TILE, height)
        index[rb0:rb1, :] = -1
        band_depth = np.full((rb1 - rb0, width), np.inf, np.float32)
        tile_far = np.full(((tr1 - tr0), tiles_w), np.inf)
        for o in range(order.shape[0]):
            f = order[o]
            r0, r1 = max(tile_ranges[f, 0], tr0), min(tile_ranges[f, 1], tr1)
            if r0 >= r1:
                continue
            t = tri[f]
            element = face_element[f]
            z_min = t[10]
            face_box = _box(bbox, f)
            edges = _pixel_edges(t, canvas)  # meaningful for an undistorted camera only
            if pinhole:
                col0, col1, row0, row1 = _pixel_window(face_box, canvas)
            else:
                col0, col1, row0, row1 = 0, width, 0, height
            for ti in range(r0, r1):
                for tj in range(tile_ranges[f, 2], tile_ranges[f, 3]):
                    if z_min > tile_far[ti - tr0, tj] + tie_m:
                        continue
                    if not _tile_may_hit(nodes, ti * tiles_w + tj, t, face_box):
                        continue
                    wrote = False
                    for r in range(max(ti * TILE, row0), min((ti + 1) * TILE, height, row1)):
                        if not pinhole and not _row_may_hit(row_boxes, r, tj, t, face_box):
                            continue
                        for c in range(max(tj * TILE, col0), min((tj + 1) * TILE, width, col1)):
                            if pinhole:
                                inside, s = _cone_test(edges, c, r)
                            else:
                                inside, s = _cone_test(t, np.float64(grid[r, c, 0]), np.float64(grid[r, c, 1]))
                            if inside:
                                z = t[9] / s
                                d = band_depth[r - rb0, c]
                                if z >= near and (z < d - tie_m or (z <= d + tie_m and (
                                        priority[element] < priority[index[r, c]] or (
                                            priority[element] == priority[index[r, c]] and z < d)))):
                                    band_depth[r - rb0, c] = z
                                    index[r, c] = element
                                    wrote = True
                    if wrote:
                        far = 0.0
                        for r in range(ti * TILE, min((ti + 1) * TILE, height)):
                            for c in range(tj * TILE, min((tj + 1) * TILE, width)):
                                far = max(far, np.float64(band_depth[r - rb0, c]))
                        tile_far[ti - tr0, tj] = far
        if keep_depth:
            depth[rb0:rb1, :] = band_depth


@numba.njit(cache=True, inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@numba.njit(cache=True, inline="always")
def _ray_inside(t, canvas, grid, corners, r, c):
    """Canvas pixel (r, c)'s ray is inside the cone of a face lying wholly in front of z = near."""
    x, y = _ray(canvas, grid, corners, r, c)
    return _cone_test(t, x, y)[0]


@numba.njit(cache=True, inline="always")
def _row_bits(t, canvas, grid, corners, r, c0, n):
    """Bits u (0 <= u < n) of the canvas pixels (r, c0 + u) whose rays are inside a face wholly in front,
    where the rays are linear along the row (an undistorted camera, or outside the image, where they are
    interpolated within a tile). The three edge functions are then linear in u: their common interval
    is solved for, widened by a pixel, and its ends settled by the exact per-pixel test (each edge
    function is monotone along the row, so what lies between two inside pixels is inside)."""
    x0, y0 = _ray(canvas, grid, corners, r, c0)
    dx, dy = 0.0, 0.0
    if n > 1:
        x1, y1 = _ray(canvas, grid, corners, r, c0 + 1)
        dx, dy = x1 - x0, y1 - y0
    lo_f, hi_f = 0.0, n - 1.0
    for k in range(3):
        a = t[3 * k] * dx + t[3 * k + 1] * dy
        b = t[3 * k] * x0 + t[3 * k + 1] * y0 + t[3 * k + 2]
        if a > 0.0:
            lo_f = max(lo_f, -b / a)
        elif a < 0.0:
            hi_f = min(hi_f, -b / a)
    if not (lo_f <= hi_f + 2.0):
        return np.uint64(0)
    lo = np.int64(np.ceil(max(lo_f, -1.0))) - 1
    hi = np.int64(np.floor(min(hi_f, n + 1.0))) + 1
    lo, hi = max(lo, 0), min(hi, n - 1)
    while lo <= hi and not _ray_inside(t, canvas, grid, corners, r, c0 + lo):
        lo += 1
    while hi >= lo and not _ray_inside(t, canvas, grid, corners, r, c0 + hi):
        hi -= 1
    if lo > hi:
        return np.uint64(0)
    return ((np.uint64(1) << np.uint64(hi - lo + 1)) - np.uint64(1)) << np.uint64(lo)


@numba.njit(cache=True, inline="always")
def _grid_row_bits(t, grid, deviation, ir, ic0, k):
    """Bits u (0 <= u < TILE) of the image pixels (ir, ic0 + u) whose rays are inside a face wholly in
    front, for a distorted camera: each edge function is within its bound `m` of its value on the
    straight line between the row's end rays, so where the line's value exceeds m the pixel is
    inside that edge for sure, where it is below -m outside for sure; only the pixels in between are
    tested one by one. The same pixels as the per-pixel test, at a fraction of its cost."""
    x0, y0 = np.float64(grid[ir, ic0, 0]), np.float64(grid[ir, ic0, 1])
    dx = (np.float64(grid[ir, ic0 + TILE - 1, 0]) - x0) / (TILE - 1)
    dy = (np.float64(grid[ir, ic0 + TILE - 1, 1]) - y0) / (TILE - 1)
    ex, ey = np.float64(deviation[ir, k, 0]), np.float64(deviation[ir, k, 1])
    if not (np.isfinite(x0) and np.isfinite(dx) and np.isfinite(ex)):
        return _grid_row_bits_exact(t, grid, ir, ic0, 0, TILE - 1)
    sure_lo, sure_hi, maybe_lo, maybe_hi = 0.0, TILE - 1.0, 0.0, TILE - 1.0
    for j in range(3):
        p, q, o = t[3 * j], t[3 * j + 1], t[3 * j + 2]
        a = p * dx + q * dy
        b = p * x0 + q * y0 + o
        m = abs(p) * ex + abs(q) * ey + 1e-12 * (abs(p) + abs(q) + abs(o))
        if a > 0.0:
            sure_lo, maybe_lo = max(sure_lo, (m - b) / a), max(maybe_lo, (-m - b) / a)
        elif a < 0.0:
            sure_hi, maybe_hi = min(sure_hi, (m - b) / a), min(maybe_hi, (-m - b) / a)
        else:
            if b < m:
                sure_lo = np.inf  # nothing is sure on this row
            if b < -m:
                return np.uint64(0)
    if not (maybe_lo <= maybe_hi + 2.0):
        return np.uint64(0)
    lo = max(np.int64(np.ceil(max(maybe_lo, -1.0))) - 1, 0)
    hi = min(np.int64(np.floor(min(maybe_hi, TILE + 1.0))) + 1, TILE - 1)
    if not (sure_lo <= sure_hi):
        return _grid_row_bits_exact(t, grid, ir, ic0, lo, hi)
    s_lo = max(np.int64(np.floor(max(sure_lo, -1.0))) + 1, lo)
    s_hi = min(np.int64(np.ceil(min(sure_hi, TILE + 1.0))) - 1, hi)
    if s_lo > s_hi:
        return _grid_row_bits_exact(t, grid, ir, ic0, lo, hi)
    bits = ((np.uint64(1) << np.uint64(s_hi - s_lo + 1)) - np.uint64(1)) << np.uint64(s_lo)
    if s_lo > lo:
        bits |= _grid_row_bits_exact(t, grid, ir, ic0, lo, s_lo - 1)
    if s_hi < hi:
        bits |= _grid_row_bits_exact(t, grid, ir, ic0, s_hi + 1, hi)
    return bits


@numba.njit(cache=True, inline="always")
def _grid_row_bits_exact(t, grid, ir, ic0, lo, hi):
    """The per-pixel test over u in [lo, hi] of an image row (faces wholly in front)."""
    bits = np.uint64(0)
    for u in range(lo, hi + 1):
        if _cone_test(t, np.float64(grid[ir, ic0 + u, 0]), np.float64(grid[ir, ic0 + u, 1]))[0]:
            bits |= np.uint64(1) << np.uint64(u)
    return bits


@numba.njit(cache=True, inline="always")
def _tile_over_image(canvas, tj_first, tj_end, ti, tj):
    """Canvas tile (ti, tj) lies wholly over the image (TileTable.tj_first, tj_end: its columns that do)."""
    return tj_first <= tj < tj_end and ti * TILE >= canvas.my and (ti + 1) * TILE <= canvas.my + canvas.height


@numba.njit(cache=True, inline="always")
def _tile_off_image(canvas, ti, tj):
    """Canvas tile (ti, tj) lies wholly outside the image."""
    return ((ti + 1) * TILE <= canvas.my or ti * TILE >= canvas.my + canvas.height
            or (tj + 1) * TILE <= canvas.mx or tj * TILE >= canvas.mx + canvas.width)


@two_way_kernel(cache=True)
def _silhouette_kernel(faces, spans, canvas, grid, corners, tiles, near, bands):
    """Pixels of each element's union of faces (no occlusion) on the canvas (_Rays: canvas, grid, corners,
    tiles): the PhotoFaces [spans[e, 0], spans[e, 1]) are element e's, counted per element (returns (n,)
    int64).
    One 64-bit mask per tile, stamped with the element being counted, so no per-element image is ever
    allocated. A tile the element already covers whole is skipped; rows whose rays are linear (an
    undistorted camera, or outside the image) are filled by intervals (_row_bits), the rows of a
    distorted camera's image through the bound on their rays' deviation (_grid_row_bits), faces that
    cross z = near pixel by pixel."""
    tri, bbox, tile_ranges = faces
    nodes, valid, deviation = tiles.nodes, tiles.valid, tiles.deviation
    tj_first, tj_end = tiles.tj_first, tiles.tj_end
    tiles_h, tiles_w = -(-canvas.canvas_h // TILE), -(-canvas.canvas_w // TILE)
    tabulated = canvas.kind == TABULATED_RAYS
    n_el = spans.shape[0]
    counts = np.zeros((bands, n_el), np.int64)
    for band in numba.prange(bands):
        tr0, tr1 = band * tiles_h // bands, (band + 1) * tiles_h // bands
        n_tiles = (tr1 - tr0) * tiles_w
        stamp = np.full(n_tiles, -1, np.int64)
        bits = np.zeros(n_tiles, np.uint64)
        touched = np.empty(n_tiles, np.int64)
        for e in range(n_el):
            n_touched = 0
            for f in range(spans[e, 0], spans[e, 1]):
                r0, r1 = max(tile_ranges[f, 0], tr0), min(tile_ranges[f, 1], tr1)
                if r0 >= r1:
                    continue
                t = tri[f]
                in_front = t[10] > near  # all three corners in front: every hit is beyond `near`
                face_box = _box(bbox, f)
                for ti in range(r0, r1):
                    for tj in range(tile_ranges[f, 2], tile_ranges[f, 3]):
                        slot = (ti - tr0) * tiles_w + tj
                        if stamp[slot] == e and bits[slot] == valid[ti, tj]:
                            continue  # the element already covers the whole tile
                        if not _tile_may_hit(nodes, ti * tiles_w + tj, t, face_box):
                            continue
                        mask = np.uint64(0)
                        if in_front and _box_inside(nodes, ti * tiles_w + tj, t):
                            mask = valid[ti, tj]  # every ray of the tile is inside the face's cone
                        elif in_front and tabulated and _tile_over_image(canvas, tj_first, tj_end, ti, tj):
                            # the image's true rays, row by row
                            for r in range(ti * TILE, (ti + 1) * TILE):
                                row = _grid_row_bits(t, grid, deviation, r - canvas.my, tj * TILE - canvas.mx,
                                                     tj - tj_first)
                                mask |= row << np.uint64((r - ti * TILE) * TILE)
                            mask &= valid[ti, tj]
                        elif in_front and (not tabulated or _tile_off_image(canvas, ti, tj)):
                            c0 = tj * TILE
                            n = min(TILE, canvas.canvas_w - c0)
                            for r in range(ti * TILE, min((ti + 1) * TILE, canvas.canvas_h)):
                                row = _row_bits(t, canvas, grid, corners, r, c0, n)
                                mask |= row << np.uint64((r - ti * TILE) * TILE)
                            mask &= valid[ti, tj]
                        else:
                            for r in range(ti * TILE, min((ti + 1) * TILE, canvas.canvas_h)):
                                for c in range(tj * TILE, min((tj + 1) * TILE, canvas.canvas_w)):
                                    x, y = _ray(canvas, grid, corners, r, c)
                                    if cone_depth(t, x, y, near) < np.inf:
                                        bit = (r - ti * TILE) * TILE + c - tj * TILE
                                        mask |= np.uint64(1) << np.uint64(bit)
                        if mask:
                            if stamp[slot] != e:
                                stamp[slot] = e
                                bits[slot] = np.uint64(0)
                                touched[n_touched] = slot
                                n_touched += 1
                            bits[slot] |= mask
            total = 0
            for k in range(n_touched):
                total += _popcount(bits[touched[k]])
            counts[band, e] = total
    return counts.sum(axis=0)
