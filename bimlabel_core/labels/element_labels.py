"""Element-index buffer -> per-element labels: pixel count, visible box, COCO RLE, hull.

COCO conventions (pycocotools ``maskApi.c``): an RLE runs over the mask in column-major order (down
each column, then the next column), alternating background and foreground counts and starting with
background; the compressed ``counts`` string is pycocotools' 6-bit LEB128 variant of the count
deltas. Boxes are ``[x, y, w, h]`` in pixels with (x, y) the top-left corner of the top-left pixel
(the minimum column and row), so ``w = max_col - min_col + 1``. Hull vertices are pixel corners (the
top-left pixel spans [0, 1] x [0, 1]; its centre is (0.5, 0.5) as in COLMAP), so the hull encloses its
pixels. Polygons that OpenCV fills back to the mask are traced in polygon_tracing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numba
import numpy as np
import numpy.typing as npt

IndexBuffer = npt.NDArray[np.int32]
"""(height, width) int32 element index per pixel, negative (-1) for none."""
RleDict = dict[str, Any]
"""COCO compressed RLE: {"size": [height, width], "counts": str}."""

_STRIP = 16
"""Columns copied to a column-major tile at a time (16 int32 = one 64-byte cache line a row)."""
_COUNTING_SORT_MAX_ID = 1 << 24
"""Element ids up to this are grouped with a counting sort, larger ones through np.unique."""


@dataclass(frozen=True)
class ElementLabel:
    """What one photo shows of one element."""

    element: int
    """Element index (a row of the model's element table)."""
    area_px: int
    """Visible pixels (= pycocotools.mask.area of the RLE)."""
    bbox_xywh: tuple[int, int, int, int]
    """Visible box [x, y, w, h], pixels: x, y = min column, min row; w, h >= 1 (= mask.toBbox)."""
    size: tuple[int, int]
    """(height, width) of the image, pixels."""
    counts: str
    """COCO compressed RLE counts, byte-identical to pycocotools.mask.encode of the element's mask."""

    @property
    def rle(self) -> RleDict:
        """A fresh COCO RLE dict {"size": [h, w], "counts": str}."""
        return {"size": [self.size[0], self.size[1]], "counts": self.counts}


# --- one pass over the buffer -------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _scan_runs(element_index):
    """Runs of equal non-negative values in column-major order: (element, start, end) linear positions
    (end exclusive). Runs cross column boundaries exactly as COCO's flattened mask does."""
    h, w = element_index.shape
    cap = max(4096, (h * w) // 256)
    elem = np.empty(cap, np.int64)
    start = np.empty(cap, np.int64)
    end = np.empty(cap, np.int64)
    tile = np.empty((_STRIP, h), element_index.dtype)
    n, cur, run_start = 0, -1, 0
    for x0 in range(0, w, _STRIP):
        x1 = min(w, x0 + _STRIP)
        if cap - n < (x1 - x0) * h + 1:  # room for the worst case, so the hot loop never grows arrays
            cap = 2 * cap + (x1 - x0) * h
            elem, start, end = _grown(elem, n, cap), _grown(start, n, cap), _grown(end, n, cap)
        cur, run_start, n = _scan_strip(element_index, tile, x0, x1, cur, run_start, elem, start, end, n)
    if cur >= 0:
        elem[n], start[n], end[n] = cur, run_start, h * w
        n += 1
    return elem[:n], start[:n], end[:n]


@numba.njit(cache=True, nogil=True)
def _scan_strip(element_index, tile, x0, x1, cur, run_start, elem, start, end, n):
    # A column at a time strides through memory; copying the strip row by row (one cache line a row)
    # into a column-major tile keeps both the reads and the scan sequential.
    h = element_index.shape[0]
    for y in range(h):
        for j in range(x1 - x0):
            tile[j, y] = element_index[y, x0 + j]
    for j in range(x1 - x0):
        column = (x0 + j) * h
        for y in range(h):
            v = tile[j, y]
            if v != cur:
                if cur >= 0:
                    elem[n], start[n], end[n] = cur, run_start, column + y
                    n += 1
                cur, run_start = v, column + y
    return cur, run_start, n


@numba.njit(cache=True, nogil=True)
def _grown(array, n, cap):
    out = np.empty(cap, array.dtype)
    out[:n] = array[:n]
    return out


@numba.njit(cache=True, nogil=True)
def _leb128(x, out, p):
    """pycocotools rleToString for one (delta) count: 5 bits a char, bit 0x20 = more, +48."""
    more = True
    while more:
        c = x & 0x1F
        x >>= 5
        if c & 0x10:
            more = x != -1
        else:
            more = x != 0
        if more:
            c |= 0x20
        out[p] = c + 48
        p += 1
    return p


@numba.njit(cache=True, nogil=True)
def _encode_groups(slot, start, end, n_slots, h, w):
    """Group runs by slot (counting sort, stable so runs stay in scan order) and write, per slot, its
    area, box and compressed counts. Returns (area, bbox (n, 4), text, text_start, text_end)."""
    total = h * w
    n_runs = np.zeros(n_slots + 1, np.int64)
    for i in range(slot.size):
        n_runs[slot[i] + 1] += 1
    for s in range(n_slots):
        n_runs[s + 1] += n_runs[s]
    fill = n_runs[:-1].copy()
    order = np.empty(slot.size, np.int64)
    for i in range(slot.size):
        order[fill[slot[i]]] = i
        fill[slot[i]] += 1
    area = np.zeros(n_slots, np.int64)
    bbox = np.zeros((n_slots, 4), np.int64)
    text = np.empty(13 * (2 * slot.size + n_slots) + 16, np.uint8)  # <= 13 chars per int64
    text_start = np.zeros(n_slots, np.int64)
    text_end = np.zeros(n_slots, np.int64)
    p = 0
    for s in range(n_slots):
        first, last = n_runs[s], n_runs[s + 1]
        if first == last:
            continue
        text_start[s] = p
        x0, y0, x1, y1 = w, h, -1, -1
        k = 0  # index of the next count
        prev1 = 0  # count k-1
        prev2 = 0  # count k-2
        cursor = 0
        for j in range(first, last):
            r = order[j]
            a, b = start[r], end[r]
            for count in (a - cursor, b - a):
                x = count - prev2 if k > 2 else count
                p = _leb128(x, text, p)
                prev2 = prev1
                prev1 = count
                k += 1
            cursor = b
            area[s] += b - a
            xa, xb = a // h, (b - 1) // h
            if xa != xb:
                ya, yb = 0, h - 1
            else:
                ya, yb = a % h, (b - 1) % h
            x0, x1 = min(x0, xa), max(x1, xb)
            y0, y1 = min(y0, ya), max(y1, yb)
        if cursor < total:
            count = total - cursor
            x = count - prev2 if k > 2 else count
            p = _leb128(x, text, p)
        text_end[s] = p
        bbox[s, 0], bbox[s, 1], bbox[s, 2], bbox[s, 3] = x0, y0, x1 - x0 + 1, y1 - y0 + 1
    return area, bbox, text[:p], text_start, text_end


def extract_labels(element_index: IndexBuffer) -> dict[int, ElementLabel]:
    """Every visible element's label, from one column-major pass over the buffer.

    Parameters
    ----------
    element_index : (height, width) int
        Element index per pixel; negative values (-1) mean no element.

    Returns
    -------
    element -> ElementLabel, in ascending element order. The cost is one pass over the pixels plus work
    proportional to the number of runs; no per-element full-image mask is made.
    """
    index = np.asarray(element_index)
    if index.ndim != 2 or not np.issubdtype(index.dtype, np.integer):
        raise ValueError(f"element_index must be a 2-D integer array, got {index.dtype} shape {index.shape}")
    if index.dtype != np.int32 and index.dtype != np.int64:
        index = index.astype(np.int64)
    h, w = index.shape
    if h == 0 or w == 0:
        return {}
    elem, start, end = _scan_runs(index)
    if elem.size == 0:
        return {}
    max_id = int(elem.max())
    if max_id < _COUNTING_SORT_MAX_ID:
        slot, ids = elem, None
        n_slots = max_id + 1
    else:
        ids, slot = np.unique(elem, return_inverse=True)
        n_slots = len(ids)
    area, bbox, text, t0, t1 = _encode_groups(slot.astype(np.int64), start, end, n_slots, h, w)
    present = np.flatnonzero(area) if ids is None else np.arange(n_slots)
    raw = text.tobytes()
    labels: dict[int, ElementLabel] = {}
    for s in present.tolist():
        element = s if ids is None else int(ids[s])
        box = bbox[s]
        labels[element] = ElementLabel(
            element=element, area_px=int(area[s]),
            bbox_xywh=(int(box[0]), int(box[1]), int(box[2]), int(box[3])),
            size=(h, w), counts=raw[t0[s]:t1[s]].decode("ascii"))
    return labels


# --- decoding an element's RLE over its box only ---------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _counts_from_string(s):
    """pycocotools rleFrString: compressed counts (uint8 codes) -> uncompressed counts."""
    counts = np.empty(s.size, np.int64)
    m = 0
    p = 0
    while p < s.size:
        x = 0
        k = 0
        more = True
        while more:
            c = np.int64(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = (c & 0x20) != 0
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= np.int64(-1) << (5 * k)
        if m > 2:
            x += counts[m - 2]
        counts[m] = x
        m += 1
    return counts[:m]


@numba.njit(cache=True, nogil=True)
def _fill_box(counts, h, x0, y0, box_w, box_h):
    """The RLE's foreground inside the box [x0, x0 + box_w) x [y0, y0 + box_h) as a (box_h, box_w)
    uint8 array (C order, ready for OpenCV)."""
    crop = np.zeros((box_h, box_w), np.uint8)
    pos = 0
    for k in range(counts.size):
        n = counts[k]
        if k % 2 == 1:
            a, b = pos, pos + n
            while a < b:
                x = a // h
                y = a % h
                stop = min(b, (x + 1) * h)
                for yy in range(y, y + stop - a):
                    crop[yy - y0, x - x0] = 1
                a = stop
        pos += n
    return crop


def decode_box(label_or_rle: ElementLabel | RleDict) -> tuple[npt.NDArray[np.uint8], int, int]:
    """(mask (bh, bw) uint8 of the visible box, x0, y0): the RLE decoded over its box only."""
    counts, h, _ = _counts_and_size(label_or_rle)
    x0, y0, bw, bh = _bbox_from_counts(counts, h)
    return _fill_box(counts, h, x0, y0, bw, bh), x0, y0


def _bbox_from_counts(counts: npt.NDArray[np.int64], h: int) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the foreground runs (column-major, odd entries), (0, 0, 0, 0) when empty."""
    x0, y0, w, bh = _bbox_of_runs(np.asarray(counts, np.int64), int(h))
    return int(x0), int(y0), int(w), int(bh)


@numba.njit(cache=True, nogil=True)
def _bbox_of_runs(counts, h):
    x0, y0, x1, y1 = -1, h, -1, -1
    pos = 0
    for k in range(counts.size):
        n = counts[k]
        if k % 2 == 1 and n > 0:
            a, b = pos, pos + n - 1  # first and last pixel of the run
            xa, xb = a // h, b // h
            ya, yb = (a % h, b % h) if xa == xb else (0, h - 1)  # a run over a column break spans all rows
            x0 = xa if x0 < 0 else min(x0, xa)
            x1, y0, y1 = max(x1, xb), min(y0, ya), max(y1, yb)
        pos += n
    if x0 < 0:
        return 0, 0, 0, 0
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


def mask_box(obj: ElementLabel | RleDict | npt.NDArray[np.bool_]) -> tuple[npt.NDArray[np.uint8], int, int]:
    """(mask (bh, bw) uint8 of the foreground's box, x0, y0) of a label, an RLE or an (h, w) mask."""
    if isinstance(obj, (ElementLabel, dict)):
        return decode_box(obj)
    mask = np.asarray(obj)
    if mask.ndim != 2:
        raise ValueError(f"a mask must be 2-D, got shape {mask.shape}")
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return np.zeros((0, 0), np.uint8), 0, 0
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    return np.ascontiguousarray(mask[y0:y1, x0:x1] != 0, np.uint8), int(x0), int(y0)


# --- the convex hull -------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _column_extents(counts, h, x0, box_w):
    """Per column of the box: first row and one past the last row of the foreground (top = h when the
    column is empty), straight from the runs, without decoding the mask."""
    top = np.full(box_w, h, np.int64)
    bottom = np.zeros(box_w, np.int64)
    pos = 0
    for k in range(counts.size):
        n = counts[k]
        if k % 2 == 1 and n > 0:
            a, b = pos, pos + n - 1  # first and last pixel of the run
            xa, xb = a // h - x0, b // h - x0
            top[xa] = min(top[xa], a % h)
            bottom[xb] = max(bottom[xb], b % h + 1)
            if xb > xa:
                bottom[xa] = h
                top[xb] = 0
                for x in range(xa + 1, xb):
                    top[x], bottom[x] = 0, h
        pos += n
    return top, bottom


def _counts_and_size(obj: ElementLabel | RleDict) -> tuple[npt.NDArray[np.int64], int, int]:
    rle = obj.rle if isinstance(obj, ElementLabel) else obj
    h, w = (int(v) for v in rle["size"])
    raw = rle["counts"]
    if isinstance(raw, (str, bytes)):
        counts = _counts_from_string(np.frombuffer(raw.encode("ascii") if isinstance(raw, str) else raw, np.uint8))
    else:
        counts = np.asarray(raw, np.int64)
    if int(counts.sum()) != h * w:
        raise ValueError(f"RLE counts sum to {int(counts.sum())}, not height x width = {h * w}")
    return counts, h, w


def convex_hull(label_or_mask_rle: ElementLabel | RleDict | npt.NDArray[np.bool_]) -> list[float]:
    """Convex hull of the visible pixels as a flat [x1, y1, x2, y2, ...] polygon of pixel corners, so it
    encloses every pixel (the paper's label polygon); [] for an empty mask. From an RLE it works on the
    runs (per-column extents), never on a decoded mask."""
    if isinstance(label_or_mask_rle, (ElementLabel, dict)):
        counts, h, _ = _counts_and_size(label_or_mask_rle)
        x0, _, box_w, _ = _bbox_from_counts(counts, h)
        if box_w == 0:
            return []
        top, bottom = _column_extents(counts, h, x0, box_w)
    else:
        crop, x0, y0 = mask_box(label_or_mask_rle)
        if crop.size == 0:
            return []
        top = crop.argmax(axis=0) + y0
        bottom = np.where(crop.any(axis=0), crop.shape[0] - crop[::-1].argmax(axis=0) + y0, top)
    cols = np.flatnonzero(bottom > top)
    hull = cv2.convexHull(_hull_candidates(cols + x0, top[cols].astype(np.int64), bottom[cols].astype(np.int64)))
    return [float(v) for v in hull.reshape(-1)]


@numba.njit(cache=True, nogil=True)
def _hull_candidates(cols, top, bottom):
    """The pixel corners of columns `cols` (ascending, each with rows top..bottom-1) that can be vertices
    of their convex hull, (k, 2) int32 x, y: the convex chain over the highest corner at each x and the
    one under the lowest. The hull of these is the hull of all 4 corners of every column (OpenCV
    gives the same polygon for both), from O(columns) points instead of 4 per column."""
    n = cols.size
    xs = np.empty(2 * n, np.int64)
    high = np.empty(2 * n, np.int64)  # smallest y (image rows grow downwards)
    low = np.empty(2 * n, np.int64)
    m = 0
    for k in range(n):
        for x in (cols[k], cols[k] + 1):  # the column's left and right edges
            if m > 0 and xs[m - 1] == x:
                high[m - 1] = min(high[m - 1], top[k])
                low[m - 1] = max(low[m - 1], bottom[k])
            else:
                xs[m], high[m], low[m] = x, top[k], bottom[k]
                m += 1
    out = np.empty((2 * m, 2), np.int32)
    count = 0
    for ys, sign in ((high, 1), (low, -1)):  # monotone chains (Andrew): convex towards the outside
        start = count
        for i in range(m):
            while count - start >= 2:
                ox, oy = out[count - 2, 0], out[count - 2, 1]
                ax, ay = out[count - 1, 0], out[count - 1, 1]
                cross = (ax - ox) * (ys[i] - oy) - (ay - oy) * (xs[i] - ox)
                if sign * cross > 0:
                    break
                count -= 1
            out[count, 0], out[count, 1] = xs[i], ys[i]
            count += 1
    return out[:count]
