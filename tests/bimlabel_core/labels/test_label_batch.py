"""run_label_job on a real small batch: photos that do not decode fail alone, output files are named by
the whole photo name (output_names), the decode checks are queued a bounded number ahead, and what the
process keeps between batches (LabellingState) is reused, bounded and released."""

import json
import re
import sys
import threading
from concurrent.futures import Future
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bimlabel_core.bim.ifc_model import IngestSettings
from bimlabel_core.bim.model_cache import load_model, model_cache_folder
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.cameras.poses import ImagePose, camera_table, write_camera_table
from bimlabel_core.labels.label_batch import decode_checks, run_label_job
from bimlabel_core.labels.label_job import LabelJob, camera_rows_by_name
from bimlabel_core.labels.labelling_state import LabellingState
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import orbit
from tests.bimlabel_core.files.test_image_header import garbled_entropy_data, scan_truncated_at_half

CAMERA = Camera("PINHOLE", 160, 120, np.array([110.0, 110.0, 80.0, 60.0]))


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> dict:
    """A wall and two columns (cached model folder), all built and labelled, and a camera per view."""
    folder = tmp_path_factory.mktemp("label-batch")
    builder = ModelBuilder.new()
    builder.box("IfcWall", "wall", (-3.0, 1.0, 0.0), (6.0, 0.2, 3.0))
    builder.box("IfcColumn", "column A", (-1.5, -0.2, 0.0), (0.4, 0.4, 3.0))
    builder.box("IfcColumn", "column B", (1.1, -0.2, 0.0), (0.4, 0.4, 3.0))
    paths = [builder.write(folder / "model.ifc")]
    model = load_model(paths, IngestSettings(), folder / "models")
    states = folder / "states.parquet"
    pq.write_table(pa.table({"global_id": model.column("global_id"), "exists": [True] * model.num_elements,
                             "labelled": [True] * model.num_elements}), states)
    return {"folder": folder, "model_folder": str(model_cache_folder(paths, IngestSettings(), folder / "models")),
            "states": str(states), "categories": tuple(sorted(set(model.column("category"))))}


def photo_bytes(seed: int, ext: str = ".jpg") -> bytes:
    """A photo-like 160 x 120 image (smooth colour and noise), encoded by OpenCV."""
    rng = np.random.default_rng(seed)
    image = cv2.resize(rng.integers(0, 256, (15, 20, 3), dtype=np.uint8), (CAMERA.width, CAMERA.height),
                       interpolation=cv2.INTER_CUBIC)
    image = cv2.add(image, rng.integers(0, 16, image.shape, dtype=np.uint8))
    return cv2.imencode(ext, image)[1].tobytes()


def batch_job(site: dict, folder: Path, photos: dict[str, bytes], **settings) -> LabelJob:
    """A LabelJob over `photos` (name -> file bytes) written under folder/images, the views orbiting the
    elements."""
    images = folder / "images"
    for name, data in photos.items():
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        (images / name).write_bytes(data)
    views = orbit([0.0, 0.0, 1.5], 7.0, [1.5], per_ring=len(photos), target_height_m=1.5)
    cameras = write_camera_table(camera_table([ImagePose(name, CAMERA, pose[:3])
                                               for name, pose in zip(photos, views, strict=True)]),
                                 folder / "cameras.parquet")
    return LabelJob(model_folder=site["model_folder"], states_path=site["states"], cameras_path=str(cameras),
                    image_names=tuple(photos), images_dir=str(images), observation_date="2026-04-15",
                    site="test", categories=site["categories"], min_visible_px=20,
                    camera_rows=tuple(camera_rows_by_name(cameras).values()), **settings)


