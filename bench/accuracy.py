"""Label accuracy with real SfM in the loop, on the federated Schependomlaan model (issue: inverse
photogrammetry end to end): photo-like renders, pycolmap SfM, GCP registration from camera centres with
GPS-like noise, labels from the estimated poses validated against labels from the true poses."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import write_result

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "ifc" / "schependomlaan"
WORK = Path(__file__).resolve().parent / ".work" / "accuracy"


def bench_accuracy(quick: bool = False) -> Path:
    import pycolmap

    from bimlabel_core.bim.ifc_model import IngestSettings
    from bimlabel_core.bim.model_cache import load_model
    from bimlabel_core.cameras.camera_models import Camera
    from bimlabel_core.dataset.writer import read_dataset
    from bimlabel_core.synth.demo_site import _observation, _write_gcp, write_reconstruction
    from bimlabel_core.synth.photos import PhotoRenderer
    from bimlabel_core.synth.sfm import run_sfm
    from bimlabel_core.synth.trajectory import camera_centre, orbit
    from bimlabel_core.validation.validate import validate_labels

    files = sorted(SHARED.glob("*.ifczip"))
    if WORK.exists():
        shutil.rmtree(WORK)
    (WORK / "model").mkdir(parents=True)
    for path in files:
        shutil.copy(path, WORK / "model" / path.name)
    model = load_model(sorted((WORK / "model").glob("*.ifczip")), IngestSettings(), WORK / "cache")
    width, height = (1024, 768) if quick else (1600, 1200)
    f = 0.8 * width
    camera = Camera("OPENCV", width, height, np.array([f, f, width / 2, height / 2, -0.05, 0.01, 0.0, 0.0]))
    (x0, y0, z0), (x1, y1, z1) = model.bbox_m()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, z0])
    per_ring = 10 if quick else 14
    poses = orbit(centre, 1.35 * max(x1 - x0, y1 - y0), [z0 + 1.8, z0 + 9.0, z1 + 6.0], per_ring,
                  target_height_m=z0 + 0.4 * (z1 - z0))
    names = [f"p{k:03d}.jpg" for k in range(len(poses))]
    date = "2015-10-01"
    start = time.perf_counter()
    photos = PhotoRenderer(model)
    for name, pose in zip(names, poses, strict=True):
        photos.write(camera, pose, WORK / "photos" / date / name)
    t_photos = time.perf_counter() - start
    truth = write_reconstruction(WORK / "truth" / date, camera, names, poses)
    start = time.perf_counter()
    sparse = run_sfm(WORK / "photos" / date, WORK / "sfm" / date, camera)
    t_sfm = time.perf_counter() - start
    gcp = _write_gcp(pycolmap, sparse, dict(zip(names, poses, strict=True)), WORK / "sfm" / "gcp.csv", 0.02,
                     np.random.default_rng(0))
    ifc = ", ".join(f'"model/{p.name}"' for p in files)
    for site, reconstruction, registration in (("truth", truth, '"identity"'),
                                               ("sfm", sparse, f'{{gcp = "{gcp.relative_to(WORK)}"}}')):
        text = f'name = "{site}"\nifc = [{ifc}]\n\n[labels]\nmin_visible_px = 100\n\n'
        (WORK / f"{site}.toml").write_text(text + _observation(date, reconstruction, registration, WORK))
        subprocess.run([sys.executable, "-m", "flows.cli", "label", str(WORK / f"{site}.toml"), "--out",
                        str(WORK / "out"), "--quiet"], check=True, capture_output=True, timeout=3600)
    auto, manual = read_dataset(WORK / "out" / "sfm" / "dataset"), read_dataset(WORK / "out" / "truth" / "dataset")
    summary = validate_labels(auto, manual, min_area_px=2000).summary()
    reconstruction = pycolmap.Reconstruction(str(sparse))
    registration = json.loads((WORK / "out" / "sfm" / "cache" / "observations" / date / "registration.json")
                              .read_text())
    world_from_sfm = np.array(registration["world_from_sfm"])
    errors = []
    for image in reconstruction.images.values():
        estimated = world_from_sfm[:3, :3] @ image.projection_center() + world_from_sfm[:3, 3]
        errors.append(np.linalg.norm(estimated - camera_centre(poses[names.index(image.name)])))
    result = {
        "photos": len(names), "size": [width, height], "registered": reconstruction.num_reg_images(),
        "sfm_reprojection_error_px": reconstruction.compute_mean_reprojection_error(),
        "registration_rms_m": registration["residual_rms_m"],
        "camera_centre_error_m": {"median": float(np.median(errors)), "max": float(np.max(errors))},
        "labels_min_area_px": 2000,
        "p_o": {k: summary[k] for k in ("count", "p_o_mean", "p_o_median", "p_o_p05", "p_o_min", "iou_mean")},
        "seconds": {"photos": t_photos, "sfm": t_sfm},
        "goals": {"p_o_mean": 0.98, "p_o_p05": 0.93, "p_o_min": 0.85, "paper_p_o_mean": 0.917},
    }
    return write_result("accuracy", result)
