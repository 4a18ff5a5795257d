"""The decode check of a 20 MP photo (bimlabel_core.files.image_header.check_photo_decodes) beside the render
of that photo and beside a full OpenCV decode; and what the check adds to a batch's loop, run before each
render on the same thread or ahead of the renders on its own thread (as run_label_job runs it).

The photo is a synthetic one (bimlabel_core.synth.photos) of the demo frame building, 5472 x 3648, JPEG
quality 92; the same pixels as PNG, and with sensor-like noise added (about the size of a camera's JPEG).
The render is the labelling render of the same model, camera and pose (element index, then the full
silhouettes of the visible elements)."""

from __future__ import annotations

import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from bench.common import median_time, write_result
from bench.render import camera
from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.files.image_header import check_photo_decodes
from bimlabel_core.labels.label_batch import CHECKS_AHEAD, decode_checks
from bimlabel_core.render.base import Scene, get_renderer
from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building
from bimlabel_core.synth.photos import PhotoRenderer
from bimlabel_core.synth.trajectory import look_at

WIDTH, HEIGHT = 5472, 3648


def _photo_files(folder: Path):
    """The model, camera, pose and the photo written as JPEG and PNG."""
    builder = ModelBuilder.new()
    frame_building(builder)
    model = read_models([builder.write(folder / "frame.ifc")])
    (x0, y0, _), (x1, y1, _) = model.bbox_m()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 2.5])
    pose = look_at(centre + [-14.0, -11.0, -0.7], centre)
    cam = camera(WIDTH, HEIGHT)
    image = PhotoRenderer(model).render(cam, pose)
    jpeg, png, noisy = folder / "photo.jpg", folder / "photo.png", folder / "noisy.jpg"
    jpeg.write_bytes(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes())
    png.write_bytes(cv2.imencode(".png", image)[1].tobytes())
    # sensor-like noise: a camera's 20 MP JPEG carries more entropy data than the smooth synthetic photo
    grain = np.random.default_rng(0).normal(0.0, 4.0, image.shape).astype(np.float32)
    grainy = np.clip(image.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    noisy.write_bytes(cv2.imencode(".jpg", grainy, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes())
    return model, cam, pose, jpeg, png, noisy


def _beside(render, check) -> float:
    """Wall time of one render with one check running on another thread at the same moment, seconds."""
    thread = threading.Thread(target=check)
    start = time.perf_counter()
    thread.start()
    render()
    thread.join()
    return time.perf_counter() - start


def _batch_loop(render, photos: list[Path], checks: Literal["none", "inline", "ahead"]) -> float:
    """Seconds per photo of a batch loop that renders each photo: without a check, with the check
    before each render on the same thread, or with the checks queued ahead on one check thread and
    waited for after each render, as run_label_job does."""
    start = time.perf_counter()
    if checks == "ahead":
        pool = ThreadPoolExecutor(max_workers=1)
        try:
            for decodes in decode_checks(pool, photos, CHECKS_AHEAD):
                render()
                decodes.result()
        finally:
            pool.shutdown(wait=True)
    elif checks == "inline":
        for photo in photos:
            check_photo_decodes(photo)
            render()
    elif checks == "none":
        for _ in photos:
            render()
    else:
        raise ValueError(f"checks must be 'none', 'inline' or 'ahead', got {checks!r}")
    return (time.perf_counter() - start) / len(photos)


def bench_decode_check(quick: bool = False) -> Path:
    repeat = 3 if quick else 7
    with tempfile.TemporaryDirectory(prefix="bimlabel-bench-decode-") as tmp:
        model, cam, pose, jpeg, png, noisy = _photo_files(Path(tmp))
        renderer = get_renderer("numba", Scene.from_model(model))
        visible = sorted(renderer.render(cam, pose, with_depth=False).visible_px)

        def render() -> None:
            renderer.render(cam, pose, with_depth=False)
            renderer.full_silhouette_px(cam, pose, visible)

        t_check = median_time(lambda: check_photo_decodes(jpeg), repeat=repeat)
        t_full = median_time(lambda: cv2.imread(str(jpeg), cv2.IMREAD_COLOR), repeat=repeat)
        t_reduced = median_time(lambda: cv2.imread(str(jpeg), cv2.IMREAD_REDUCED_GRAYSCALE_8), repeat=repeat)
        t_render = median_time(render, repeat=repeat)
        t_beside = median_time(lambda: _beside(render, lambda: check_photo_decodes(jpeg)), repeat=repeat, warmup=0)
        t_noisy_check = median_time(lambda: check_photo_decodes(noisy), repeat=repeat)
        t_noisy_full = median_time(lambda: cv2.imread(str(noisy), cv2.IMREAD_COLOR), repeat=repeat)
        t_png_check = median_time(lambda: check_photo_decodes(png), repeat=max(2, repeat // 2))
        t_png_full = median_time(lambda: cv2.imread(str(png), cv2.IMREAD_COLOR), repeat=max(2, repeat // 2))
        photos = [jpeg] * (4 if quick else 8)
        loops: dict[str, list[float]] = {"none": [], "inline": [], "ahead": []}
        for _ in range(2 if quick else 4):  # interleaved, so that a change of load hits all three alike
            for kind, times in loops.items():
                times.append(_batch_loop(render, photos, kind))
        loop_plain, loop_inline, loop_checked = (min(loops[k]) for k in ("none", "inline", "ahead"))
        result = {
            "photo": {"size": f"{WIDTH}x{HEIGHT}", "jpeg_mb": round(jpeg.stat().st_size / 1e6, 2),
                      "png_mb": round(png.stat().st_size / 1e6, 2), "visible_elements": len(visible)},
            "jpeg": {"check_s": round(t_check, 4), "cv2_full_decode_s": round(t_full, 4),
                     "cv2_reduced_grey_8_s": round(t_reduced, 4),
                     "check_vs_full_decode": round(t_check / t_full, 3)},
            "noisy_jpeg": {"jpeg_mb": round(noisy.stat().st_size / 1e6, 2), "check_s": round(t_noisy_check, 4),
                           "cv2_full_decode_s": round(t_noisy_full, 4)},
            "png": {"check_s": round(t_png_check, 4), "cv2_full_decode_s": round(t_png_full, 4)},
            "render": {"render_and_silhouettes_s": round(t_render, 4), "check_vs_render": round(t_check / t_render, 3),
                       "render_with_check_beside_s": round(t_beside, 4),
                       "check_hidden_fraction": round((t_render + t_check - t_beside) / t_check, 3)},
            "batch_loop": {"photos": len(photos), "render_only_s_per_photo": round(loop_plain, 4),
                           "check_inline_s_per_photo": round(loop_inline, 4),
                           "checks_ahead_s_per_photo": round(loop_checked, 4),
                           "added_inline_s_per_photo": round(loop_inline - loop_plain, 4),
                           "added_ahead_s_per_photo": round(loop_checked - loop_plain, 4)},
        }
    note = ("check_s: check_photo_decodes (JPEG: header walk, then libjpeg-turbo via simplejpeg at 1/8 scale in "
            "grey with warnings as errors; PNG: OpenCV's reduced grey decode, which decodes at full size first); "
            "render: the numba labelling render of the same view plus the visible elements' full silhouettes, "
            "over all cores; check_hidden_fraction: the share of the check's time that running it beside the "
            "render saved (negative: the check slowed the render's parallel kernels by more than its own time); "
            "batch_loop: the best of interleaved runs, each check before its render on the same thread (inline) "
            "or queued ahead on one thread as run_label_job does (ahead); label PNG writes not included")
    return write_result("decode_check", {"decode_check": result, "note": note})


if __name__ == "__main__":
    print(bench_decode_check().read_text())
