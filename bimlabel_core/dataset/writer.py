"""Assemble the dataset of a site from its observations' labelled batches, then swap it into place.

The writer streams: photos are taken in the order of their sorted keys ("date/name"), which fixes every
id (image ids by key, annotation ids in image-id order), so the files do not depend on how the photos
were batched or in which order the batches come. A batch's records.json (every label's RLE) is read
when its first photo is needed and dropped after its last; each COCO file is written record by record
(coco.CocoFileWriter) and the summary counted image by image (dataset.SummaryCounter). Memory holds
the photos' keys and one batch's records (for batches of consecutive names), however many photos.

Everything is built in a staging folder of its own (a temporary name directly in OUT/<name>, see
atomic_files) and renamed into OUT/<name>/dataset and OUT/<name>/crops at the end, so no reader sees a
half-written dataset and two runs never share a staging folder. The user's photos are copied
(copy-on-write clones where the file system has them) or symlinked, never hard-linked, so editing a
dataset image never edits a photo; bimlabel's own files (fetched photos, label PNGs, overlays, crops)
are hard-linked from its cache.

A rerun whose inputs (settings and the observations' content-addressed batch folders) are those of
the dataset in place keeps it as it is when every file the dataset lists is still there.
"""

from __future__ import annotations

import glob
import json
import os
import re
import shutil
from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

from bimlabel_core.config.site import (
    SPLITS,
    DatasetConfig,
    LabelSettings,
    PhotoPlacement,
    SegmentationFormat,
    Site,
    SplitBy,
    SplitSettings,
)
from bimlabel_core.dataset.placement import PlaceMode, is_copy_of, place_image
from bimlabel_core.dataset.yolo_export import YOLO, YoloWriter, check_photo_names, label_path, point_data_yaml_at
from bimlabel_core.files.atomic_files import (
    replace_folder,
    temporary_name,
    write_bytes_atomically,
    write_file_atomically,
)
from bimlabel_core.files.digests import digest_of
from bimlabel_core.files.output_names import check_photo_name, crop_prefix, label_png_name, overlay_name
from bimlabel_core.labels.batch_summary import RECORDS_FILE, labels_by_category, read_batch_summary

INPUTS_FILE = "dataset-inputs.json"
"""In OUT/<name>/cache: the digest of the inputs of the dataset in place and the photos it holds."""
DATASET_LAYOUT = 2
"""The dataset's file layout, part of the inputs digest (2: label PNGs and overlays named by the
photo's whole file name, output_names); a dataset of another layout is rebuilt."""
_CROP_KEY = re.compile(r"[0-9A-Za-z_-]{22}")
"""The key of a crop file after its photo's prefix: a GlobalId with '$' written as '-' (write_crops)."""


@dataclass(frozen=True)
class DatasetSettings:
    """How labelled photos become the COCO dataset: the site file's [split], [labels] and [dataset]
    settings the writer uses (:meth:`for_site`), defaults theirs."""

    categories: tuple[str, ...]
    """Label categories in id order (ids 1..n)."""
    ratios: tuple[float, float, float] = SplitSettings.ratios
    """Train, val and test shares (dataset.assign_splits)."""
    split_by: SplitBy = SplitSettings.split_by
    """'image' or 'observation' (dataset.assign_splits)."""
    seed: int = SplitSettings.seed
    """Seed of the split."""
    segmentation_format: SegmentationFormat = LabelSettings.segmentation_format
    """'rle' or 'polygon' (coco.annotation_record)."""
    photos: PhotoPlacement = DatasetConfig.photos
    """How dataset/images/<split>/ holds the user's photos: "copy" (a file of its own; a copy-on-write clone
    where the file system has them, else a full copy) or "symlink" (an absolute link to the photo).
    Never a hard link: editing a dataset image must not edit the photo. Photos bimlabel fetched into
    its own cache (a manifest's images_in_cache) are hard-linked whatever this says."""

    yolo: bool = DatasetConfig.yolo
    """Also write OUT/<name>/yolo (dataset.yolo_export)."""
    keep_empty_categories: bool = DatasetConfig.keep_empty_categories
    """List the categories without annotations too (by default they are left out, ids unchanged)."""

    def __post_init__(self) -> None:
        if self.photos not in get_args(PhotoPlacement):
            raise ValueError(f"[dataset] photos must be 'copy' or 'symlink', got {self.photos!r}")

    @classmethod
    def for_site(cls, site: Site, categories: tuple[str, ...], seed: int | None = None) -> DatasetSettings:
        """The site's settings; `seed` (the command line's --seed) overrides [split] seed."""
        return cls(categories=categories, ratios=site.split.ratios, split_by=site.split.split_by,
                   seed=site.split.seed if seed is None else seed,
                   segmentation_format=site.labels.segmentation_format, photos=site.dataset.photos,
                   yolo=site.dataset.yolo, keep_empty_categories=site.dataset.keep_empty_categories)


