"""A camera of its own per photo (COLMAP's default without single_camera), beside one shared camera.

The Tekla model of ../shared/data (184k triangles, 1 mm plates), photos of 5472 x 3648 on local disk,
`bimlabel label` (a subprocess, fresh output folder, the model already in the user cache) on runs of 10
and 34 photos: the marginal seconds per photo are (t34 - t10) / 24 (24 photos, so that a run's noise of a
few seconds moves the figure little). The same photos and poses run with one
shared OPENCV camera and with a camera per photo (PINHOLE, SIMPLE_RADIAL, OPENCV and FULL_OPENCV in turn,
each photo's parameters a little different, as bundle adjustment leaves them), the runs alternating so
that both see the same load. Beside them, in the same run, the per-pixel reference on the same views:
one Embree ray per pixel through the lens model (the goal's measure), and the `reference` backend (that
plus its exact tie rule), seconds per photo.
Goals (issue #20): own cameras >= 12x faster per photo than the reference, <= 1.25x the shared camera.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import write_result
from bench.pipeline_site import OBSERVATION_DATE, SiteSpec, copy_photos, facade_orbit, write_jpeg
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.synth.demo_site import write_reconstruction

REPO = Path(__file__).resolve().parents[1]
TEKLA = REPO.parent / "shared" / "data" / "ifc" / "samples" / "tekla_mini_project.ifc"
RUNS = (10, 34)
"""Photos per run: both above the 8 overlay photos of a date, so the marginal photos have none."""
GOALS = {"reference_over_own_camera": 12.0, "own_over_shared_camera": 1.25}


def own_cameras(count: int, width: int, height: int) -> list[Camera]:
    """A camera per photo: four lens models in turn, parameters jittered per photo."""
    rng = np.random.default_rng(20)
    cameras = []
    for k in range(count):
        f = 3650.0 * (1 + rng.normal(0, 0.002))
        cx, cy = width / 2 + rng.normal(0, 2.0), height / 2 + rng.normal(0, 2.0)
        k1, k2 = -0.02 + rng.normal(0, 0.002), 0.01 + rng.normal(0, 0.001)
        model = ("PINHOLE", "SIMPLE_RADIAL", "OPENCV", "FULL_OPENCV")[k % 4]
        params = {"PINHOLE": [f, f * 1.0004, cx, cy], "SIMPLE_RADIAL": [f, cx, cy, k1],
                  "OPENCV": [f, f * 1.0004, cx, cy, k1, k2, 0.0002, -0.0001],
                  "FULL_OPENCV": [f, f * 1.0004, cx, cy, k1, k2, 0.0002, -0.0001, 0.001, 0.0, 0.0, 0.0]}[model]
        cameras.append(Camera(model, width, height, np.array(params)))
    return cameras


def _site(folder: Path, cameras, names: list[str], poses: list[np.ndarray], photos: Path) -> Path:
    folder.mkdir(parents=True)
    shutil.copyfile(TEKLA, folder / TEKLA.name)
    sparse = write_reconstruction(folder / "sparse", cameras, names, poses)
    text = (f'name = "cameras"\nifc = ["{TEKLA.name}"]\n\n[labels]\nmin_visible_px = 100\n\n'
            f'[[observations]]\ndate = {OBSERVATION_DATE}\nimages = "{photos}"\n'
            f'reconstruction = "{sparse.relative_to(folder)}"\nregistration = "identity"\n')
    (folder / "site.toml").write_text(text)
    return folder / "site.toml"


def _label_s(site: Path, out: Path, env: dict) -> float:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "flows.cli", "label", str(site), "--out", str(out), "--quiet"],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=1200)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"bimlabel label {site} exited {done.returncode}: {done.stderr[-2000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return seconds


def _reference_s_per_photo(folder: Path, cameras: list[Camera], poses: list[np.ndarray]) -> dict:
    """Seconds per photo of the per-pixel reference on the same views: one Embree ray per pixel along
    the lens model's ray (cam_from_img of every pixel centre, one cast: the plain nearest surface), and
    the `reference` backend (the same plus its exact tie rule, more casts per pixel)."""
    from bimlabel_core.bim.ifc_model import IngestSettings
    from bimlabel_core.bim.model_cache import load_model
    from bimlabel_core.render import reference
    from bimlabel_core.render.base import Scene, get_renderer

    model = load_model([TEKLA], IngestSettings(), folder / "reference-model")
    scene = Scene.from_model(model)
    backend = get_renderer("reference", scene)
    embree = reference._embree_scene(scene.vertices_m.astype(np.float64), scene.faces)

    def one_ray_per_pixel(camera: Camera, pose: np.ndarray) -> None:
        centre, directions, _ = backend._world_rays(camera, pose)
        reference._cast(embree, centre, directions)

    timed: dict = {"one_ray_per_pixel": [], "reference_backend": []}
    one_ray_per_pixel(cameras[0], poses[0])
    backend.render(cameras[0], poses[0])  # builds its Embree scenes
    for camera, pose in zip(cameras[1:3], poses[1:3], strict=True):
        for key, run in (("one_ray_per_pixel", one_ray_per_pixel), ("reference_backend", backend.render)):
            start = time.perf_counter()
            run(camera, pose)
            timed[key].append(time.perf_counter() - start)
    return {key: statistics.median(values) for key, values in timed.items()}


def bench_camera_per_photo(quick: bool = False) -> Path:
    repeat = 2 if quick else 3
    spec = SiteSpec(photos=max(RUNS), facade_distance_m=12.0, ring_heights_m=(1.6, 6.0, 12.0))
    with tempfile.TemporaryDirectory(prefix="bimlabel-bench-cameras-") as work:
        work = Path(work)
        env = {**os.environ, "PREFECT_HOME": str(work / "prefect"), "BIMLABEL_CACHE_DIR": str(work / "user-cache")}
        env.pop("PREFECT_API_URL", None)
        from bimlabel_core.bim.ifc_model import IngestSettings
        from bimlabel_core.bim.model_cache import load_model

        bbox = np.array(load_model([TEKLA], IngestSettings(), work / "bbox-model").bbox_m())
        poses = facade_orbit(bbox, spec)
        names = [f"IMG_{k:05d}.jpg" for k in range(spec.photos)]
        jpeg = work / "source.jpg"
        write_jpeg(jpeg, spec)
        copy_photos(jpeg, work / "photos", names)
        own = own_cameras(spec.photos, spec.width, spec.height)
        shared = Camera("OPENCV", spec.width, spec.height, np.array(spec.camera_params))
        sites = {}
        for kind, cameras in (("own", own), ("shared", shared)):
            for n in RUNS:
                chosen = cameras[:n] if isinstance(cameras, list) else cameras
                sites[(kind, n)] = _site(work / f"site-{kind}-{n}", chosen, names[:n], poses[:n], work / "photos")
        for n in RUNS:  # the model into the user cache, and numba's kernels compiled in both of their variants
            _label_s(sites[("shared", n)], work / f"warm-{n}", env)  # (one photo in flight, or one per core)
        times: dict = {key: [] for key in sites}
        for k in range(repeat):
            for key, site in sites.items():
                times[key].append(_label_s(site, work / f"out-{key[0]}-{key[1]}-{k}", env))
        wall = {f"{kind}_{n}_photos_s": round(statistics.median(times[(kind, n)]), 2) for kind, n in sites}
        marginal = {kind: (statistics.median(times[(kind, RUNS[1])]) - statistics.median(times[(kind, RUNS[0])]))
                    / (RUNS[1] - RUNS[0]) for kind in ("own", "shared")}
        reference = _reference_s_per_photo(work, own, poses)
    result = {
        "model": "tekla_mini_project.ifc (184k triangles)", "image_size": [spec.width, spec.height],
        "lens_models_own": sorted({c.model for c in own}), "wall": wall, "repeat": repeat,
        "marginal_s_per_photo": {kind: round(v, 3) for kind, v in marginal.items()},
        "reference_embree_s_per_photo": {key: round(v, 3) for key, v in reference.items()},
        "reference_over_own_camera": round(reference["one_ray_per_pixel"] / marginal["own"], 2),
        "own_over_shared_camera": round(marginal["own"] / marginal["shared"], 3),
        "goals": GOALS,
    }
    return write_result("camera_per_photo_quick" if quick else "camera_per_photo", result)
