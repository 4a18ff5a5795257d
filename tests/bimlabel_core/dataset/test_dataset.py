"""Tests of bimlabel_core.dataset: splits, image placement, PNGs, overlays, crops, summary, and a small
dataset written end to end and read back by pycocotools (COCOeval), Detectron2's rules and FiftyOne."""

import errno
import json
import os
import uuid
from pathlib import Path

import cv2
import ifcopenshell.guid
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from bimlabel_core.bim.categories import DEFAULT_CATEGORIES
from bimlabel_core.dataset import placement, splits, summary
from bimlabel_core.labels import coco, photo_outputs
from bimlabel_core.labels.element_labels import extract_labels

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")

H, W = 48, 64
ELEMENTS = [  # (category, IFC class) of each element index
    ("wall", "IfcWall"), ("column", "IfcColumn"), ("slab", "IfcSlab"), ("beam", "IfcBeam"),
    ("wall", "IfcWallStandardCase"),
]
CATEGORY_ID = {name: i + 1 for i, name in enumerate(DEFAULT_CATEGORIES)}


def _guid(element: int) -> str:
    return ifcopenshell.guid.compress(uuid.UUID(int=element + 1000).hex)


def _index_buffer(photo: int) -> np.ndarray:
    """A wall with a window (a ring), a column in front splitting a second wall, a slab and a beam."""
    rng = np.random.default_rng(photo)
    index = np.full((H, W), -1, np.int32)
    dx, dy = (int(v) for v in rng.integers(-4, 5, 2))
    index[30 + dy:, :] = 2  # slab, touching the bottom border
    index[5 + dy:30 + dy, 3 + dx:28 + dx] = 0  # wall ...
    index[12 + dy:20 + dy, 10 + dx:18 + dx] = -1  # ... with a window
    index[8 + dy:34 + dy, 34:60] = 4  # second wall ...
    index[:, 44 + dx:49 + dx] = 1  # ... split by a column
    index[0:4, :] = 3  # beam along the top
    return index


def _write_dataset(root: Path, seed: int = 0, segmentation_format="rle") -> dict[str, Path]:
    """Four photos of two observations -> dataset/ with train/val/test, as a labelling run would."""
    photos = root / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    keys = [f"IMG_{i:04d}.jpg" for i in range(4)]
    dates = ["2015-06-26", "2015-06-26", "2015-07-10", "2015-07-10"]
    for i, key in enumerate(keys):
        if not (photos / key).exists():
            pixels = np.random.default_rng(100 + i).integers(0, 255, (H, W, 3), dtype=np.uint8)
            cv2.imwrite(str(photos / key), pixels)
    split_of = splits.assign_splits(keys, dates, seed=seed)
    categories = coco.category_records(DEFAULT_CATEGORIES)
    category_of_element = np.array([CATEGORY_ID[c] for c, _ in ELEMENTS])
    label_filter = coco.LabelFilter(min_visible_px=64)
    out = root / "dataset"
    records: dict[str, tuple[list, list]] = {s: ([], []) for s in splits.SPLITS}
    ann_id = 0
    for image_id, key in enumerate(sorted(keys), start=1):
        i, split = keys.index(key), split_of[key]
        index = _index_buffer(i)
        images, anns = records[split]
        images.append(coco.image_record(image_id, key, W, H, observation_date=dates[i], site="demo"))
        instances = {}
        for element, label in sorted(extract_labels(index).items()):
            px_count_all = label.area_px + 40  # the renderer's full silhouette
            if not label_filter.keeps(label, px_count_all):
                continue
            ann_id += 1
            instances[element] = len(instances) + 1
            anns.append(coco.annotation_record(
                label, image_id=image_id, ann_id=ann_id, category_id=CATEGORY_ID[ELEMENTS[element][0]],
                ifc_guid=_guid(element), ifc_class=ELEMENTS[element][1], px_count_all=px_count_all,
                segmentation_format=segmentation_format))
        placement.place_image(photos / key, out / "images" / split / key)
        stem = Path(key).stem
        photo_outputs.write_semantic_png(index, category_of_element, out / "semantic" / split / f"{stem}.png")
        photo_outputs.write_instance_png(index, instances, out / "instances" / split / f"{stem}.png")
    paths = {}
    for split, (images, anns) in records.items():
        path = out / "annotations" / f"instances_{split}.json"
        paths[split] = coco.write_coco(path, images, anns, categories)
    return paths


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, Path]:
    return _write_dataset(tmp_path_factory.mktemp("run"))


