"""Tests of bimlabel_core.runs.observation_batches and observation_manifest: an observation's photos in
batches with the site's settings, the batches an earlier run labelled, and the manifest of the run."""

import datetime as dt
import json
import os
from pathlib import Path

import numpy as np
import pytest

from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.cameras.poses import ImagePose, camera_table, write_camera_table
from bimlabel_core.config.site import LabelSettings, Observation, RegistrationSpec, RenderSettings, read_site
from bimlabel_core.labels.batch_summary import RECORDS_FILE
from bimlabel_core.runs.observation_batches import observation_batches
from bimlabel_core.runs.observation_manifest import read_manifests, write_manifest
from bimlabel_core.storage.photos import RemoteFile

CAMERA = Camera("PINHOLE", 160, 120, np.array([110.0, 110.0, 80.0, 60.0]))
NAMES = [f"p{k:02d}.jpg" for k in range(10)]
DATE = dt.date(2026, 4, 15)


@pytest.fixture()
def inputs(tmp_path) -> dict:
    """A camera table posing NAMES, an element-states file and a photo folder listing all but p07."""
    poses = [ImagePose(name, CAMERA, np.hstack([np.eye(3), [[0.0], [0.0], [float(k)]]])) for k, name in
             enumerate(NAMES)]
    cameras = write_camera_table(camera_table(poses), tmp_path / "cameras.parquet")
    states = tmp_path / "states.parquet"
    states.write_bytes(b"states")
    listed = [RemoteFile(name, 1000 + k, 1_700_000_000_000_000 + k) for k, name in enumerate(NAMES) if k != 7]
    return {"cameras": str(cameras), "states": str(states), "listed": listed, "cache": tmp_path / "cache"}


def _observation(images: str) -> Observation:
    return Observation(DATE, images, "/sfm", RegistrationSpec("identity"))


LABELS = LabelSettings()
RENDER = RenderSettings(batch_size=4)


def _plan(inputs, images="/photos", labels=LABELS, render=RENDER):
    return observation_batches("site", _observation(images), labels, render, "/cache/models/bim-1", ("wall",),
                               inputs["states"], inputs["cameras"], NAMES, inputs["listed"], inputs["cache"])


def test_posed_photos_on_the_source_go_in_batches_of_batch_size_with_the_sites_settings(inputs):
    labels = LabelSettings(min_visible_px=7, min_visib_fract=0.25, crops=True)
    render = RenderSettings(backend="reference", batch_size=4, prefer=("b.ifc",), tie_tolerance_m=0.002)
    plan = _plan(inputs, labels=labels, render=render)
    found = [n for n in NAMES if n != "p07.jpg"]
    assert [b.job.image_names for b in plan.batches] == [tuple(found[0:4]), tuple(found[4:8]), tuple(found[8:])]
    assert [b.name for b in plan.batches] == ["site-2026-04-15-0000", "site-2026-04-15-0001", "site-2026-04-15-0002"]
    assert plan.missing == (("p07.jpg", "photo missing on the image source"),) and plan.posed == 10
    job = plan.batches[0].job
    assert (job.backend, job.min_visible_px, job.min_visib_fract, job.crops, job.prefer, job.tie_tolerance_m) == (
        "reference", 7, 0.25, True, ("b.ifc",), 0.002)
    assert (job.observation_date, job.site, job.images_dir, job.categories) == ("2026-04-15", "site", "/photos",
                                                                               ("wall",))
    assert job.photo_versions[0] == ("p00.jpg", "1000:1700000000000000")
    assert [p.name for p in plan.batches[0].photos] == list(job.image_names)
    # the overlay rule of the dataset: 8 of the 9 photos found, every 9 // 8 = 1st
    assert [n for b in plan.batches for n in b.job.overlay_names] == found[:8]
    assert not plan.images_in_cache and plan.images_dir == "/photos"
    assert plan.batches_dir == str(inputs["cache"] / "batches")


def test_a_batch_labelled_before_from_the_same_inputs_is_not_labelled_again(inputs):
    first = _plan(inputs)
    assert len(first.to_label) == 3 and first.labelled_folders == []
    done = first.batches[1].job.batch_folder(first.batches_dir)
    done.mkdir(parents=True)
    (done / RECORDS_FILE).write_text("{}")
    again = _plan(inputs)
    assert [b.labelled for b in again.batches] == [False, True, False]
    assert again.labelled_folders == [str(done)] and [b.name for b in again.to_label] == [
        "site-2026-04-15-0000", "site-2026-04-15-0002"]
    assert again.in_order([{"k": "earlier"}], [{"k": "a"}, {"k": "c"}]) == [{"k": "a"}, {"k": "earlier"}, {"k": "c"}]
    other = _plan(inputs, labels=LabelSettings(min_visible_px=5))  # other settings: another batch folder
    assert not any(b.labelled for b in other.batches)


def test_remote_photos_of_a_labelled_batch_must_still_be_in_the_photo_cache(inputs):
    url = "smb://nas/photos"
    plan = _plan(inputs, images=url)
    assert plan.images_in_cache and plan.images_dir == str(inputs["cache"] / "images" / "2026-04-15")
    batch = plan.batches[0]
    done = batch.job.batch_folder(plan.batches_dir)
    done.mkdir(parents=True)
    (done / RECORDS_FILE).write_text("{}")
    assert not _plan(inputs, images=url).batches[0].labelled  # labelled, but its photos are not fetched
    for photo in batch.photos:
        path = Path(plan.images_dir) / photo.name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x" * photo.size)
        os.utime(path, ns=(photo.modified_us * 1000, photo.modified_us * 1000))
    assert _plan(inputs, images=url).batches[0].labelled


def test_the_manifest_sums_the_batches_and_is_read_back_for_the_dataset(inputs, tmp_path):
    plan = _plan(inputs)
    results = [{"folder": f"/b{k}", "images": 4, "labels": 10 + k, "failed": [[f"x{k}.jpg", "truncated"]],
                "cached": k == 1} for k in range(3)]
    cameras = {"skipped": [["q.jpg", "no pose"]], "registration": {"method": "identity", "scale": 1.0}}
    states = {"counts": {"built": 3}, "unscheduled": 1}
    manifest = write_manifest(plan, results, cameras, states, inputs["cache"])
    assert manifest["batches"] == ["/b0", "/b1", "/b2"] and manifest["batches_total"] == 3
    assert (manifest["labelled_photos"], manifest["labels"], manifest["cached_batches"]) == (12, 33, 1)
    assert manifest["failed"] == [["p07.jpg", "photo missing on the image source"], ["x0.jpg", "truncated"],
                                  ["x1.jpg", "truncated"], ["x2.jpg", "truncated"]]
    assert manifest["registration"] == cameras["registration"] and manifest["element_states"] == {"built": 3}
    path = inputs["cache"] / "observations" / "2026-04-15" / "manifest.json"
    assert path.read_text() == json.dumps(manifest, indent=1, sort_keys=True) + "\n"
    site_file = tmp_path / "site.toml"
    site_file.write_text('name = "site"\nifc = "m.ifc"\n' + "".join(
        f'[[observations]]\ndate = {day}\nimages = "p"\nreconstruction = "r"\nregistration = "identity"\n'
        for day in ("2026-06-15", "2026-04-15")))
    assert read_manifests(read_site(site_file), inputs["cache"]) == [manifest]  # 2026-06-15 has none yet
