"""Label quality on the realistic synthetic site (#23): photos of the world as built (deviations,
unmodelled occluders, a real camera's effects), real pycolmap SfM, labels from the design, validated
against the labels of the world itself. The figures of the labels from the true poses stand beside
those from the SfM poses, so that pose error and what the design does not hold are told apart."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.common import write_result

WORK = Path(__file__).resolve().parent / ".work" / "realistic_site"
KEYS = ("count", "matched", "missed", "extra", "p_o_mean", "p_o_p05", "iou_mean", "precision_mean",
        "pixel_precision", "boundary_f_mean", "images_matched", "images_only_in_manual")


OCCLUSION = ("points", "multiview")


def _with_occlusion(site: Path, occlusion: str) -> Path:
    """A copy of the site file as site demo_realistic_<occlusion> with [labels] occlusion (any value)."""
    text = site.read_text()
    if text.count('name = "demo_realistic"') != 1 or text.count("[labels]") != 1:
        raise RuntimeError(f"{site}: not the realistic site file this benchmark knows")
    text = text.replace('name = "demo_realistic"', f'name = "demo_realistic_{occlusion}"')
    path = site.with_name(f"occlusion_{occlusion}.toml")
    path.write_text(text.replace("[labels]", f'[labels]\nocclusion = "{occlusion}"'))
    return path


def _bimlabel(*args) -> None:
    result = subprocess.run([sys.executable, "-m", "flows.cli", *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"bimlabel {' '.join(map(str, args))}: {result.stderr.strip()[-2000:]}")


def _coco(out: Path, name: str, path: Path) -> Path:
    documents = [json.loads((out / name / "dataset" / "annotations" / f"instances_{s}.json").read_text())
                 for s in ("train", "val", "test")]
    merged = {k: [r for d in documents for r in d[k]] for k in ("images", "annotations")}
    merged["categories"] = documents[0]["categories"]
    path.write_text(json.dumps(merged))
    return path


def _validate(out: Path, auto: str, truth: str) -> dict:
    from bimlabel_core.validation.validate import validate_labels

    auto_doc = json.loads(_coco(out, auto, WORK / f"{auto}.json").read_text())
    truth_doc = json.loads(_coco(out, truth, WORK / f"{truth}.json").read_text())
    summary = validate_labels(auto_doc, truth_doc).summary()
    return {k: summary[k] for k in KEYS}


def _site(settings) -> tuple[dict, float | None]:
    """The site's files, made anew (and the seconds it took), or with BIMLABEL_BENCH_REUSE_SITE=1 the ones
    an earlier run made of the same settings (None seconds): the SfM takes minutes."""
    import os

    from bimlabel_core.synth.demo_site import make_demo_site

    stamp = WORK / "site" / "settings.txt"
    if os.environ.get("BIMLABEL_BENCH_REUSE_SITE") == "1" and stamp.is_file() and stamp.read_text() == repr(settings):
        if (WORK / "out").exists():
            shutil.rmtree(WORK / "out")
        site = WORK / "site"
        return {"site": site / "site.toml", "truth": site / "truth.toml", "model": site / "model" / "frame.ifc",
                "world": site / "world" / "world.ifc"}, None
    if WORK.exists():
        shutil.rmtree(WORK)
    WORK.mkdir(parents=True)
    start = time.perf_counter()
    files = make_demo_site(WORK / "site", settings, run_sfm=True)
    stamp.write_text(repr(settings))
    return files, time.perf_counter() - start


def bench_realistic_site(quick: bool = False) -> Path:
    import dataclasses

    from bimlabel_core.synth.demo_site import DemoSettings

    settings = DemoSettings(realistic=True)
    if quick:
        settings = dataclasses.replace(settings, photos_per_ring=8, width=800, height=600,
                                       camera_params=(625.0, 625.0, 400.0, 300.0, -0.08, 0.015, 0.0005, -0.0003))
    files, made_s = _site(settings)
    naive = files["truth"].with_name("naive.toml")  # the design with the true poses
    text = files["truth"].read_text()
    for old, new in (('"world/world.ifc"', '"model/frame.ifc"'),
                     ('name = "demo_realistic_truth"', 'name = "demo_realistic_true_poses"')):
        if text.count(old) != 1:
            raise RuntimeError(f"{files['truth']}: {old} is not there once; the naive site would not be the design's")
        text = text.replace(old, new)
    naive.write_text(text)
    sites = [files["truth"], naive, files["site"]]
    for occlusion in OCCLUSION:  # the SfM site with each occlusion method
        sites.append(_with_occlusion(files["site"], occlusion))
    out = WORK / "out"
    timings = {}
    for site in sites:
        start = time.perf_counter()
        _bimlabel("label", site, "--out", out, "--quiet")
        timings[site.stem] = round(time.perf_counter() - start, 1)
    truth = "demo_realistic_truth"
    deviations = json.loads((WORK / "site" / "world" / "deviations.json").read_text())
    figures = {
        "photos": len(settings.dates) * len(settings.ring_heights_m) * settings.photos_per_ring,
        "image_px": f"{settings.width} x {settings.height}",
        "deviations": {kind: sum(any(d.startswith(prefix) for d in v) for v in deviations.values())
                       for kind, prefix in (("moved", "moved"), ("turned", "turned"), ("part_height", "built to"),
                                            ("missing", "missing"))},
        "naive_true_poses": _validate(out, "demo_realistic_true_poses", truth),
        "naive_sfm_poses": _validate(out, "demo_realistic", truth),
        **{f"{occlusion}_sfm_poses": _validate(out, f"demo_realistic_{occlusion}", truth) for occlusion in OCCLUSION},
        "labelling_time_ratio": {occlusion: round(timings[f"occlusion_{occlusion}"] / timings["site"], 2)
                                 for occlusion in OCCLUSION},
        "seconds": {"site_and_sfm": None if made_s is None else round(made_s, 1),
                    **{f"label_{k}": v for k, v in timings.items()}},
        "note": "naive: no occlusion handling, no pose refinement; points / multiview: [labels] occlusion, "
                "SfM poses (#23 goals: precision >= 0.97, IoU >= 0.95); labelling_time_ratio: the whole "
                "bimlabel label run of the site with the method over the one without, 1280 x 960 photos",
    }
    return write_result("realistic_site", figures)
