"""Tests of bimlabel_core.dataset.writer: the streamed dataset from labelled batch folders, its reuse on a
rerun, how photos are placed, and two writers at once."""

import hashlib
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import ifcopenshell.guid
import numpy as np
import pytest

from bimlabel_core.dataset import placement, splits
from bimlabel_core.dataset import writer as dataset_writer
from bimlabel_core.dataset.writer import DatasetSettings, write_dataset
from bimlabel_core.files.atomic_files import TEMPORARY_PATTERN
from bimlabel_core.files.output_names import crop_prefix, label_png_name, overlay_name
from bimlabel_core.labels import coco
from bimlabel_core.labels.batch_summary import summary_bytes
from bimlabel_core.labels.element_labels import extract_labels
from tests.bimlabel_core.dataset.test_dataset import summary_in_memory

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")

H, W = 24, 32
CATEGORIES = ("wall", "column", "slab")
ELEMENTS = [("wall", "IfcWall"), ("column", "IfcColumn"), ("slab", "IfcSlab"), ("wall", "IfcWall")]
DATES = ("2015-06-26", "2015-07-10")
REPO = Path(__file__).resolve().parents[3]


def _guid(element: int) -> str:
    return ifcopenshell.guid.compress(uuid.UUID(int=element + 77).hex)


def _index_buffer(seed: int) -> np.ndarray:
    """Up to four elements as random rectangles, later ones in front."""
    rng = np.random.default_rng(seed)
    index = np.full((H, W), -1, np.int32)
    for element in range(len(ELEMENTS)):
        if rng.random() < 0.8:
            y, x = rng.integers(0, H - 4), rng.integers(0, W - 4)
            index[y:y + rng.integers(3, 12), x:x + rng.integers(3, 16)] = element
    return index


def _photo_names(n: int) -> list[str]:
    return [f"IMG_{i:03d}.jpg" for i in range(n)]


def _write_batch(folder: Path, photos: Path, names: list[str], overlays=(), crops=False) -> Path:
    """A labelled batch folder as label_batch writes it: records.json, summary.json, label PNGs and,
    for some photos, overlays and crops (file contents are placeholders: the writer only places them)."""
    records = {"images": [], "failed": []}
    for name in names:
        seed = int(hashlib.sha256(f"{photos.name}/{name}".encode()).hexdigest()[:8], 16)
        (photos / name).parent.mkdir(parents=True, exist_ok=True)
        if not (photos / name).exists():
            (photos / name).write_bytes(b"jpeg of " + name.encode())
        labels = extract_labels(_index_buffer(seed))
        for kind in ("semantic", "instances"):
            path = folder / kind / label_png_name(name)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(f"{kind} png of {name}".encode())
        if name in overlays:
            (folder / "overlays" / overlay_name(name)).parent.mkdir(parents=True, exist_ok=True)
            (folder / "overlays" / overlay_name(name)).write_bytes(b"overlay")
        kept = [e for e in sorted(labels, key=_guid) if labels[e].area_px >= 4]
        if crops:
            for e in kept:
                path = folder / "crops" / ELEMENTS[e][0] / f"{crop_prefix(name)}{_guid(e).replace('$', '-')}.jpg"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(b"crop")
        records["images"].append({
            "name": name, "width": W, "height": H,
            "labels": [{"element": e, "ifc_guid": _guid(e), "ifc_class": ELEMENTS[e][1], "category": ELEMENTS[e][0],
                        "area_px": labels[e].area_px, "bbox_xywh": list(labels[e].bbox_xywh),
                        "counts": labels[e].counts, "px_count_all": labels[e].area_px + 5} for e in kept],
            "visible_px": {_guid(e): labels[e].area_px for e in sorted(labels)}, "ties": []})
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "records.json").write_text(json.dumps(records, sort_keys=True))
    (folder / "summary.json").write_bytes(summary_bytes(records))
    return folder