def test_every_split_loads_in_pycocotools_with_its_images_in_place(written):
    total = 0
    for split, path in written.items():
        api = COCO(str(path))
        for image in api.loadImgs(api.getImgIds()):
            photo = path.parents[1] / "images" / split / image["file_name"]
            assert cv2.imread(str(photo)).shape == (image["height"], image["width"], 3)
            assert image["observation_date"] and image["site"] == "demo"
        total += len(api.getImgIds())
    assert total == 4 and all(COCO(str(p)).getImgIds() for p in written.values())


@pytest.mark.parametrize("iou_type", ["bbox", "segm"])
def test_cocoeval_of_the_dataset_against_itself_gives_ap_1(written, iou_type):
    for path in written.values():
        gt = COCO(str(path))
        if not gt.getAnnIds():
            continue
        key = "bbox" if iou_type == "bbox" else "segmentation"
        results = [{"image_id": a["image_id"], "category_id": a["category_id"], key: a[key], "score": 1.0}
                   for a in gt.loadAnns(gt.getAnnIds())]
        evaluation = COCOeval(gt, gt.loadRes(results), iou_type)
        evaluation.evaluate()
        evaluation.accumulate()
        evaluation.summarize()
        assert evaluation.stats[0] == pytest.approx(1.0) and evaluation.stats[1] == pytest.approx(1.0)


@pytest.mark.parametrize("segmentation_format", ["rle", "polygon", "polygon_pycocotools"])
def test_the_dataset_follows_detectron2_conventions(tmp_path, segmentation_format):
    paths = _write_dataset(tmp_path, segmentation_format=segmentation_format)
    category_lists = []
    for path in paths.values():
        document = coco.read_coco(path)
        ids = [c["id"] for c in document["categories"]]
        assert ids == sorted(ids) and set(ids) <= set(range(1, len(DEFAULT_CATEGORIES) + 1))
        category_lists.append(document["categories"])
        for ann in document["annotations"]:
            assert "ignore" not in ann and ann["iscrowd"] == 0
            assert ann["bbox"][2] > 0 and ann["bbox"][3] > 0
            assert ann["category_id"] in ids
            if segmentation_format == "polygon" and isinstance(ann["segmentation"], list):
                parts = ann["segmentation"]
                assert parts and all(len(p) >= 6 and len(p) % 2 == 0 for p in parts)
                image = next(i for i in document["images"] if i["id"] == ann["image_id"])
                filled = np.zeros((image["height"], image["width"]), np.uint8)
                cv2.fillPoly(filled, [np.asarray(p).reshape(-1, 2).astype(np.int32) for p in parts], 1)
                assert int(filled.sum()) == ann["area"]  # OpenCV fills them back to the visible pixels
            elif segmentation_format == "polygon_pycocotools" and isinstance(ann["segmentation"], list):
                image = next(i for i in document["images"] if i["id"] == ann["image_id"])
                rle = mask_utils.merge(mask_utils.frPyObjects(ann["segmentation"], image["height"], image["width"]))
                assert int(mask_utils.area(rle)) == ann["area"]  # pycocotools fills them back
            elif segmentation_format != "rle":  # a mask with a hole keeps its RLE
                mask = mask_utils.decode(ann["segmentation"])
                assert cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)[1][0, :, 3].max() >= 0
            else:
                assert set(ann["segmentation"]) == {"size", "counts"}
                assert isinstance(ann["segmentation"]["counts"], str)
    assert all(c == category_lists[0] for c in category_lists)


