"""Fixed overhead of a run: a one-photo `bimlabel label`, without and with the local server, beside
`python -c "import prefect"` and `bimlabel --help` in the same run (issue: fast start)."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from bimlabel_core.synth.demo_site import DemoSettings, make_demo_site


def _seconds(command: list[str], env: dict, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(command, env=env, check=True, capture_output=True, timeout=600)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_startup(quick: bool = False) -> Path:
    repeat = 2 if quick else 3
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        settings = DemoSettings(dates=("2026-06-15",), photos_per_ring=1, ring_heights_m=(8.0,), width=640,
                                height=480, camera_params=(500.0, 500.0, 320.0, 240.0, -0.08, 0.015, 0.0, 0.0))
        site = make_demo_site(folder / "site", settings, run_sfm=False)["truth"]
        env = {**os.environ, "PREFECT_HOME": str(folder / "prefect")}
        env.pop("PREFECT_API_URL", None)
        cli = [sys.executable, "-m", "flows.cli"]
        label = [*cli, "label", str(site), "--out", str(folder / "out"), "--quiet"]
        subprocess.run(label, env=env, check=True, capture_output=True, timeout=600)  # database, caches
        rows = {
            "import_prefect_s": _seconds([sys.executable, "-c", "import prefect"], env, repeat),
            "help_s": _seconds([*cli, "--help"], env, repeat),
            "dry_run_s": _seconds([*cli, "label", str(site), "--dry-run"], env, repeat),
            "label_one_photo_no_server_s": _seconds(label, env, repeat),
        }
        subprocess.run([*cli, "server", "start", "--port", "14321"], env=env, check=True, capture_output=True,
                       timeout=300)
        try:
            rows["label_one_photo_with_server_s"] = _seconds(label, env, repeat)
        finally:
            subprocess.run([*cli, "server", "stop"], env=env, capture_output=True, timeout=60)
    goals = {"label_one_photo_no_server_s": 5.0, "label_one_photo_with_server_s": 2.0, "help_s": 0.5}
    return write_result("startup", {"startup": rows, "goals_s": goals,
                                    "meets": {k: rows[k] <= v for k, v in goals.items()}})
