"""Fixed overhead of a run: a one-photo `bimlabel label`, without and with the local server, beside
`python -c "import prefect"` and `bimlabel --help` in the same run (issue: fast start); what a
rerun with nothing changed adds per 1,000 photos: a site of RERUN_PHOTOS small photos rerun beside
the one-photo site, alternately, on the same server; and a one-photo run into a new output folder with
the model already in the user's model cache (issue #20), alternately with `import prefect`, beside the
same run with an empty model cache. The model cache is the bench's own (BIMLABEL_CACHE_DIR)."""

from __future__ import annotations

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

RERUN_PHOTOS = 1000
"""Photos of the rerun site: 480 x 320 copies of one JPEG (a rerun decodes none), 63 batches of 16."""


def _run(command: list[str], env: dict, timeout: float = 600) -> None:
    """Run a command; a failure raises naming it, with the end of its stderr."""
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)}: exit {done.returncode}: {done.stderr[-2000:]}")


def _seconds(command: list[str], env: dict, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        _run(command, env)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _rerun_site(folder: Path, photos: int) -> Path:
    """A local site of `photos` photos around a ~10k-triangle frame model, everything due."""
    import numpy as np

    from bench.pipeline_site import (
        SiteSpec,
        camera_of,
        copy_photos,
        facade_orbit,
        write_dense_model,
        write_jpeg,
        write_reconstruction,
        write_site_file,
    )

    spec = SiteSpec(photos=photos, width=480, height=320, target_triangles=10_000,
                    camera_params=(320.0, 320.0, 240.0, 160.0, -0.02, 0.01, 0.0002, -0.0001))
    model = folder / "model" / "frame.ifc"
    bbox = np.array(write_dense_model(model, spec)["bbox_m"])
    names = [f"IMG_{k:05d}.jpg" for k in range(photos)]
    jpeg = folder / "source.jpg"
    write_jpeg(jpeg, spec)
    copy_photos(jpeg, folder / "photos", names)
    sparse = write_reconstruction(folder / "sparse", camera_of(spec), names, facade_orbit(bbox, spec))
    return write_site_file(folder, "rerun", model, str(folder / "photos"), sparse, "nobody", "UNUSED")


def _alternating(commands: dict[str, list[str]], env: dict, repeat: int) -> dict[str, float]:
    """Median wall time of each command, the commands run in turn `repeat` times (same load for all)."""
    times: dict[str, list[float]] = {key: [] for key in commands}
    for _ in range(repeat):
        for key, command in commands.items():
            times[key].append(_seconds(command, env, 1))
    return {key: statistics.median(values) for key, values in times.items()}


def _fresh_out(cli: list[str], site: Path, folder: Path, env: dict, repeat: int) -> dict[str, float]:
    """Median wall times of a one-photo run into a new output folder each time, with the model in the
    user cache (warm) and with an empty one (cold), each beside `import prefect`, all in turn."""
    times: dict[str, list[float]] = {"import_prefect": [], "warm": [], "cold": []}
    for k in range(repeat):
        times["import_prefect"].append(_seconds([sys.executable, "-c", "import prefect"], env, 1))
        for kind in ("warm", "cold"):
            run_env = {**env, CACHE_ENV: str(folder / f"cold-cache-{k}")} if kind == "cold" else env
            out = folder / f"fresh-{kind}-{k}"
            times[kind].append(_seconds([*cli, "label", str(site), "--out", str(out), "--quiet"], run_env, 1))
    return {key: statistics.median(values) for key, values in times.items()}


def bench_startup(quick: bool = False) -> Path:
    repeat = 2 if quick else 3
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        settings = DemoSettings(dates=("2026-06-15",), photos_per_ring=1, ring_heights_m=(8.0,), width=640,
                                height=480, camera_params=(500.0, 500.0, 320.0, 240.0, -0.08, 0.015, 0.0, 0.0))
        site = make_demo_site(folder / "site", settings, run_sfm=False)["truth"]
        env = {**os.environ, "PREFECT_HOME": str(folder / "prefect"), CACHE_ENV: str(folder / "user-cache")}
        env.pop("PREFECT_API_URL", None)
        cli = [sys.executable, "-m", "flows.cli"]
        label = [*cli, "label", str(site), "--out", str(folder / "out"), "--quiet"]
        _run(label, env)  # the database, and the model into the user cache
        fresh = _fresh_out(cli, site, folder, env, repeat)  # the run above put the model in the user cache
        rows = {
            "label_one_photo_fresh_out_cached_model_s": fresh["warm"],
            "label_one_photo_fresh_out_empty_model_cache_s": fresh["cold"],
            "import_prefect_beside_fresh_out_s": fresh["import_prefect"],
            "fresh_out_cached_model_vs_import_prefect": fresh["warm"] / fresh["import_prefect"],
            "import_prefect_s": _seconds([sys.executable, "-c", "import prefect"], env, repeat),
            "help_s": _seconds([*cli, "--help"], env, repeat),
            "dry_run_s": _seconds([*cli, "label", str(site), "--dry-run"], env, repeat),
            "label_one_photo_no_server_s": _seconds(label, env, repeat),
        }
        many = _rerun_site(folder / "rerun-site", RERUN_PHOTOS)
        rerun = [*cli, "label", str(many), "--out", str(folder / "out"), "--quiet"]
        start = time.perf_counter()
        _run(rerun, env, timeout=1800)
        rows["rerun_site_first_run_s"] = time.perf_counter() - start
        subprocess.run([*cli, "server", "start", "--port", "14321"], env=env, check=True, capture_output=True,
                       timeout=300)
        try:
            rows["label_one_photo_with_server_s"] = _seconds(label, env, repeat)
            both = _alternating({"one": label, "many": rerun}, env, repeat)
        finally:
            subprocess.run([*cli, "server", "stop"], env=env, capture_output=True, timeout=60)
    rows[f"rerun_{RERUN_PHOTOS}_photos_with_server_s"] = both["many"]
    rows["rerun_one_photo_beside_it_s"] = both["one"]
    rows["rerun_added_per_1000_photos_s"] = (both["many"] - both["one"]) * 1000 / (RERUN_PHOTOS - 1)
    goals = {"label_one_photo_no_server_s": 5.0, "label_one_photo_with_server_s": 2.0, "help_s": 0.5,
             "rerun_added_per_1000_photos_s": 1.0}
    ratio_goals = {"fresh_out_cached_model_vs_import_prefect": 5.0}
    meets = {k: rows[k] <= v for k, v in {**goals, **ratio_goals}.items()}
    return write_result("startup", {"startup": rows, "goals_s": goals, "goals_ratio": ratio_goals,
                                    "rerun_photos": RERUN_PHOTOS, "meets": meets})