def test_an_occluded_wall_keeps_both_parts_and_the_ring_its_hole(written):
    for path in written.values():
        api = COCO(str(path))
        for ann in api.loadAnns(api.getAnnIds()):
            mask = mask_utils.decode(ann["segmentation"])
            assert mask.sum() == ann["area"]
            if ann["ifc_guid"] == _guid(4):
                n_parts = cv2.connectedComponents(mask, connectivity=8)[0] - 1
                assert n_parts == 2
            if ann["ifc_guid"] == _guid(0):
                x, y, w, h = (int(v) for v in ann["bbox"])
                assert mask[y:y + h, x:x + w].min() == 0  # the window stays a hole


def test_fiftyone_imports_every_split(written):
    fo = pytest.importorskip("fiftyone", reason="fiftyone is optional; checked only where it is installed")
    for split, path in written.items():
        ds = fo.Dataset.from_dir(dataset_type=fo.types.COCODetectionDataset,
                                 data_path=str(path.parents[1] / "images" / split), labels_path=str(path),
                                 label_types=["segmentations"], extra_attrs=True, label_field="gt")
        document = coco.read_coco(path)
        assert len(ds) == len(document["images"])
        guids = sorted(d["ifc_guid"] for s in ds for d in (s["gt_segmentations"].detections if s["gt_segmentations"]
                                                           else []))
        assert guids == sorted(a["ifc_guid"] for a in document["annotations"])
        ds.delete()


def test_a_rerun_with_the_same_seed_writes_identical_files(tmp_path, written):
    again = _write_dataset(tmp_path)
    root_a, root_b = written["train"].parents[1], again["train"].parents[1]
    files_a = sorted(p.relative_to(root_a) for p in root_a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(root_b) for p in root_b.rglob("*") if p.is_file())
    assert files_a == files_b and files_a
    for rel in files_a:
        assert (root_a / rel).read_bytes() == (root_b / rel).read_bytes(), rel


def test_a_different_seed_may_change_the_split():
    keys = [f"IMG_{i:04d}.jpg" for i in range(20)]
    base = splits.assign_splits(keys, seed=0)
    assert any(splits.assign_splits(keys, seed=s) != base for s in range(1, 5))


def test_splits_are_seeded_and_independent_of_input_order():
    keys = [f"k{i}" for i in range(50)]
    first = splits.assign_splits(keys, seed=3)
    assert splits.assign_splits(keys[::-1], seed=3) == first
    assert sorted(first) == sorted(keys)
    counts = [list(first.values()).count(s) for s in splits.SPLITS]
    assert counts == [40, 5, 5]


def _splits_by_hex_digest(keys, groups, ratios, seed, split_by):
    """The split as first written: units sorted by (sha256 hex digest of seed and unit, unit)."""
    import hashlib

    unit_of = {k: k if split_by == "image" else g for k, g in zip(keys, groups, strict=True)}
    units = sorted(set(unit_of.values()),
                   key=lambda u: (hashlib.sha256(f"{seed}\0{u}".encode()).hexdigest(), u))
    counts = splits.split_counts(len(units), ratios)
    in_order = [split for split, count in zip(splits.SPLITS, counts, strict=True) for _ in range(count)]
    split_of_unit = dict(zip(units, in_order, strict=True))
    return {k: split_of_unit[unit_of[k]] for k in sorted(keys)}


