"""The clean demo site with the #23 options on (#23: it keeps p_o mean >= 0.98): the demo's design
photographed as it is, real pycolmap SfM, labelled without options, with [labels] occlusion =
"multiview" and [poses] refine = "icp", and with occlusion = "points", each validated against the
truth site's labels in the same run."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.common import write_result

WORK = Path(__file__).resolve().parent / ".work" / "clean_options"
KEYS = ("p_o_mean", "p_o_p05", "iou_mean", "precision_mean", "pixel_precision", "matched", "extra", "missed")
VARIANTS = {"none": ("", ""), "multiview_icp": ('occlusion = "multiview"', '[poses]\nrefine = "icp"\n'),
            "points": ('occlusion = "points"', "")}


def _bimlabel(*args) -> str:
    result = subprocess.run([sys.executable, "-m", "flows.cli", *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"bimlabel {' '.join(map(str, args))}: {result.stderr.strip()[-2000:]}")
    return result.stdout


def _merged(out: Path, name: str) -> Path:
    documents = [json.loads((out / name / "dataset" / "annotations" / f"instances_{s}.json").read_text())
                 for s in ("train", "val", "test")]
    merged = {k: [r for d in documents for r in d[k]] for k in ("images", "annotations")}
    merged["categories"] = documents[0]["categories"]
    path = WORK / f"{name}.json"
    path.write_text(json.dumps(merged))
    return path


def bench_clean_options(quick: bool = False) -> Path:
    import dataclasses

    from bimlabel_core.synth.demo_site import DemoSettings, make_demo_site

    if WORK.exists():
        shutil.rmtree(WORK)
    settings = DemoSettings() if not quick else dataclasses.replace(DemoSettings(), photos_per_ring=8)
    files = make_demo_site(WORK / "site", settings, run_sfm=True)
    out = WORK / "out"
    _bimlabel("label", files["truth"], "--out", out, "--quiet")
    truth = _merged(out, "demo_truth")
    text = files["site"].read_text()
    if text.count('name = "demo"') != 1 or text.count("[labels]") != 1:
        raise RuntimeError(f"{files['site']}: not the demo site file this benchmark knows")
    figures, seconds = {}, {}
    for variant, (labels, tail) in VARIANTS.items():
        name = f"demo_{variant}"
        site = files["site"].with_name(f"{name}.toml")
        site.write_text(text.replace('name = "demo"', f'name = "{name}"').replace("[labels]", f"[labels]\n{labels}")
                        + (f"\n{tail}" if tail else ""))
        start = time.perf_counter()
        _bimlabel("label", site, "--out", out, "--quiet")
        seconds[variant] = round(time.perf_counter() - start, 1)
        summary = json.loads(_bimlabel("validate", _merged(out, name), truth, "--json"))
        figures[variant] = {k: summary[k] for k in KEYS}
    refinement = {date.name: {k: v for k, v in json.loads((date / "registration.json").read_text())["refinement"]
                              .items() if k != "world_from_world"}
                  for date in sorted((out / "demo_multiview_icp" / "cache" / "observations").iterdir())}
    return write_result("clean_options", {
        "photos": len(settings.dates) * len(settings.ring_heights_m) * settings.photos_per_ring,
        "image_px": f"{settings.width} x {settings.height}", **figures, "label_seconds": seconds,
        "refinement": refinement,
        "note": "the clean demo site, SfM poses; #23 goal: p_o mean >= 0.98 with the options on",
    })
