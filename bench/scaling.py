"""Scaling (issue: benchmarks): the per-photo work against triangle count and resolution, each beside
the cv2 painter's-algorithm rasteriser of the paper measured in the same run, and a run's peak memory
against the number of photos (it must stay flat: nothing per photo is kept).

Per-photo work is what a photo costs the label task's CPU: the z-buffer, the labels (RLE, boxes) and
the full silhouettes of the labelled elements on the 3x canvas.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import median_time, write_result
from bench.painter import painter_render
from bench.render import POSE, camera, frame_scene
from bimlabel_core.labels.element_labels import extract_labels
from bimlabel_core.render.base import get_renderer

TRIANGLES = (10_000, 100_000, 1_000_000)
RESOLUTIONS = {"1MP": (1224, 816), "5MP": (2736, 1824), "20MP": (5472, 3648)}
MIN_VISIBLE_PX = 100


def per_photo_s(renderer, cam, repeat: int) -> dict:
    """Median seconds of render, labels and silhouettes for one photo, and their sum."""
    rendering = renderer.render(cam, POSE)
    labelled = [e for e, n in rendering.visible_px.items() if n >= MIN_VISIBLE_PX]
    renderer.full_silhouette_px(cam, POSE, labelled)  # builds the canvas rays once (per camera)
    render_s = median_time(lambda: renderer.render(cam, POSE), repeat=repeat, warmup=0)
    labels_s = median_time(lambda: extract_labels(rendering.element_index), repeat=repeat, warmup=0)
    silhouettes_s = median_time(lambda: renderer.full_silhouette_px(cam, POSE, labelled), repeat=repeat, warmup=0)
    return {"render_s": render_s, "labels_s": labels_s, "silhouettes_s": silhouettes_s,
            "per_photo_s": render_s + labels_s + silhouettes_s, "labelled_elements": len(labelled)}


def painter_s(scene, cam) -> float:
    pinhole = camera(cam.width, cam.height, distorted=False)
    start = time.perf_counter()
    painter_render(scene.vertices_m, scene.faces, scene.face_element, pinhole.calibration_matrix(), POSE,
                   cam.width, cam.height)
    return time.perf_counter() - start


def memory_vs_photos(counts: tuple[int, ...]) -> dict:
    """Peak RSS (MB) of a real `bimlabel label` run on a generated 1 MP site of n photos, each n in a
    fresh process tree (ru_maxrss of the largest child)."""
    from bimlabel_core.synth.demo_site import DemoSettings, make_demo_site

    rows = {}
    with tempfile.TemporaryDirectory(prefix="bimlabel-bench-scaling-") as folder:
        folder = Path(folder)
        for n in counts:
            rings = (4.0, 8.0, 14.0, 22.0)
            per_ring = -(-n // len(rings))
            settings = DemoSettings(dates=("2026-06-15",), photos_per_ring=per_ring, ring_heights_m=rings,
                                    width=1224, height=816,
                                    camera_params=(900.0, 900.0, 612.0, 408.0, -0.05, 0.01, 0.0, 0.0))
            site = make_demo_site(folder / f"site-{n}", settings, run_sfm=False)["truth"]
            env = {**os.environ, "PREFECT_HOME": str(folder / "prefect")}
            env.pop("PREFECT_API_URL", None)
            code = ("import resource, subprocess, sys; "
                    f"subprocess.run([sys.executable, '-m', 'flows.cli', 'label', {str(site)!r}, '--out', "
                    f"{str(folder / f'out-{n}')!r}, '--quiet'], check=True, capture_output=True); "
                    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)")
            start = time.perf_counter()
            done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            photos = len(list((folder / f"site-{n}" / "photos").rglob("*.jpg")))
            rows[str(photos)] = {"peak_rss_mb": round(float(done.stdout.strip().splitlines()[-1]), 1),
                                 "wall_s": round(time.perf_counter() - start, 1)}
    return rows


def bench_scaling(quick: bool = False) -> Path:
    repeat = 2 if quick else 3
    result: dict = {"note": "per_photo_s = render + labels + full silhouettes of the labelled elements "
                            "(OPENCV camera, k1 = -0.1); painter = the paper's cv2 painter on the same scene "
                            "(pinhole, not exact), measured in the same run"}
    triangles = {}
    cam = camera(*RESOLUTIONS["20MP"])
    for target in TRIANGLES[:2] if quick else TRIANGLES:
        scene = frame_scene(target)
        row = per_photo_s(get_renderer("numba", scene), cam, repeat)
        row["painter_cv2_s"] = painter_s(scene, cam)
        row["render_speedup_vs_painter"] = row["painter_cv2_s"] / row["render_s"]
        triangles[str(len(scene.faces))] = row
    result["per_photo_vs_triangles_20MP"] = triangles
    scene = frame_scene(100_000)
    renderer = get_renderer("numba", scene)
    resolutions = {}
    for name, (width, height) in RESOLUTIONS.items():
        cam = camera(width, height)
        row = per_photo_s(renderer, cam, repeat)
        row["painter_cv2_s"] = painter_s(scene, cam)
        row["render_speedup_vs_painter"] = row["painter_cv2_s"] / row["render_s"]
        row["per_megapixel_s"] = row["per_photo_s"] / (width * height / 1e6)
        resolutions[name] = row
    result["per_photo_vs_resolution_100k_triangles"] = resolutions
    result["peak_memory_vs_photos_1MP"] = memory_vs_photos((8, 32) if quick else (8, 32, 128))
    peaks = [r["peak_rss_mb"] for r in result["peak_memory_vs_photos_1MP"].values()]
    result["memory_growth_ratio"] = round(max(peaks) / min(peaks), 3)
    return write_result("scaling", result)


if __name__ == "__main__":
    print(json.dumps(json.loads(bench_scaling(quick="--quick" in sys.argv).read_text()), indent=1))
