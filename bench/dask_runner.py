"""The thread runner beside a 2-worker local Dask cluster (prefect-dask) on the same workload (issue #9).

Workload: the demo site, 2 dates x 32 photos of 1280 x 960 (2 x 16 with quick), true poses, labelled by
`bimlabel label --batch-size 8` in a fresh output folder each run (nothing cached), once with
`--runner threads` and once with `--runner dask` (a temporary LocalCluster of 2 worker processes).
Figures: wall time of the whole command per runner (median of `repeat`), dask / threads, and what one
fresh process pays before its first photo, which each Dask worker pays once per run: importing the
labeller, building the renderer of an observation (a process's LabellingState keeps it, so a worker builds
it once per observation, not per batch), the first render (numba loads its cached kernels and the
camera's ray grid and tile pyramid are built) and a second render of the same photo; for the demo
model and for a 100k-triangle frame (bench.render.frame_scene) at the same image size.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from bimlabel_core.files.user_cache import CACHE_ENV
from bimlabel_core.synth.demo_site import DemoSettings, make_demo_site

REPO = Path(__file__).resolve().parents[1]
BATCH_SIZE = 8
COLD_PROCESS = """
import json, sys, time
start = time.perf_counter()
import numpy as np
import pyarrow.parquet as pq
from bimlabel_core.labels.label_batch import LabelJob
from bimlabel_core.labels.labelling_state import LabellingState
from bimlabel_core.cameras.poses import read_camera_table
imported = time.perf_counter()
model_folder, states, cameras = sys.argv[1:4]
job = LabelJob(model_folder=model_folder, states_path=states, cameras_path=cameras, image_names=(),
               images_dir="", observation_date="", site="", categories=())
state = LabellingState()
model = state.model(model_folder)
exists = np.asarray(pq.read_table(states).column("exists").to_numpy(zero_copy_only=False), bool)
loaded = time.perf_counter()
renderer = state.renderer(job, model, exists)
built = time.perf_counter()
pose = read_camera_table(cameras)[0]
renderer.render(pose.camera, pose.cam_from_world)
first = time.perf_counter()
renderer.render(pose.camera, pose.cam_from_world)
second = time.perf_counter()
from bench.render import POSE, camera, frame_scene
from bimlabel_core.render.base import get_renderer
scene, cam = frame_scene(100_000), camera(pose.camera.width, pose.camera.height)
start_big = time.perf_counter()
big = get_renderer("numba", scene)
built_big = time.perf_counter()
big.render(cam, POSE)
first_big = time.perf_counter()
big.render(cam, POSE)
second_big = time.perf_counter()
print(json.dumps({
    "import_s": imported - start, "image_size": [pose.camera.width, pose.camera.height],
    "demo_model": {"triangles": len(model.faces), "model_load_s": loaded - imported,
                   "renderer_build_s": built - loaded, "first_render_s": first - built,
                   "second_render_s": second - first},
    "frame_100k": {"triangles": len(scene.faces), "renderer_build_s": built_big - start_big,
                   "first_render_s": first_big - built_big, "second_render_s": second_big - first_big}}))
"""


def _label(site: Path, out: Path, runner: str, env: dict) -> float:
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "flows.cli", "label", str(site), "--out", str(out), "--quiet",
                             "--batch-size", str(BATCH_SIZE), "--runner", runner], env=env, cwd=REPO,
                            capture_output=True, text=True, timeout=1800)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise RuntimeError(f"--runner {runner} exited {result.returncode}: {result.stderr[-2000:]}")
    return seconds


def _digest(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*.json"))}


def bench_dask_runner(quick: bool = False) -> Path:
    repeat = 1 if quick else 3
    settings = DemoSettings(photos_per_ring=8 if quick else 16)
    photos = len(settings.dates) * len(settings.ring_heights_m) * settings.photos_per_ring
    with tempfile.TemporaryDirectory(prefix="bimlabel-bench-dask-") as folder:
        folder = Path(folder)
        site = make_demo_site(folder / "site", settings, run_sfm=False)["truth"]
        env = {**os.environ, "PREFECT_HOME": str(folder / "prefect"), CACHE_ENV: str(folder / "user-cache")}
        env.pop("PREFECT_API_URL", None)
        _label(site, folder / "warm-up", "threads", env)  # database, numba caches
        times: dict[str, list[float]] = {"threads": [], "dask": []}
        for k in range(repeat):
            for runner in times:
                times[runner].append(_label(site, folder / f"{runner}-{k}", runner, env))
        annotations = [_digest(folder / f"{r}-0" / "demo_truth" / "dataset" / "annotations") for r in times]
        cache = folder / "threads-0" / "demo_truth" / "cache"
        date = settings.dates[-1]
        model_folder = next(p for p in (folder / "user-cache" / "models").glob("bim-*") if p.is_dir())
        cold = subprocess.run([sys.executable, "-c", COLD_PROCESS, str(model_folder),
                               str(cache / "observations" / date / "states.parquet"),
                               str(cache / "observations" / date / "cameras.parquet")],
                              env=env, cwd=REPO, capture_output=True, text=True, timeout=600, check=True)
    wall = {runner: statistics.median(values) for runner, values in times.items()}
    result = {
        "workload": {"photos": photos, "image_size": [settings.width, settings.height], "batch_size": BATCH_SIZE,
                     "batches": photos // BATCH_SIZE, "dask_workers": 2, "repeat": repeat},
        "wall_s": wall, "runs_s": times, "images_per_s": {r: photos / s for r, s in wall.items()},
        "dask_over_threads": wall["dask"] / wall["threads"],
        "identical_annotations": annotations[0] == annotations[1],
        "fresh_process": json.loads(cold.stdout),
        "note": "whole `bimlabel label` commands (Prefect start-up included); dask also starts its cluster and "
                "2 worker processes that import and load their kernels; the machine's cores are shared (load_*)",
    }
    return write_result("dask", result)


if __name__ == "__main__":
    print(bench_dask_runner(quick="--quick" in sys.argv).read_text())
