"""The output folder as machine-learning tools take it, through the command line: the YOLO-seg folder,
COCO polygons that OpenCV fills back to the masks, and no category without labels."""

import json
import os
import shutil
from pathlib import Path
from urllib.parse import unquote

import cv2
import numpy as np
import pytest
import yaml

from tests.flows.test_label_site import bimlabel
from tests.ml_tools.tools import chromium, read_with

SPLITS = ("train", "val", "test")


@pytest.fixture(scope="module")
def exported(truth_site, tmp_path_factory) -> Path:
    """One date of the truth site labelled with [dataset] yolo = true and COCO polygons; OUT/<name>."""
    root = tmp_path_factory.mktemp("exports")
    shutil.copytree(truth_site.parent, root / "site")
    site = root / "site" / "truth.toml"
    text = site.read_text().replace("min_visible_px = 100", 'min_visible_px = 100\nsegmentation_format = "polygon"')
    site.write_text(text.replace("[[observations]]", "[dataset]\nyolo = true\n\n[[observations]]", 1))
    result = bimlabel("label", site, "--out", root / "out", "--quiet", "--date", "2026-04-15")
    assert result.returncode == 0, result.stderr
    return root / "out" / "demo_truth"


def _instance_masks(out: Path, split: str, file_name: str) -> np.ndarray:
    """The photo's instance PNG: k = its k-th annotation in id order, 0 background."""
    return cv2.imread(str(out / "dataset" / "instances" / split / f"{file_name}.png"), cv2.IMREAD_UNCHANGED)


def _documents(out: Path) -> dict[str, dict]:
    return {s: json.loads((out / "dataset" / "annotations" / f"instances_{s}.json").read_text()) for s in SPLITS}


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_every_yolo_label_and_coco_polygon_fills_back_to_its_mask(exported):
    documents = _documents(exported)
    data = yaml.safe_load((exported / "yolo" / "data.yaml").read_text())
    names = [c["name"] for c in documents["train"]["categories"]]
    assert data["names"] == dict(enumerate(names)) and data["path"] == str(exported / "yolo")
    yolo_ious, coco_ious = {}, []
    for split, document in documents.items():
        class_of = {c["id"]: k for k, c in enumerate(document["categories"])}
        for image in document["images"]:
            w, h = image["width"], image["height"]
            instances = _instance_masks(exported, split, image["file_name"])
            anns = sorted((a for a in document["annotations"] if a["image_id"] == image["id"]), key=lambda a: a["id"])
            truth: dict[int, np.ndarray] = {}
            for k, ann in enumerate(anns, start=1):
                mask = instances == k
                assert int(mask.sum()) == ann["area"]
                truth[class_of[ann["category_id"]]] = truth.get(class_of[ann["category_id"]], False) | mask
                if isinstance(ann["segmentation"], list):  # polygons; a mask with a hole stays RLE
                    filled = np.zeros((h, w), np.uint8)
                    for polygon in ann["segmentation"]:
                        cv2.fillPoly(filled, [np.asarray(polygon).reshape(-1, 2).astype(np.int32)], 1)
                    coco_ious.append(_iou(filled > 0, mask))
            stem = os.path.splitext(image["file_name"])[0]
            filled_by_class: dict[int, np.ndarray] = {}
            for line in (exported / "yolo" / "labels" / split / f"{stem}.txt").read_text().splitlines():
                values = line.split()
                points = np.array(values[1:], np.float32).reshape(-1, 2) * np.array([w, h], np.float32)
                canvas = filled_by_class.setdefault(int(values[0]), np.zeros((h, w), np.uint8))
                cv2.fillPoly(canvas, [points.astype(np.int32)], 1)
            assert set(filled_by_class) == set(truth)
            for k, mask in truth.items():
                yolo_ious[(image["file_name"], k)] = _iou(filled_by_class[k] > 0, mask)
            assert (exported / "yolo" / "images" / split / image["file_name"]).is_file()
    assert len(yolo_ious) > 20 and len(coco_ious) > 20
    assert np.mean(list(yolo_ious.values())) >= 0.98 and min(yolo_ious.values()) >= 0.9, min(yolo_ious.values())
    assert np.mean(coco_ious) >= 0.98


