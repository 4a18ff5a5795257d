"""What [labels] occlusion costs per 20 MP photo (#23: at most twice the labelling time): the realistic
site at 5472 x 3648 px with its true poses and the points a perfect SfM would give, labelled without
occlusion and with each method, one after the other in the same run, after a warm-up run (numba's
compiled kernels, the model cache). Each is run twice: the second run finds every batch cached, so the
difference of the two is the labelling of the photos, without the start-up and the dataset."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.common import write_result
from bench.realistic_site import OCCLUSION, _with_occlusion

WORK = Path(__file__).resolve().parent / ".work" / "occlusion_cost"


def _label_seconds(site: Path, out: Path) -> float:
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "flows.cli", "label", str(site), "--out", str(out), "--quiet"],
                            capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"bimlabel label {site}: {result.stderr.strip()[-2000:]}")
    return time.perf_counter() - start


def bench_occlusion_cost(quick: bool = False) -> Path:
    from bimlabel_core.synth.demo_site import DemoSettings, make_demo_site

    if WORK.exists():
        shutil.rmtree(WORK)
    width, height = (2736, 1824) if quick else (5472, 3648)
    focal = 0.78 * width
    settings = dataclasses.replace(DemoSettings(realistic=True), width=width, height=height, dates=("2026-06-15",),
                                   photos_per_ring=4 if quick else 8,
                                   camera_params=(focal, focal, width / 2, height / 2, -0.08, 0.015, 0.0005, -0.0003))
    start = time.perf_counter()
    files = make_demo_site(WORK / "site", settings, run_sfm=False)
    made_s = time.perf_counter() - start
    photos = len(settings.ring_heights_m) * settings.photos_per_ring
    _label_seconds(files["site"], WORK / "out")  # warm-up
    seconds, runs = {}, {}
    for occlusion in ("none", *OCCLUSION):
        site = _with_occlusion(files["site"], occlusion)
        first = _label_seconds(site, WORK / "out")
        again = _label_seconds(site, WORK / "out")
        runs[occlusion] = {"first_s": round(first, 1), "cached_rerun_s": round(again, 1)}
        seconds[occlusion] = first - again
    figures = {
        "image_px": f"{width} x {height}", "photos": photos, "site_s": round(made_s, 1), "runs": runs,
        "labelling_s_per_photo": {k: round(v / photos, 2) for k, v in seconds.items()},
        "ratio_to_none": {k: round(seconds[k] / seconds["none"], 2) for k in OCCLUSION},
        "note": "labelling time: a bimlabel label run less its cached rerun (start-up, dataset), per photo, one "
                "observation with true poses; #23 goal: ratio <= 2",
    }
    (WORK / "figures.json").write_text(json.dumps(figures, indent=1))
    return write_result("occlusion_cost", figures)