def _manifests(root: Path, photos_per_date: int = 6, batch_size: int = 4, reverse: bool = False,
               crops: bool = False) -> list[dict]:
    """Two observations of photos_per_date photos each, in batches of batch_size (listed in reverse
    order, observations too, with reverse)."""
    manifests = []
    for date in DATES:
        photos = root / "photos" / date
        photos.mkdir(parents=True, exist_ok=True)
        names = _photo_names(photos_per_date)
        folders = [_write_batch(root / "batches" / f"{date}-{batch_size}-{start}", photos,
                                names[start:start + batch_size], overlays=names[:2], crops=crops)
                   for start in range(0, len(names), batch_size)]
        manifests.append({"date": date, "images_dir": str(photos),
                          "batches": [str(f) for f in (folders[::-1] if reverse else folders)]})
    return manifests[::-1] if reverse else manifests


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _dataset_photos(out: Path) -> list[Path]:
    return sorted(p for split in splits.SPLITS for p in (out / "dataset" / "images" / split).glob("*/IMG_*.jpg"))


def _old_writer_files(site: str, manifests: list[dict], settings: DatasetSettings) -> tuple[dict, dict]:
    """The COCO files' bytes and the summary as the writer before streaming made them: every record in
    memory, then coco.write_coco and the summary of all annotations at once."""
    from bimlabel_core.labels.element_labels import ElementLabel

    entries = []
    for manifest in sorted(manifests, key=lambda m: m["date"]):
        for folder in manifest["batches"]:
            for record in json.loads((Path(folder) / "records.json").read_text())["images"]:
                entries.append((f"{manifest['date']}/{record['name']}", manifest["date"], record))
    entries.sort(key=lambda e: e[0])
    split_of = splits.assign_splits([e[0] for e in entries], [e[1] for e in entries], settings.ratios,
                                     settings.seed, settings.split_by)
    categories = coco.category_records(settings.categories)
    images = {s: [] for s in splits.SPLITS}
    annotations = {s: [] for s in splits.SPLITS}
    ann_id = 0
    for image_id, (file_name, date, record) in enumerate(entries, start=1):
        split = split_of[file_name]
        images[split].append(coco.image_record(image_id, file_name, record["width"], record["height"],
                                               observation_date=date, site=site))
        for label in record["labels"]:
            ann_id += 1
            element_label = ElementLabel(label["element"], label["area_px"], tuple(label["bbox_xywh"]),
                                         (record["height"], record["width"]), label["counts"])
            annotations[split].append(coco.annotation_record(
                element_label, image_id=image_id, ann_id=ann_id,
                category_id=settings.categories.index(label["category"]) + 1, ifc_guid=label["ifc_guid"],
                ifc_class=label["ifc_class"], px_count_all=label["px_count_all"]))
    files, documents = {}, {}
    for split in splits.SPLITS:
        path = Path(os.environ.get("TMPDIR", "/tmp")) / f"old-{uuid.uuid4().hex}.json"
        coco.write_coco(path, images[split], annotations[split], categories,
                        info={"description": f"bimlabel dataset of site {site}", "site": site})
        files[split] = path.read_bytes()
        path.unlink()
        documents[split] = {"images": images[split], "categories": categories, "annotations": annotations[split]}
    return files, summary_in_memory(documents)


SETTINGS = DatasetSettings(categories=CATEGORIES)


def test_the_streamed_files_are_byte_identical_to_write_coco_of_all_records_in_memory(tmp_path):
    manifests = _manifests(tmp_path, photos_per_date=9, batch_size=4)
    summary = write_dataset("demo", manifests, SETTINGS, tmp_path / "out")
    old_files, old_summary = _old_writer_files("demo", manifests, SETTINGS)
    annotations = tmp_path / "out" / "dataset" / "annotations"
    for split in splits.SPLITS:
        assert (annotations / f"instances_{split}.json").read_bytes() == old_files[split]
    assert summary == old_summary
    assert json.loads((tmp_path / "out" / "dataset" / "summary.json").read_text()) == old_summary
    assert sum(s["labels"] for s in summary["splits"].values()) > 30
    assert sum(s["images"] for s in summary["splits"].values()) == 18


def test_the_dataset_does_not_depend_on_batch_size_or_batch_order(tmp_path):
    write_dataset("demo", _manifests(tmp_path / "a", batch_size=2, crops=True), SETTINGS, tmp_path / "a" / "out")
    write_dataset("demo", _manifests(tmp_path / "b", batch_size=5, reverse=True, crops=True), SETTINGS,
                  tmp_path / "b" / "out")
    for name in ("dataset", "crops"):
        first, second = _tree(tmp_path / "a" / "out" / name), _tree(tmp_path / "b" / "out" / name)
        assert first == second and first