def test_two_photos_that_do_not_decode_fail_alone_and_the_other_fourteen_are_labelled(site, tmp_path):
    photos = {f"p{k:02d}.jpg": photo_bytes(k) for k in range(16)}
    photos["p05.jpg"] = garbled_entropy_data(photos["p05.jpg"])
    photos["p11.jpg"] = scan_truncated_at_half(photos["p11.jpg"])
    job = batch_job(site, tmp_path, photos, overlay_names=("p00.jpg", "p08.jpg"))
    out = tmp_path / "batch"
    records = run_label_job(job, out, LabellingState())

    failed = dict(records["failed"])
    assert sorted(failed) == ["p05.jpg", "p11.jpg"]
    for name, reason in failed.items():
        assert reason.startswith(f"{tmp_path / 'images' / name}: the JPEG does not decode: Corrupt JPEG data")
        assert "\n" not in reason
        assert not (out / "semantic" / f"{name}.png").exists() and not (out / "instances" / f"{name}.png").exists()
    labelled = [r["name"] for r in records["images"]]
    assert labelled == [n for n in photos if n not in failed]
    assert sum(len(r["labels"]) for r in records["images"]) >= 14  # every view shows an element
    for name in labelled:
        for kind in ("semantic", "instances"):
            png = cv2.imread(str(out / kind / f"{name}.png"), cv2.IMREAD_UNCHANGED)
            assert png.shape == (CAMERA.height, CAMERA.width)
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["p00.jpg.jpg", "p08.jpg.jpg"]
    assert json.loads((out / "records.json").read_text()) == records


def test_x_jpg_and_x_png_in_one_batch_write_distinct_label_pngs(site, tmp_path):
    job = batch_job(site, tmp_path, {"x.jpg": photo_bytes(1), "x.png": photo_bytes(2, ".png")})
    out = tmp_path / "batch"
    records = run_label_job(job, out, LabellingState())

    assert records["failed"] == [] and [r["name"] for r in records["images"]] == ["x.jpg", "x.png"]
    for kind in ("semantic", "instances"):
        assert sorted(p.name for p in (out / kind).iterdir()) == ["x.jpg.png", "x.png.png"]
    jpg_view = cv2.imread(str(out / "instances" / "x.jpg.png"), cv2.IMREAD_UNCHANGED)
    png_view = cv2.imread(str(out / "instances" / "x.png.png"), cv2.IMREAD_UNCHANGED)
    assert not np.array_equal(jpg_view, png_view)  # two views, each its own file


def test_overlays_and_crops_of_a_photo_in_a_sub_folder_are_named_by_its_whole_name(site, tmp_path):
    job = batch_job(site, tmp_path, {"a/b.jpg": photo_bytes(3), "c.jpg": photo_bytes(4)}, crops=True,
                    overlay_names=("a/b.jpg",))
    out = tmp_path / "batch"
    records = run_label_job(job, out, LabellingState())

    assert records["failed"] == []
    assert (out / "semantic" / "a" / "b.jpg.png").is_file() and (out / "overlays" / "a" / "b.jpg.jpg").is_file()
    crops = sorted(str(p.relative_to(out / "crops")) for p in (out / "crops").rglob("*.jpg"))
    expected = sorted(f"{label['category']}/{prefix}{label['ifc_guid'].replace('$', '-')}.jpg"
                      for record, prefix in zip(records["images"], ["a__b.jpg_", "c.jpg_"], strict=True)
                      for label in record["labels"])
    assert crops == expected and crops


def test_a_missing_photo_fails_alone_naming_its_file(site, tmp_path):
    job = batch_job(site, tmp_path, {"p0.jpg": photo_bytes(0), "p1.jpg": photo_bytes(1)})
    (tmp_path / "images" / "p0.jpg").unlink()
    records = run_label_job(job, tmp_path / "batch", LabellingState())

    assert [r["name"] for r in records["images"]] == ["p1.jpg"]
    assert records["failed"][0][0] == "p0.jpg" and str(tmp_path / "images" / "p0.jpg") in records["failed"][0][1]


class RecordingPool:
    """A pool that runs nothing: it records what was submitted and hands out unfinished futures."""

    def __init__(self):
        self.submitted: list[Path] = []

    def submit(self, function, photo):
        self.submitted.append(photo)
        return Future()


