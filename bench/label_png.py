"""A photo's two label PNGs (semantic, instance) from a rendered element index buffer: bimlabel's encoder
(bimlabel_core.labels.label_png, one pass over the buffer) beside OpenCV's cv2.imencode of the two value
images (made beforehand, not timed), in the same run on the same buffers; and whether both decode the
same."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bench.common import median_time, write_result
from bench.render import POSE, camera, frame_scene
from bimlabel_core.labels.label_png import encode_label_pngs
from bimlabel_core.render.base import get_renderer


def _tables(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A semantic table (a category id per element, some unlabelled) and an instance table (1..n)."""
    elements = int(index.max()) + 1
    rng = np.random.default_rng(0)
    semantic = rng.integers(1, 9, elements).astype(np.uint8)
    semantic[::7] = 255
    instance = np.zeros(elements, np.uint16)
    visible = np.unique(index[index >= 0])
    instance[visible] = np.arange(1, len(visible) + 1)
    return semantic, instance


def _value_images(index: np.ndarray, tables: tuple[np.ndarray, ...]) -> list[np.ndarray]:
    return [np.where(index >= 0, table[np.maximum(index, 0)], 0).astype(table.dtype) for table in tables]


def _opencv(images: list[np.ndarray]) -> list[bytes]:
    out = []
    for image in images:
        ok, data = cv2.imencode(".png", image)
        assert ok
        out.append(data.tobytes())
    return out


def bench_label_png(quick: bool = False) -> Path:
    repeat = 3 if quick else 7
    renderer = get_renderer("numba", frame_scene(61_000))
    rows = {}
    for width, height in ((1920, 1080), (5472, 3648)):
        index = renderer.render(camera(width, height), POSE, with_depth=False).element_index
        tables = _tables(index)
        images = _value_images(index, tables)  # made beforehand: OpenCV's figure is its encoding alone
        ours, theirs = encode_label_pngs(index, list(tables)), _opencv(images)
        same = all(np.array_equal(cv2.imdecode(np.frombuffer(a, np.uint8), cv2.IMREAD_UNCHANGED),
                                  cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED))
                   for a, b in zip(ours, theirs, strict=True))
        t_ours = median_time(lambda i=index, t=tables: encode_label_pngs(i, list(t)), repeat=repeat)
        t_cv2 = median_time(lambda m=images: _opencv(m), repeat=repeat)
        rows[f"{width}x{height}"] = {
            "visible_elements": int(len(np.unique(index[index >= 0]))), "decoded_equal": same,
            "bimlabel_s": round(t_ours, 4), "opencv_s": round(t_cv2, 4), "speedup": round(t_cv2 / t_ours, 2),
            "bimlabel_bytes": sum(map(len, ours)), "opencv_bytes": sum(map(len, theirs)),
        }
    note = ("both PNGs of one photo per figure; opencv_s is cv2.imencode of the two value images alone "
            "(their lookup, 33 ms at 20 MP with the numba kernel used before this encoder, is not counted)")
    return write_result("label_png", {"label_png": rows, "note": note})