def test_one_batch_of_records_is_held_at_a_time_for_consecutive_batches_and_any_order_works(tmp_path, monkeypatch):
    held = []
    take = dataset_writer._BatchRecords.take

    def counting_take(self, b, name):
        record = take(self, b, name)
        held.append(len(self._loaded))
        return record

    monkeypatch.setattr(dataset_writer._BatchRecords, "take", counting_take)
    write_dataset("demo", _manifests(tmp_path, photos_per_date=12, batch_size=3), SETTINGS, tmp_path / "out")
    assert len(held) == 24 and max(held) == 1
    # interleaved batches (photos 0, 2, 4.. in one, 1, 3, 5.. in the other) still give every photo once
    photos = tmp_path / "photos" / DATES[0]
    names = _photo_names(6)
    folders = [_write_batch(tmp_path / "mixed" / f"b{k}", photos, names[k::2]) for k in (0, 1)]
    held.clear()
    summary = write_dataset("demo", [{"date": DATES[0], "images_dir": str(photos), "batches": list(map(str, folders))}],
                            SETTINGS, tmp_path / "mixed-out")
    assert len(held) == 6 and max(held) == 2 and sum(s["images"] for s in summary["splits"].values()) == 6


def test_a_rerun_keeps_the_dataset_in_place_unless_a_listed_file_is_gone(tmp_path):
    manifests = _manifests(tmp_path)
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)
    clean = _tree(out / "dataset")
    train = out / "dataset" / "annotations" / "instances_train.json"
    before = train.stat().st_ino
    write_dataset("demo", manifests, SETTINGS, out)
    assert train.stat().st_ino == before  # kept
    photo = json.loads(train.read_text())["images"][0]["file_name"]
    date, name = photo.split("/", 1)
    for missing in (f"images/train/{photo}", f"semantic/train/{date}/{label_png_name(name)}",
                    f"overlays/{DATES[0]}/{overlay_name(_photo_names(1)[0])}"):
        (out / "dataset" / missing).unlink()
        before = train.stat().st_ino
        write_dataset("demo", manifests, SETTINGS, out)
        assert train.stat().st_ino != before, missing  # rebuilt ...
        assert _tree(out / "dataset") == clean  # ... and complete


@pytest.mark.parametrize("damage", ["summary", "inputs"])
def test_an_unreadable_summary_or_inputs_record_rebuilds_the_dataset(tmp_path, damage):
    manifests = _manifests(tmp_path)
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)
    clean = _tree(out / "dataset")
    train = out / "dataset" / "annotations" / "instances_train.json"
    before = train.stat().st_ino
    broken = out / "dataset" / "summary.json" if damage == "summary" else out / "cache" / "dataset-inputs.json"
    broken.write_text("{not json")
    summary = write_dataset("demo", manifests, SETTINGS, out)
    assert train.stat().st_ino != before and _tree(out / "dataset") == clean
    assert summary == json.loads((out / "dataset" / "summary.json").read_text())


def test_the_reuse_check_lists_every_photo_png_and_overlay_without_reading_the_coco_files(tmp_path):
    out = tmp_path / "out"
    write_dataset("demo", _manifests(tmp_path), SETTINGS, out)
    listing = json.loads((out / "cache" / "dataset-inputs.json").read_text())["files"]
    listed = set(dataset_writer.listed_files(listing))
    on_disk = {str(p.relative_to(out / "dataset")) for p in (out / "dataset").rglob("*") if p.is_file()}
    assert listed == on_disk and len(listed) == 6 + 3 * 12 + 4


def test_photos_are_copies_of_their_own_and_editing_one_leaves_the_photo(tmp_path, monkeypatch):
    cloned = []
    clone = placement._clone
    monkeypatch.setattr(placement, "_clone", lambda src, dst: cloned.append(1) or clone(src, dst))
    manifests = _manifests(tmp_path)
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)
    document = json.loads((out / "dataset" / "annotations" / "instances_train.json").read_text())
    image = out / "dataset" / "images" / "train" / document["images"][0]["file_name"]
    original = tmp_path / "photos" / document["images"][0]["file_name"]
    assert not image.is_symlink() and image.stat().st_ino != original.stat().st_ino
    assert image.read_bytes() == original.read_bytes() and image.stat().st_mtime_ns == original.stat().st_mtime_ns
    with open(image, "r+b") as fh:  # an edit in place, as an annotation tool would save
        fh.write(b"EDITED")
    assert original.read_bytes().startswith(b"jpeg of ")
    assert len(cloned) == 12  # a copy-on-write clone was tried for each photo (ext4/tmpfs: plain copies)
    date, name = document["images"][0]["file_name"].split("/", 1)
    png = out / "dataset" / "semantic" / "train" / date / label_png_name(name)
    (batch_png,) = (tmp_path / "batches").glob(f"{date}-*/semantic/{label_png_name(name)}")
    assert os.path.samefile(png, batch_png)  # bimlabel's own cache files stay hard links