@dataclass(frozen=True)
class _Batch:
    """A labelled batch folder and where its photos are."""

    folder: Path
    date: str
    images_dir: Path
    photo_mode: PlaceMode


def write_dataset(site: str, observations: list[dict], settings: DatasetSettings, site_out: Path) -> dict:
    """Write OUT/<name>/dataset (and crops) from observation manifests; returns the summary.

    Each manifest: {"date": "YYYY-MM-DD", "images_dir": str, "batches": [batch folder, ...]} and
    optionally "images_in_cache": true when images_dir is bimlabel's own photo cache (default false).
    """
    site_out = Path(site_out)
    inputs = _inputs_digest(site, observations, settings)
    inputs_file = site_out / "cache" / INPUTS_FILE
    current = _current_summary(site_out, inputs_file, inputs)
    if current is not None:
        if settings.yolo:
            point_data_yaml_at(site_out / YOLO)  # the output folder may have moved since
        return current
    site_out.mkdir(parents=True, exist_ok=True)
    staging = temporary_name(site_out / "staging")
    staging.mkdir()
    try:
        summary, listing = _build(site, _batches(observations, settings), settings, staging, site_out / "dataset")
        inputs_file.unlink(missing_ok=True)  # no stale claim while the swap is under way
        for name in ("dataset", "crops", YOLO):
            if (staging / name).is_dir():
                replace_folder(staging / name, site_out / name)
            elif (site_out / name).exists():  # a YOLO folder of an earlier run's settings: not this dataset's
                replace_folder(_empty_folder(staging / name), site_out / name)
                shutil.rmtree(site_out / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    write_file_atomically(inputs_file, lambda tmp: _write_json(tmp, {"digest": inputs, "files": listing}))
    return summary


def _empty_folder(path: Path) -> Path:
    path.mkdir()
    return path


def _write_json(path: Path, value: Any) -> None:
    """Compact JSON and a newline, written in pieces (the listing of 100k photos is megabytes)."""
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(value, fh, separators=(",", ":"))
        fh.write("\n")


def _batches(observations: list[dict], settings: DatasetSettings) -> list[_Batch]:
    batches = []
    for manifest in sorted(observations, key=lambda m: m["date"]):
        in_cache = manifest.get("images_in_cache", False)
        if not isinstance(in_cache, bool):
            raise ValueError(f"observation {manifest['date']}: images_in_cache must be true or false, "
                             f"got {in_cache!r}")
        mode = "link" if in_cache else settings.photos
        batches += [_Batch(Path(folder), manifest["date"], Path(manifest["images_dir"]), mode)
                    for folder in manifest["batches"]]
    return batches


def _build(site: str, batches: list[_Batch], settings: DatasetSettings, staging: Path,
           previous: Path) -> tuple[dict, dict]:
    """staging/dataset and staging/crops; the summary and the listing of the photos (for the reuse check).
    previous: the dataset in place, whose copies of unchanged photos are reused (hard-linked)."""
    # imported here: a rerun with nothing changed needs neither numba nor pycocotools nor OpenCV
    import numpy as np

    from bimlabel_core.dataset.splits import split_indices
    from bimlabel_core.dataset.summary import SummaryCounter, summary_markdown
    from bimlabel_core.labels.coco import CocoFileWriter, category_records, image_record

    keys, batch_of, batch_labels = _photo_keys(batches)
    if settings.yolo:
        check_photo_names(keys)
    splits = split_indices(keys, [batches[b].date for b in batch_of], settings.ratios, settings.seed,
                           settings.split_by)
    categories = category_records(settings.categories)
    category_ids = {c["name"]: c["id"] for c in categories}
    instances = _labels_by_category(batches, batch_labels, category_ids)
    listed = _listed_categories(categories, instances, settings.keep_empty_categories)
    dataset, crops = staging / "dataset", staging / "crops"
    crops.mkdir(parents=True)
    counter = SummaryCounter({c["id"]: c["name"] for c in categories}, SPLITS)
    info = {"description": f"bimlabel dataset of site {site}", "site": site}
    writers = {s: CocoFileWriter(dataset / "annotations" / f"instances_{s}.json", listed, info) for s in SPLITS}
    yolo = YoloWriter(staging / YOLO, previous.parent / YOLO, [c["name"] for c in listed],
                      {c["id"]: k for k, c in enumerate(listed)}, SPLITS) if settings.yolo else None
    records = _BatchRecords(batches, batch_of)
    overlays = []
    ann_id = 0
    try:
        for image_id, (key, b, s) in enumerate(zip(keys, batch_of, splits.tolist(), strict=True), start=1):
            batch, split = batches[b], SPLITS[s]
            record = records.take(b, key.split("/", 1)[1])
            if _place_files(batch, record["name"], split, staging, previous):
                overlays.append(key)
            writers[split].add_image(image_record(image_id, key, record["width"], record["height"],
                                                  observation_date=batch.date, site=site))
            annotations, labels = _annotations(record, image_id, ann_id + 1, settings, category_ids, batch.folder)
            for annotation in annotations:
                writers[split].add_annotation(annotation)
            if yolo is not None:
                yolo.add_photo(split, key, dataset / IMAGES / split / key, record["width"], record["height"],
                               [(a["category_id"], label) for a, label in zip(annotations, labels, strict=True)])
            ann_id += len(annotations)
            counter.add_images(split)
            counter.add_labels(split, annotations)
        for writer in writers.values():
            writer.close()
        if yolo is not None:
            yolo.close()
    finally:
        for writer in writers.values():
            writer.abort()
    summary = counter.summary()
    write_bytes_atomically(dataset / CATEGORY_IDS_FILE, _category_ids_json(categories, instances, listed))
    write_bytes_atomically(dataset / "summary.json", (json.dumps(summary, indent=1, sort_keys=True) + "\n").encode())
    write_bytes_atomically(dataset / "summary.md", summary_markdown(summary).encode())
    listing = {"images": {s: [keys[i] for i in np.flatnonzero(splits == j).tolist()] for j, s in enumerate(SPLITS)},
               "overlays": overlays, "yolo": settings.yolo}
    return summary, listing


CATEGORY_IDS_FILE = "category_ids.json"
"""dataset/category_ids.json: every configured category, its COCO id (its place in the configured order,
the value of its pixels in the semantic PNGs), its annotations and whether the COCO files list it."""


def _labels_by_category(batches: list[_Batch], batch_labels: list[dict[str, int]],
                        category_ids: dict[str, int]) -> dict[str, int]:
    """Annotations per category over all batches (batch_labels: each batch's, _photo_keys)."""
    totals = dict.fromkeys(category_ids, 0)
    for batch, counts in zip(batches, batch_labels, strict=True):
        for category, count in counts.items():
            if category not in totals:
                raise ValueError(f"labelled batch {batch.folder}: labels of category {category!r}, not one of the "
                                 f"dataset's {list(category_ids)}")
            totals[category] += count
    return totals


def _listed_categories(categories: list[dict], instances: dict[str, int], keep_empty: bool) -> list[dict]:
    """The categories the COCO files list: those with annotations, or all of them when keep_empty is set
    or no category has any (ids are never renumbered)."""
    if keep_empty or not any(instances.values()):
        return categories
    return [c for c in categories if instances[c["name"]] > 0]


def _category_ids_json(categories: list[dict], instances: dict[str, int], listed: list[dict]) -> bytes:
    names = {c["name"] for c in listed}
    rows = [{"id": c["id"], "name": c["name"], "annotations": instances[c["name"]], "listed": c["name"] in names}
            for c in categories]
    return (json.dumps(rows, indent=1) + "\n").encode()


def _photo_keys(batches: list[_Batch]) -> tuple[list[str], array, list[dict[str, int]]]:
    """The key ("date/name") of every photo of every batch, sorted, and the number of its batch; and each
    batch's labels per category. From the batches' small summaries (each read once), not their records."""
    keys, batch_of, batch_labels = [], array("I"), []
    for b, batch in enumerate(batches):
        summary = read_batch_summary(batch.folder)
        for name in summary["visible_px"]:
            keys.append(f"{batch.date}/{check_photo_name(name, str(batch.folder))}")
            batch_of.append(b)
        batch_labels.append(labels_by_category(batch.folder, summary))
    order = sorted(range(len(keys)), key=keys.__getitem__)
    keys, batch_of = [keys[i] for i in order], array("I", (batch_of[i] for i in order))
    del order
    for k in range(len(keys) - 1):
        if keys[k] == keys[k + 1]:
            raise ValueError(f"photo {keys[k]} is in two batches: {batches[batch_of[k]].folder} and "
                             f"{batches[batch_of[k + 1]].folder}")
    return keys, batch_of, batch_labels


class _BatchRecords:
    """The records of the batches in use: a batch's records.json is read when its first photo is taken
    and dropped when its last is (each record is handed out once)."""

    def __init__(self, batches: list[_Batch], batch_of: Sequence[int]):
        self._batches = batches
        self._remaining = [0] * len(batches)
        for b in batch_of:
            self._remaining[b] += 1
        self._loaded: dict[int, dict[str, dict]] = {}

    def take(self, b: int, name: str) -> dict:
        """The record of photo `name` of batch b."""
        if b not in self._loaded:
            path = self._batches[b].folder / RECORDS_FILE
            try:
                images = json.loads(path.read_text())["images"]
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{path}: not a labelled batch's records ({exc})") from None
            self._loaded[b] = {r["name"]: r for r in images}
            if len(self._loaded[b]) != self._remaining[b]:
                raise ValueError(f"{path}: {len(images)} photos, but its summary lists {self._remaining[b]}")
        record = self._loaded[b].pop(name, None)
        if record is None:
            raise ValueError(f"{self._batches[b].folder / RECORDS_FILE}: no record of photo {name!r}, which "
                             "its summary lists")
        self._remaining[b] -= 1
        if self._remaining[b] == 0:
            del self._loaded[b]
        return record


IMAGES = "images"
"""dataset/images/{split}/<file_name>: the photos, in the COCO layout Datumaro, CVAT and the COCO tools
expect (CONTRACT.md); an image record's file_name (<date>/<photo>) is relative to images/{split}/."""


def _place_files(batch: _Batch, name: str, split: str, staging: Path, previous: Path) -> bool:
    """The photo, its label PNGs, overlay and crops into staging; whether it has an overlay."""
    date, dataset = batch.date, staging / "dataset"
    _place_photo(batch.images_dir / name, dataset / IMAGES / split / date / name, batch.photo_mode,
                 [previous / IMAGES / s / date / name for s in SPLITS]
                 + [previous / s / date / name for s in SPLITS])  # a dataset of the layout before images/
    for kind in ("semantic", "instances"):
        place_image(batch.folder / kind / label_png_name(name), dataset / kind / split / date / label_png_name(name),
                    "link")
    overlay = batch.folder / "overlays" / overlay_name(name)
    has_overlay = overlay.is_file()
    if has_overlay:
        place_image(overlay, dataset / "overlays" / date / overlay_name(name), "link")
    crop_root = batch.folder / "crops"
    if crop_root.is_dir():
        prefix = crop_prefix(name)
        for crop in sorted(crop_root.glob(f"*/{glob.escape(prefix)}*.jpg")):
            if _CROP_KEY.fullmatch(crop.name[len(prefix):-len(".jpg")]):  # not a photo named prefix + ...
                place_image(crop, staging / "crops" / crop.parent.name / f"{date}_{crop.name}", "link")
    return has_overlay


def _place_photo(photo: Path, dst: Path, mode: PlaceMode, earlier: list[Path]) -> None:
    """The photo at dst; in "copy" mode a hard link to an unchanged copy of it among `earlier` (the
    dataset in place, the copy is the dataset's own file) when there is one, so a rebuild copies only
    new or changed photos."""
    for copy in earlier if mode == "copy" else []:
        if is_copy_of(copy, photo):
            try:
                place_image(copy, dst, "link")
                return
            except (OSError, ValueError):  # removed meanwhile (another run swapped its dataset in)
                break
    place_image(photo, dst, mode)


def _annotations(record: dict, image_id: int, first_id: int, settings: DatasetSettings,
                 category_ids: dict[str, int], folder: Path) -> tuple[list[dict[str, Any]], list[Any]]:
    """The COCO annotations of one photo's record, ids from first_id, and their visible masks."""
    from bimlabel_core.labels.coco import annotation_record
    from bimlabel_core.labels.element_labels import ElementLabel

    size = (record["height"], record["width"])
    annotations, labels = [], []
    for ann_id, label in enumerate(record["labels"], start=first_id):
        category_id = category_ids.get(label["category"])
        if category_id is None:
            raise ValueError(f"{folder / RECORDS_FILE}: photo {record['name']!r} has a label of category "
                             f"{label['category']!r}, not one of the dataset's {list(category_ids)}")
        element_label = ElementLabel(label["element"], label["area_px"], tuple(label["bbox_xywh"]), size,
                                     label["counts"])
        annotations.append(annotation_record(
            element_label, image_id=image_id, ann_id=ann_id, category_id=category_id, ifc_guid=label["ifc_guid"],
            ifc_class=label["ifc_class"], px_count_all=label["px_count_all"],
            segmentation_format=settings.segmentation_format,
            **({"score": label["score"]} if "score" in label else {})))
        labels.append(element_label)
    return annotations, labels


def _inputs_digest(site: str, observations: list[dict], settings: DatasetSettings) -> str:
    """Everything the dataset is made of: batch folders are named by the hash of their own inputs."""
    return digest_of({"site": site, "settings": settings.__dict__, "layout": DATASET_LAYOUT,
                      "observations": sorted([m["date"], m["images_dir"], m.get("images_in_cache", False),
                                              sorted(Path(b).name for b in m["batches"])] for m in observations)})


def _current_summary(site_out: Path, inputs_file: Path, inputs: str) -> dict | None:
    """The summary of the dataset in place when it was written from `inputs` and every file it lists
    is there; None otherwise (also when its record or summary cannot be read)."""
    try:
        recorded = json.loads(inputs_file.read_text())
        if recorded["digest"] != inputs or not (site_out / "crops").is_dir():
            return None
        dataset = str(site_out / "dataset")
        if not all(os.path.isfile(os.path.join(dataset, p)) for p in listed_files(recorded["files"])):
            return None
        yolo = str(site_out / YOLO)
        if not all(os.path.isfile(os.path.join(yolo, p)) for p in yolo_files(recorded["files"])):
            return None
        summary = json.loads((site_out / "dataset" / "summary.json").read_text())
        return summary if isinstance(summary, dict) else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def listed_files(listing: dict) -> Iterator[str]:
    """The files of a dataset (paths relative to dataset/) that its listing names: the COCO files and
    summary, every photo and its two label PNGs, the overlays (crops are not listed)."""
    yield from [f"annotations/instances_{s}.json" for s in SPLITS] + ["summary.json", "summary.md", CATEGORY_IDS_FILE]
    for split, keys in listing["images"].items():
        for key in keys:
            date, name = key.split("/", 1)
            png = f"{date}/{label_png_name(name)}"
            yield from (f"{IMAGES}/{split}/{key}", f"semantic/{split}/{png}", f"instances/{split}/{png}")
    for key in listing["overlays"]:
        date, name = key.split("/", 1)
        yield f"overlays/{date}/{overlay_name(name)}"


def yolo_files(listing: dict) -> Iterator[str]:
    """The files of the YOLO folder (paths relative to yolo/) the listing names; none without YOLO."""
    if not listing.get("yolo", False):
        return
    yield "data.yaml"
    for split, keys in listing["images"].items():
        for key in keys:
            yield from (f"images/{split}/{key}", label_path(split, key))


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