def test_a_category_no_label_has_is_not_listed_and_ids_stay_those_of_the_category_list(exported):
    documents = _documents(exported)
    recorded = json.loads((exported / "dataset" / "category_ids.json").read_text())
    listed = [(r["id"], r["name"]) for r in recorded if r["listed"]]
    assert [r["id"] for r in recorded] == list(range(1, len(recorded) + 1))
    assert any(not r["listed"] and r["annotations"] == 0 for r in recorded)  # scaffolding: none in the demo
    for document in documents.values():
        assert [(c["id"], c["name"]) for c in document["categories"]] == listed
    used = {a["category_id"] for d in documents.values() for a in d["annotations"]}
    assert used == {i for i, _ in listed}


# --- the tools' own importers, in their own environment (tests/ml_tools) ------------------------------

def _coco_view(out: Path) -> dict[str, list]:
    """Per "<split>/<file_name>": [GlobalId, category, pixels] of every annotation, sorted."""
    view = {}
    for split, document in _documents(out).items():
        names = {c["id"]: c["name"] for c in document["categories"]}
        for image in document["images"]:
            view[f"{split}/{image['file_name']}"] = sorted(
                [a["ifc_guid"], names[a["category_id"]], a["area"]] for a in document["annotations"]
                if a["image_id"] == image["id"])
    return view


@pytest.mark.parametrize("output", ["rle", "polygon"])
def test_datumaro_imports_the_dataset_as_it_is_with_every_global_id(output, clean_run, exported):
    out = clean_run[0] / "demo_truth" if output == "rle" else exported
    found = read_with("datumaro", out)
    coco_view = _coco_view(out)
    assert found["images"].keys() == coco_view.keys() and sum(map(len, coco_view.values())) > 20
    masks = 0
    for key, annotations in coco_view.items():
        assert [a[:2] for a in found["images"][key]] == [a[:2] for a in annotations]
        for (_, _, px), (_, _, area) in zip(found["images"][key], annotations, strict=True):
            assert px in (None, area)  # polygons or, for a mask with a hole, RLE
            masks += px is not None
    annotations = sum(map(len, coco_view.values()))
    assert masks == annotations if output == "rle" else 0 < masks < annotations


@pytest.mark.parametrize("output", ["rle", "polygon"])
def test_supervision_reads_every_mask_of_every_split(output, clean_run, exported):
    """supervision fills COCO polygons with OpenCV: they give the masks back, pixel for pixel."""
    out = clean_run[0] / "demo_truth" if output == "rle" else exported
    found = read_with("supervision", out)
    assert found["images"] == {k: sorted([name, px] for _, name, px in v) for k, v in _coco_view(out).items()}


def test_ultralytics_scans_the_yolo_folder_with_no_corrupt_or_missing_label(exported):
    found = read_with("ultralytics", exported)
    documents = _documents(exported)
    assert found["names"] == {str(k): c["name"] for k, c in enumerate(documents["train"]["categories"])}
    for split, document in documents.items():
        if not document["images"]:
            assert split not in found["splits"]  # data.yaml names no folder for it: ultralytics skips it
            continue
        scan = found["splits"][split]
        labelled = len({a["image_id"] for a in document["annotations"]})
        assert (scan["corrupt"], scan["missing"], scan["msgs"]) == (0, 0, [])
        assert (scan["found"], scan["empty"], scan["total"]) == (labelled, len(document["images"]) - labelled,
                                                                 len(document["images"]))


def test_the_report_page_of_a_real_run_opens_in_a_browser_with_every_image_and_link(exported):
    seen = read_with("browser", exported / "report" / "index.html", chromium())
    assert seen["title"] == "bimlabel report: demo_truth" and seen["errors"] == [] and seen["failed"] == []
    assert len(seen["images"]) >= 4 and all(width > 0 for _, width in seen["images"]), seen["images"]
    for href in seen["links"]:
        if not href.startswith("#"):
            assert (exported / "report" / unquote(href)).resolve().is_file(), href
    assert seen["charts"] >= 2