def test_a_rebuild_links_the_unchanged_copies_of_the_dataset_in_place_never_the_photos(tmp_path):
    manifests = _manifests(tmp_path)
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)
    copies = {p.relative_to(out / "dataset"): p.stat().st_ino for p in _dataset_photos(out)}
    photo = tmp_path / "photos" / DATES[0] / "IMG_000.jpg"
    photo.write_bytes(b"a changed photo")  # this one must be copied anew
    write_dataset("demo", manifests, DatasetSettings(categories=CATEGORIES, seed=3), out)
    rebuilt = {p.relative_to(out / "dataset").parts[2:]: p for p in _dataset_photos(out)}  # images/<split>/...
    assert len(copies) == len(rebuilt) == 12
    for relative, inode in copies.items():
        now = rebuilt[relative.parts[2:]]
        assert now.stat().st_ino != photo.stat().st_ino
        if relative.parts[2:] == (DATES[0], "IMG_000.jpg"):
            assert now.read_bytes() == b"a changed photo" and now.stat().st_ino != inode
        else:
            assert now.stat().st_ino == inode  # the old dataset's copy, linked: nothing copied again


def test_symlink_mode_links_each_photo_by_its_absolute_path(tmp_path):
    out = tmp_path / "out"
    write_dataset("demo", _manifests(tmp_path), DatasetSettings(categories=CATEGORIES, photos="symlink"), out)
    links = _dataset_photos(out)
    assert len(links) == 12
    for link in links:
        assert link.is_symlink() and os.readlink(link) == str(tmp_path / "photos" / link.parts[-2] / link.name)


def test_photos_in_bimlabels_own_cache_are_hard_linked(tmp_path):
    manifests = [{**m, "images_in_cache": True} for m in _manifests(tmp_path)]
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)
    assert len(_dataset_photos(out)) == 12
    for image in _dataset_photos(out):
        assert os.path.samefile(image, tmp_path / "photos" / image.parts[-2] / image.name)
    with pytest.raises(ValueError, match="images_in_cache must be true or false"):
        write_dataset("demo", [{**manifests[0], "images_in_cache": "yes"}], SETTINGS, tmp_path / "other")
    with pytest.raises(ValueError, match="photos must be 'copy' or 'symlink'"):
        DatasetSettings(categories=CATEGORIES, photos="hardlink")


def test_photos_sharing_a_stem_and_prefixes_keep_their_own_pngs_and_crops(tmp_path):
    photos = tmp_path / "photos"
    names = ["x.jpg", "x.png", "x.jpg_y.jpg", "sub/x.jpg"]
    folder = _write_batch(tmp_path / "batch", photos, names, overlays=names, crops=True)
    out = tmp_path / "out"
    write_dataset("demo", [{"date": DATES[0], "images_dir": str(photos), "batches": [str(folder)]}], SETTINGS, out)
    root = out / "dataset" / "semantic"
    semantic = {p.relative_to(root).parts[1:] for p in root.rglob("*.png")}
    assert semantic == {(DATES[0], "x.jpg.png"), (DATES[0], "x.png.png"), (DATES[0], "x.jpg_y.jpg.png"),
                        (DATES[0], "sub", "x.jpg.png")}
    source = sorted(p.name for p in (folder / "crops").rglob("*.jpg"))
    placed = sorted(p.name for p in (out / "crops").rglob("*.jpg"))
    assert placed == sorted(f"{DATES[0]}_{n}" for n in source)  # each once: x.jpg_'s never took x.jpg_y.jpg_'s


def test_a_label_of_a_category_the_dataset_does_not_have_is_rejected_naming_the_batch(tmp_path):
    manifests = _manifests(tmp_path)
    with pytest.raises(ValueError, match=r"labelled batch .*batches/2015-06-26-\S+: labels of category 'wall'"):
        write_dataset("demo", manifests, DatasetSettings(categories=("column", "slab")), tmp_path / "out")
    assert not [p for p in (tmp_path / "out").iterdir() if TEMPORARY_PATTERN.match(p.name)]  # staging removed