@pytest.mark.parametrize("split_by", ["image", "observation"])
def test_split_indices_give_the_splits_of_the_first_implementation_one_byte_an_image(split_by):
    rng = np.random.default_rng(4)
    keys = [f"2015-0{rng.integers(1, 4)}-1{rng.integers(0, 9)}/IMG_{i:05d}.jpg" for i in rng.permutation(3000)]
    groups = [k.split("/")[0] for k in keys]
    for seed, ratios in ((0, (0.8, 0.1, 0.1)), (9, (0.5, 0.0, 0.5)), (2, (1.0, 0.0, 0.0))):
        expected = _splits_by_hex_digest(keys, groups, ratios, seed, split_by)
        indices = splits.split_indices(keys, groups, ratios, seed, split_by)
        assert indices.dtype == np.uint8 and indices.shape == (3000,)
        assert [splits.SPLITS[i] for i in indices] == [expected[k] for k in keys]
        assert splits.assign_splits(keys, groups, ratios, seed, split_by) == expected
    with pytest.raises(ValueError, match="image keys must be unique"):
        splits.split_indices([*keys, keys[7]], [*groups, groups[7]], split_by=split_by)


def test_an_observation_split_keeps_each_group_together():
    keys = [f"k{i}" for i in range(30)]
    groups = [f"2015-06-{i % 6 + 10}" for i in range(30)]
    split_of = splits.assign_splits(keys, groups, ratios=(0.5, 0.25, 0.25), split_by="observation")
    for group in set(groups):
        assert len({split_of[k] for k, g in zip(keys, groups, strict=True) if g == group}) == 1
    with pytest.raises(ValueError, match="group"):
        splits.assign_splits(keys, None, split_by="observation")


@pytest.mark.parametrize(("n", "expected"), [(0, (0, 0, 0)), (1, (1, 0, 0)), (2, (2, 0, 0)), (3, (1, 1, 1)),
                                             (4, (2, 1, 1)), (10, (8, 1, 1)), (11, (9, 1, 1))])
def test_tiny_datasets_still_get_a_train_image_and_then_one_per_split(n, expected):
    assert splits.split_counts(n, (0.8, 0.1, 0.1)) == expected
    assert splits.split_counts(n, (1.0, 0.0, 0.0)) == (n, 0, 0)


def test_the_overlay_sample_spreads_evenly_over_the_photos_in_their_order():
    names = [f"p{i:02d}.jpg" for i in range(20)]
    assert splits.overlay_sample(names) == {f"p{i:02d}.jpg" for i in range(0, 16, 2)}  # 8, every 20 // 8 = 2nd
    assert splits.overlay_sample(names[::-1], 3) == {"p19.jpg", "p13.jpg", "p07.jpg"}  # every 6th from the first
    assert splits.overlay_sample(names[:5]) == set(names[:5])  # fewer than 8: all
    assert splits.overlay_sample([]) == set()
    with pytest.raises(ValueError, match="n must be >= 1"):
        splits.overlay_sample(names, 0)


def test_bad_split_arguments_are_rejected():
    with pytest.raises(ValueError, match="unique"):
        splits.assign_splits(["a", "a"])
    with pytest.raises(ValueError, match="ratios"):
        splits.assign_splits(["a"], ratios=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="split_by"):
        splits.assign_splits(["a"], split_by="date")


def test_place_image_link_mode_hard_links_on_one_file_system_and_is_idempotent(tmp_path):
    src = tmp_path / "photo.jpg"
    src.write_bytes(b"jpeg")
    dst = placement.place_image(src, tmp_path / "train" / "photo.jpg", "link")
    assert os.path.samefile(src, dst)
    assert placement.place_image(src, dst, "link") == dst
    assert sorted(p.name for p in dst.parent.iterdir()) == ["photo.jpg"]


def test_place_image_link_mode_copies_across_file_systems(tmp_path, monkeypatch):
    def no_link(*_):
        raise OSError(errno.EXDEV, "cross-device link")

    monkeypatch.setattr(os, "link", no_link)
    src = tmp_path / "photo.jpg"
    src.write_bytes(b"jpeg")
    dst = placement.place_image(src, tmp_path / "val" / "photo.jpg", "link")
    assert not os.path.samefile(src, dst) and dst.read_bytes() == b"jpeg"
    stat = dst.stat()
    placement.place_image(src, dst, "link")
    assert dst.stat().st_ino == stat.st_ino  # unchanged copy kept
    src.write_bytes(b"new jpeg")
    assert placement.place_image(src, dst, "link").read_bytes() == b"new jpeg"
    with pytest.raises(ValueError, match="no such"):
        placement.place_image(tmp_path / "missing.jpg", dst, "link")