def test_decode_checks_are_queued_two_photos_ahead_and_handed_out_in_order():
    pool = RecordingPool()
    photos = [Path(f"p{k}.jpg") for k in range(5)]
    checks = decode_checks(pool, photos, ahead=2)
    handed = [next(checks)]
    assert pool.submitted == photos[:3]  # the first photo's check, and the next two queued
    handed.append(next(checks))
    assert pool.submitted == photos[:4]
    handed += list(checks)
    assert pool.submitted == photos and len(handed) == 5 and len(set(map(id, handed))) == 5


def test_a_check_that_fails_raises_from_its_future_and_names_the_photo(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    good, bad = tmp_path / "good.jpg", tmp_path / "bad.jpg"
    good.write_bytes(photo_bytes(0))
    bad.write_bytes(scan_truncated_at_half(photo_bytes(0)))
    with ThreadPoolExecutor(1) as pool:
        first, second = decode_checks(pool, [good, bad], ahead=2)
        assert first.result() is None
        with pytest.raises(ValueError, match=f"^{re.escape(str(bad))}: the JPEG does not decode: Corrupt JPEG data"):
            second.result()


def label_pngs(folder: Path) -> dict[str, bytes]:
    """Every label PNG of a batch folder, by its path in the folder."""
    return {str(p.relative_to(folder)): p.read_bytes() for kind in ("semantic", "instances")
            for p in sorted((folder / kind).rglob("*.png"))}


def test_batches_of_one_observation_share_their_renderers_until_the_state_is_released(site, tmp_path):
    state = LabellingState()
    first = batch_job(site, tmp_path / "a", {"p0.jpg": photo_bytes(0), "p1.jpg": photo_bytes(1)},
                      overlay_names=("p0.jpg",))
    run_label_job(first, tmp_path / "a" / "batch", state)
    assert state.renderers_held == 2  # the tie order and the reversed one of the overlay photo
    second = batch_job(site, tmp_path / "b", {"p2.jpg": photo_bytes(2)})
    run_label_job(second, tmp_path / "b" / "batch", state)
    assert state.renderers_held == 2  # same model, states and settings: the same renderer

    state.release()
    assert state.renderers_held == 0
    run_label_job(first, tmp_path / "a" / "again", state)
    assert label_pngs(tmp_path / "a" / "again") == label_pngs(tmp_path / "a" / "batch")


def test_a_state_keeping_one_renderer_forgets_the_oldest_and_labels_alike(site, tmp_path):
    photos = {"p0.jpg": photo_bytes(0), "p1.jpg": photo_bytes(1)}
    job = batch_job(site, tmp_path, photos, overlay_names=("p0.jpg",))
    kept = run_label_job(job, tmp_path / "kept", LabellingState())
    state = LabellingState(renderers_kept=1)
    tight = run_label_job(job, tmp_path / "tight", state)

    assert state.renderers_held == 1
    assert tight == kept and label_pngs(tmp_path / "tight") == label_pngs(tmp_path / "kept")


def test_a_photo_waits_for_a_free_slot_and_gets_the_buffers_the_last_one_left():
    state = LabellingState(photos_in_flight=1)
    entered, release, order = threading.Event(), threading.Event(), []

    def first():
        with state.photo_slot() as scratch:
            order.append(("first", id(scratch)))
            entered.set()
            release.wait(10)
            order.append(("first done", id(scratch)))

    thread = threading.Thread(target=first)
    thread.start()
    entered.wait(10)
    threading.Timer(0.2, release.set).start()
    with state.photo_slot() as scratch:
        order.append(("second", id(scratch)))
    thread.join()
    assert [step for step, _ in order] == ["first", "first done", "second"]
    assert len({buffers for _, buffers in order}) == 1


def test_a_backend_whose_package_is_missing_is_one_clear_error_and_writes_nothing(site, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "moderngl", None)  # import moderngl raises ImportError
    monkeypatch.delitem(sys.modules, "bimlabel_core.render.opengl", raising=False)
    job = batch_job(site, tmp_path, {"p00.jpg": photo_bytes(0)}, backend="opengl")
    with pytest.raises(ValueError, match="renderer backend 'opengl' needs a package that is missing"):
        run_label_job(job, tmp_path / "batch", LabellingState())
    assert not (tmp_path / "batch").exists()
