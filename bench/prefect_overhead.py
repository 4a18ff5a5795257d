"""Prefect's bookkeeping per photo beside the render time of a 5472 x 3648 photo (issue: Prefect
orchestration; goal <= 5 %), measured in the same run.

Bookkeeping is what a mapped task run costs when its body does nothing: creating the run, its state
changes and events, on the thread runner inside a real flow on the temporary local server a
`bimlabel label` run starts (started before the clock). A batch of photos is two task runs (fetch and
label), so a photo's share is their cost divided by the batch size, plus the observation subflow's own
cost shared by its photos.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import median_time, write_result
from bench.render import POSE, camera, frame_scene
from bimlabel_core.render.base import get_renderer

TASKS = 200
BATCH_SIZE = 16
PHOTOS_PER_OBSERVATION = 1300
GOAL_FRACTION = 0.05
TASK_RUNS_PER_BATCH = 2
"""label-<batch>, and fetch-<batch> on a remote image source."""

_PROBE = '''
import json, time
from flows.runtime import configure_prefect
configure_prefect(quiet=True)  # a temporary local server, as `bimlabel label` starts one
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.task_runners import ThreadPoolTaskRunner

@task(cache_policy=NO_CACHE)
def nothing(k: int) -> int:
    return k

@flow(task_runner=ThreadPoolTaskRunner(max_workers=4))
def mapped(n: int) -> float:
    start = time.perf_counter()
    futures = [nothing.submit(k) for k in range(n)]
    [f.result() for f in futures]
    return time.perf_counter() - start

@flow
def empty_subflow() -> None:
    return None

@flow
def parent(n: int) -> dict:
    mapped(4)  # warm
    tasks_s = mapped(n)
    start = time.perf_counter()
    for _ in range(5):
        empty_subflow()
    return {"tasks_s": tasks_s, "subflow_s": (time.perf_counter() - start) / 5}

print(json.dumps(parent(%d)))
'''


def bookkeeping(tasks: int) -> dict:
    """Seconds per mapped task run and per subflow run, in a fresh process with its own Prefect home."""
    with tempfile.TemporaryDirectory(prefix="bimlabel-bench-prefect-") as home:
        env = {**os.environ, "PREFECT_HOME": home}
        env.pop("PREFECT_API_URL", None)
        done = subprocess.run([sys.executable, "-c", _PROBE % tasks], env=env, capture_output=True, text=True,
                              check=True, timeout=600)
    probe = json.loads(done.stdout.strip().splitlines()[-1])
    return {"per_task_run_s": probe["tasks_s"] / tasks, "per_subflow_run_s": probe["subflow_s"]}


def bench_prefect_overhead(quick: bool = False) -> Path:
    costs = bookkeeping(TASKS // 2 if quick else TASKS)
    renderer = get_renderer("numba", frame_scene(100_000))
    cam = camera(5472, 3648)
    renderer.render(cam, POSE)
    render_s = median_time(lambda: renderer.render(cam, POSE), repeat=2 if quick else 3, warmup=0)
    per_photo = (TASK_RUNS_PER_BATCH * costs["per_task_run_s"] / BATCH_SIZE
                 + costs["per_subflow_run_s"] / PHOTOS_PER_OBSERVATION)
    fraction = per_photo / render_s
    return write_result("prefect_overhead", {
        "bookkeeping": costs, "batch_size": BATCH_SIZE, "photos_per_observation": PHOTOS_PER_OBSERVATION,
        "render_5472x3648_s": render_s, "prefect_per_photo_s": per_photo,
        "fraction_of_render": fraction, "goal_fraction": GOAL_FRACTION, "meets": fraction <= GOAL_FRACTION,
        "note": "per photo = 2 task runs (fetch, label) per batch / batch size + one subflow run per "
                "observation / its photos"})


if __name__ == "__main__":
    print(json.dumps(json.loads(bench_prefect_overhead(quick="--quick" in sys.argv).read_text()), indent=1))