def test_place_image_copy_mode_makes_a_file_of_its_own_even_over_a_hard_link(tmp_path):
    src = tmp_path / "photo.jpg"
    src.write_bytes(b"jpeg")
    dst = tmp_path / "train" / "photo.jpg"
    dst.parent.mkdir()
    os.link(src, dst)  # what the writer used to make of a user's photo
    assert placement.place_image(src, dst) == dst  # "copy" is the default
    assert dst.stat().st_ino != src.stat().st_ino and dst.read_bytes() == b"jpeg"
    assert dst.stat().st_mtime_ns == src.stat().st_mtime_ns and placement.is_copy_of(dst, src)
    inode = dst.stat().st_ino
    placement.place_image(src, dst)
    assert dst.stat().st_ino == inode  # an unchanged copy is kept
    with open(dst, "r+b") as fh:
        fh.write(b"JP")
    assert src.read_bytes() == b"jpeg"
    assert sorted(p.name for p in dst.parent.iterdir()) == ["photo.jpg"]
    with pytest.raises(ValueError, match="place mode must be"):
        placement.place_image(src, dst, "hardlink")


def test_place_image_symlink_mode_links_the_absolute_path_and_is_idempotent(tmp_path, monkeypatch):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.jpg").write_bytes(b"jpeg")
    monkeypatch.chdir(tmp_path)
    dst = placement.place_image(Path("photos") / "a.jpg", tmp_path / "train" / "a.jpg", "symlink")
    assert dst.is_symlink() and os.readlink(dst) == str(tmp_path / "photos" / "a.jpg")
    inode = dst.lstat().st_ino
    placement.place_image(tmp_path / "photos" / "a.jpg", dst, "symlink")
    assert dst.lstat().st_ino == inode
    dst.unlink()
    dst.write_bytes(b"a copy")  # another mode's file is replaced by the link
    placement.place_image(tmp_path / "photos" / "a.jpg", dst, "symlink")
    assert dst.is_symlink() and dst.read_bytes() == b"jpeg"


def test_copy_file_asks_for_a_copy_on_write_clone_and_copies_where_there_is_none(tmp_path, monkeypatch):
    import fcntl
    import shutil

    src = tmp_path / "photo.jpg"
    src.write_bytes(b"jpeg bytes")
    calls = []

    def unsupported(fd, request, arg):
        calls.append(request)
        raise OSError(errno.EOPNOTSUPP, "Operation not supported")

    monkeypatch.setattr(fcntl, "ioctl", unsupported)
    copy = placement.copy_file(src, tmp_path / "copy.jpg")
    assert calls == [placement.FICLONE] and copy.read_bytes() == b"jpeg bytes"

    def clone(fd, request, src_fd):  # a file system that clones: the bytes come from the ioctl alone
        os.write(fd, os.pread(src_fd, 100, 0))

    monkeypatch.setattr(fcntl, "ioctl", clone)
    monkeypatch.setattr(shutil, "copyfile", lambda *_: pytest.fail("copied although cloned"))
    cloned = placement.copy_file(src, tmp_path / "clone.jpg")
    assert cloned.read_bytes() == b"jpeg bytes" and cloned.stat().st_mtime_ns == src.stat().st_mtime_ns


