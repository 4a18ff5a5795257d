"""Assemble the dataset of a site from its observations' labelled batches, then swap it into place.

Everything is first built in a staging folder beside the output (images and PNGs hard-linked from the
cache) and renamed into OUT/<name>/dataset and OUT/<name>/crops at the end, so no reader ever sees a
half-written dataset. Ids come from sorted keys, so the same inputs give byte-identical files.
A rerun whose inputs (settings and the observations' content-addressed batch folders) are those of the
dataset in place keeps it as it is, without rebuilding.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from bimlabel_core.cache import digest_of

SPLITS = ("train", "val", "test")
INPUTS_FILE = "dataset-inputs.json"
"""In OUT/<name>/cache: the digest of the inputs of the dataset in place."""


@dataclass(frozen=True)
class DatasetSettings:
    """How labelled photos become the COCO dataset."""

    categories: tuple[str, ...]
    ratios: tuple[float, float, float] = (0.8, 0.1, 0.1)
    split_by: str = "image"
    seed: int = 0
    segmentation_format: str = "rle"


def write_dataset(site: str, observations: list[dict], settings: DatasetSettings, site_out: Path) -> dict:
    """Write OUT/<name>/dataset (and crops) from observation manifests; returns the summary.

    Each manifest: {"date": "YYYY-MM-DD", "images_dir": str, "batches": [batch folder, ...]}.
    """
    inputs = _inputs_digest(site, observations, settings)
    current = _current_summary(site_out, inputs)
    if current is not None:
        return current
    # imported here: a rerun with nothing changed (above) needs neither numba nor pycocotools
    from bimlabel_core.coco import annotation_record, category_records, image_record, write_coco
    from bimlabel_core.dataset import SUMMARY_FIELDS, assign_splits, dataset_summary, place_image, summary_markdown
    from bimlabel_core.labels import ElementLabel

    entries = []
    for manifest in sorted(observations, key=lambda m: m["date"]):
        for folder in manifest["batches"]:
            records = json.loads((Path(folder) / "records.json").read_text())
            for record in records["images"]:
                entries.append((f"{manifest['date']}/{record['name']}", manifest, Path(folder), record))
    entries.sort(key=lambda e: e[0])
    split_of = assign_splits([e[0] for e in entries], [e[1]["date"] for e in entries], settings.ratios,
                             settings.seed, settings.split_by) if entries else {}
    categories = category_records(settings.categories)
    staging = site_out / ".staging"
    if staging.exists():
        shutil.rmtree(staging)
    dataset, crops = staging / "dataset", staging / "crops"
    images = {s: [] for s in SPLITS}
    annotations = {s: [] for s in SPLITS}
    ann_id = 0
    for image_id, (file_name, manifest, folder, record) in enumerate(entries, start=1):
        split = split_of[file_name]
        date, stem = manifest["date"], record["name"].rsplit(".", 1)[0]
        place_image(Path(manifest["images_dir"]) / record["name"], dataset / split / file_name)
        for kind in ("semantic", "instances"):
            place_image(folder / kind / f"{stem}.png", dataset / kind / split / date / f"{stem}.png")
        overlay = folder / "overlays" / f"{stem}.jpg"
        if overlay.is_file():
            place_image(overlay, dataset / "overlays" / date / f"{stem}.jpg")
        images[split].append(image_record(image_id, file_name, record["width"], record["height"],
                                          observation_date=date, site=site))
        size = (record["height"], record["width"])
        for label in record["labels"]:
            ann_id += 1
            element_label = ElementLabel(label["element"], label["area_px"], tuple(label["bbox_xywh"]),
                                         size, label["counts"])
            annotations[split].append(annotation_record(
                element_label, image_id=image_id, ann_id=ann_id,
                category_id=settings.categories.index(label["category"]) + 1, ifc_guid=label["ifc_guid"],
                ifc_class=label["ifc_class"], px_count_all=label["px_count_all"],
                segmentation_format=settings.segmentation_format))
        crop_root = folder / "crops"
        if crop_root.is_dir():
            prefix = stem.replace("/", "__") + "_"
            for crop in sorted(crop_root.glob(f"*/{prefix}*.jpg")):
                place_image(crop, crops / crop.parent.name / f"{date}_{crop.name}")
    del entries  # the records; the annotations hold what they need of them
    documents = {}
    for split in SPLITS:
        path = dataset / "annotations" / f"instances_{split}.json"
        write_coco(path, images[split], annotations[split], categories,
                   info={"description": f"bimlabel dataset of site {site}", "site": site})
        # what the summary counts, without the masks (not the file read back: a second copy of them)
        documents[split] = {"images": images[split], "categories": categories,
                            "annotations": [{k: a[k] for k in SUMMARY_FIELDS} for a in annotations[split]]}
        annotations[split] = []
    summary = dataset_summary(documents)
    (dataset / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    (dataset / "summary.md").write_text(summary_markdown(summary))
    inputs_file = site_out / "cache" / INPUTS_FILE
    inputs_file.unlink(missing_ok=True)  # no stale claim while the swap is under way
    for name in ("dataset", "crops"):
        _swap(staging / name, site_out / name)
    shutil.rmtree(staging, ignore_errors=True)
    inputs_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = inputs_file.with_name(f".{INPUTS_FILE}.tmp")
    tmp.write_text(json.dumps({"digest": inputs}) + "\n")
    os.replace(tmp, inputs_file)
    return summary


def _inputs_digest(site: str, observations: list[dict], settings: DatasetSettings) -> str:
    """Everything the dataset is made of: batch folders are named by the hash of their own inputs."""
    return digest_of({"site": site, "settings": settings.__dict__,
                      "observations": sorted([m["date"], m["images_dir"], sorted(Path(b).name for b in m["batches"])]
                                             for m in observations)})


def _current_summary(site_out: Path, inputs: str) -> dict | None:
    """The summary of the dataset in place when it was written from `inputs` and is complete."""
    dataset = site_out / "dataset"
    try:
        recorded = json.loads((site_out / "cache" / INPUTS_FILE).read_text())["digest"]
        if recorded != inputs or not all((dataset / "annotations" / f"instances_{s}.json").is_file()
                                         for s in SPLITS):
            return None
        return json.loads((dataset / "summary.json").read_text())
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _swap(new: Path, final: Path) -> None:
    """Replace `final` by `new` with renames only (the old folder is removed afterwards)."""
    if not new.exists():
        new.mkdir(parents=True)
    old = final.with_name(f".{final.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(new, final)
    shutil.rmtree(old, ignore_errors=True)


def read_dataset(dataset_dir: str | Path) -> dict:
    """All splits of a written dataset as one COCO dict (ids are unique across splits already)."""
    dataset_dir = Path(dataset_dir)
    merged: dict = {"images": [], "annotations": [], "categories": []}
    for split in SPLITS:
        path = dataset_dir / "annotations" / f"instances_{split}.json"
        if not path.is_file():
            raise ValueError(f"{path}: missing (not a bimlabel dataset?)")
        document = json.loads(path.read_text())
        merged["images"] += document["images"]
        merged["annotations"] += document["annotations"]
        merged["categories"] = document["categories"]
    return merged