def test_a_photo_in_two_batches_is_rejected_naming_both(tmp_path):
    photos = tmp_path / "photos"
    first = _write_batch(tmp_path / "b1", photos, ["a.jpg", "b.jpg"])
    second = _write_batch(tmp_path / "b2", photos, ["b.jpg"])
    manifest = {"date": DATES[0], "images_dir": str(photos), "batches": [str(first), str(second)]}
    with pytest.raises(ValueError, match=f"photo {DATES[0]}/b.jpg is in two batches: .*b1 and .*b2"):
        write_dataset("demo", [manifest], SETTINGS, tmp_path / "out")


def test_nothing_but_the_dataset_crops_and_inputs_record_is_left(tmp_path):
    out = tmp_path / "out"
    write_dataset("demo", _manifests(tmp_path), SETTINGS, out)
    assert sorted(p.name for p in out.iterdir()) == ["cache", "crops", "dataset"]
    assert [p.name for p in (out / "cache").iterdir()] == ["dataset-inputs.json"]
    assert not [p for p in out.rglob("*") if TEMPORARY_PATTERN.match(p.name)]


_CHILD = """
import json, sys, time
from pathlib import Path
from bimlabel_core.labels import coco  # the heavy imports before the start signal
from bimlabel_core.dataset import splits, summary  # noqa: F401
from bimlabel_core.dataset.writer import DatasetSettings, write_dataset
args = json.loads(sys.argv[1])
Path(args["ready"]).touch()
while not Path(args["go"]).exists():
    time.sleep(0.005)
settings = DatasetSettings(**{**args["settings"], "categories": tuple(args["settings"]["categories"])})
summary = write_dataset("demo", args["manifests"], settings, Path(args["out"]))
print(json.dumps(summary))
"""


def test_two_writers_at_once_each_leave_a_complete_dataset_equal_to_a_clean_runs(tmp_path):
    manifests = _manifests(tmp_path, photos_per_date=30, batch_size=8, crops=True)
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)  # a dataset in place: both rebuild, reusing its copies
    settings = DatasetSettings(categories=CATEGORIES, seed=5)
    clean = write_dataset("demo", manifests, settings, tmp_path / "clean")
    args = [{"ready": str(tmp_path / f"ready{k}"), "go": str(tmp_path / "go"), "out": str(out),
             "manifests": manifests, "settings": {**settings.__dict__, "categories": list(CATEGORIES)}}
            for k in range(2)]
    children = [subprocess.Popen([sys.executable, "-c", _CHILD, json.dumps(a)], cwd=REPO, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for a in args]
    deadline = time.monotonic() + 120
    while not all(Path(a["ready"]).exists() for a in args) and time.monotonic() < deadline:
        time.sleep(0.01)
    (tmp_path / "go").touch()
    results = [child.communicate(timeout=300) for child in children]
    for child, (stdout, stderr) in zip(children, results, strict=True):
        assert child.returncode == 0, stderr
        assert json.loads(stdout) == clean
    for name in ("dataset", "crops"):
        assert _tree(out / name) == _tree(tmp_path / "clean" / name)
    assert not [p for p in out.rglob("*") if TEMPORARY_PATTERN.match(p.name)]
    assert write_dataset("demo", manifests, settings, out) == clean


def test_a_dataset_of_the_layout_before_images_is_rebuilt_from_its_own_copies(tmp_path):
    """dataset/<split>/<date>/<photo> (before dataset/images/<split>/): the rebuild into the contract's layout
    links the old copies of unchanged photos instead of copying them again."""
    manifests = _manifests(tmp_path)
    out = tmp_path / "out"
    write_dataset("demo", manifests, SETTINGS, out)
    for split in splits.SPLITS:
        (out / "dataset" / "images" / split).rename(out / "dataset" / split)
    (out / "dataset" / "images").rmdir()
    old = {p.parts[-2:]: p.stat().st_ino
           for split in splits.SPLITS for p in (out / "dataset" / split).glob("*/IMG_*.jpg")}
    write_dataset("demo", manifests, SETTINGS, out)
    rebuilt = _dataset_photos(out)
    assert len(rebuilt) == len(old) == 12 and not (out / "dataset" / "train").exists()
    assert all(path.stat().st_ino == old[path.parts[-2:]] for path in rebuilt)  # (date, photo): linked, not copied