def test_semantic_png_holds_category_ids_and_0_for_background(tmp_path):
    index = _index_buffer(0)
    table = np.array([2, 1, 3, 0, 2])  # element 3 is not labelled
    path = photo_outputs.write_semantic_png(index, table, tmp_path / "s.png")
    png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8
    np.testing.assert_array_equal(png, np.where(index >= 0, np.r_[table, 0][index], 0))
    wide = photo_outputs.write_semantic_png(index, table + 300, tmp_path / "w.png")
    assert cv2.imread(str(wide), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    with pytest.raises(ValueError, match="entries"):
        photo_outputs.write_semantic_png(index, table[:2], tmp_path / "x.png")


def test_instance_png_numbers_the_annotations_of_the_image(tmp_path):
    index = _index_buffer(1)
    path = photo_outputs.write_instance_png(index, {0: 1, 2: 2, 4: 3}, tmp_path / "i.png")
    png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    expected = np.select([index == 0, index == 2, index == 4], [1, 2, 3], 0)
    np.testing.assert_array_equal(png, expected)
    with pytest.raises(ValueError, match="instance id"):
        photo_outputs.write_instance_png(index, {0: 0}, tmp_path / "bad.png")


def test_overlay_and_crops_are_written_per_label(tmp_path):
    index = _index_buffer(2)
    labels = list(extract_labels(index).values())
    photo = np.full((H, W, 3), 128, np.uint8)
    names = [photo_outputs.overlay_caption(ELEMENTS[lb.element][0], _guid(lb.element)) for lb in labels]
    overlay = photo_outputs.write_overlay_jpg(photo, labels, names, tmp_path / "overlay" / "o.jpg")
    drawn = cv2.imread(str(overlay))
    assert drawn.shape == (H, W, 3) and np.abs(drawn.astype(int) - 128).max() > 40
    big = np.repeat(np.repeat(index, 10, axis=0), 10, axis=1)  # 640 x 480: room inside every mask
    big_labels = list(extract_labels(big).values())
    drawn = cv2.imread(str(photo_outputs.write_overlay_jpg(np.full((10 * H, 10 * W, 3), 128, np.uint8), big_labels,
                                                     names, tmp_path / "overlay" / "big.jpg")))
    inner = cv2.erode((big >= 0).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0  # away from outlines
    for label in big_labels:  # each mask tinted with its element's colour at alpha 0.45 (JPEG error aside)
        pixels = inner & (big == label.element)
        for other in big_labels:  # captions sit at the boxes' top-left corners
            x, y = other.bbox_xywh[:2]
            pixels[max(0, y - 20):y + 30, x:x + 320] = False
        tint = 128 * 0.55 + np.array(photo_outputs.element_colour(label.element), float) * 0.45
        assert pixels.sum() > 50
        assert np.abs(np.median(drawn[pixels].astype(float), axis=0) - tint).max() <= 4
    outside = cv2.erode((big < 0).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert np.abs(np.median(drawn[outside].astype(float), axis=0) - 128).max() <= 2
    categories = [ELEMENTS[lb.element][0] for lb in labels]
    crops = photo_outputs.write_crops(photo, labels, categories, tmp_path, "IMG_0002",
                                [_guid(lb.element) for lb in labels], margin=0.1)
    assert len(crops) == len(labels)
    for path, label in zip(crops, labels, strict=True):
        assert path.parent == tmp_path / "crops" / ELEMENTS[label.element][0] and "$" not in path.name
        crop = cv2.imread(str(path))
        x, y, w, h = label.bbox_xywh
        assert w <= crop.shape[1] <= w + 2 * round(0.1 * w) and h <= crop.shape[0] <= h + 2 * round(0.1 * h)
    with pytest.raises(ValueError, match="size"):
        photo_outputs.write_overlay_jpg(np.zeros((5, 5, 3), np.uint8), labels, names, tmp_path / "x.jpg")


def test_the_summary_counts_images_and_labels_per_split_and_category(written):
    documents = {split: coco.read_coco(path) for split, path in written.items()}
    counted = summary.dataset_summary(documents)
    assert sum(s["images"] for s in counted["splits"].values()) == 4
    n_labels = sum(len(d["annotations"]) for d in documents.values())
    assert sum(s["labels"] for s in counted["splits"].values()) == n_labels
    assert sum(sum(s["side_px_histogram"]) for s in counted["splits"].values()) == n_labels
    assert sum(sum(e["labels"].values()) for e in counted["categories"].values()) == n_labels
    assert list(counted["categories"]) == list(DEFAULT_CATEGORIES)
    assert "roof" in counted["empty_categories"] and "wall" not in counted["empty_categories"]
    text = summary.summary_markdown(counted)
    assert text.startswith("| split |") and "| 2 | wall |" in text


def summary_in_memory(coco_by_split):
    """dataset_summary as it was before SummaryCounter (every annotation in memory): the reference."""
    present = [s for s in splits.SPLITS if s in coco_by_split] + sorted(set(coco_by_split) - set(splits.SPLITS))
    names = {}
    for split in present:
        for cat in coco_by_split[split].get("categories", []):
            names.setdefault(cat["id"], cat["name"])
    out = {"splits": {}, "categories": {}}
    for split in present:
        coco_dict = coco_by_split[split]
        anns = coco_dict.get("annotations", [])
        area = np.array([a["area"] for a in anns], float)
        visib = np.array([a.get("visib_fract", 1.0) for a in anns], float)
        out["splits"][split] = {
            "images": len(coco_dict.get("images", [])),
            "images_with_labels": len({a["image_id"] for a in anns}),
            "labels": len(anns),
            "area_ranges": {name: int(((area >= lo) & (area < hi)).sum())
                            for name, (lo, hi) in summary.AREA_RANGES.items()},
            "side_px_histogram": np.histogram(np.sqrt(area), [*summary.SIDE_EDGES_PX, np.inf])[0].tolist(),
            "visib_fract_histogram": np.histogram(visib, np.linspace(0, 1, 11))[0].tolist(),
        }
        for cat_id, name in sorted(names.items()):
            of_cat = [a for a in anns if a["category_id"] == cat_id]
            entry = out["categories"].setdefault(name, {"id": cat_id, "labels": {}, "images": {}})
            entry["labels"][split] = len(of_cat)
            entry["images"][split] = len({a["image_id"] for a in of_cat})
    out["side_px_edges"] = list(summary.SIDE_EDGES_PX)
    out["empty_categories"] = [n for n, e in out["categories"].items() if sum(e["labels"].values()) == 0]
    return out


@pytest.mark.parametrize("flush_at", [1, 3, 1 << 16])
def test_the_summary_counted_image_by_image_equals_the_summary_of_everything_in_memory(written, monkeypatch,
                                                                                     flush_at):
    monkeypatch.setattr(summary.SummaryCounter, "FLUSH_AT", flush_at)
    documents = {split: coco.read_coco(path) for split, path in written.items()}
    rng = np.random.default_rng(1)
    for document in documents.values():  # areas and fractions at the bins' edges and in every range
        for ann in document["annotations"]:
            ann["area"] = int(rng.choice([0, 1, 63, 64, 1023, 1024, 9216, 5_000_000]))
            ann["visib_fract"] = float(rng.choice([0.0, 0.1, 0.3, 0.7, 0.9, 1.0, rng.random()]))
    reference = summary_in_memory(documents)
    assert summary.dataset_summary(documents) == reference
    counter = summary.SummaryCounter({c["id"]: c["name"] for c in coco.category_records(DEFAULT_CATEGORIES)})
    for split, document in documents.items():
        for image in document["images"]:
            counter.add_images(split)
            counter.add_labels(split, [a for a in document["annotations"] if a["image_id"] == image["id"]])
    assert counter.summary() == reference
    assert json.dumps(counter.summary()) == json.dumps(reference)  # key order too
    with pytest.raises(ValueError, match="split 'dev' is not one of"):
        counter.add_images("dev")
