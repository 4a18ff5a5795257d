"""COCO instance records (categories, images, annotations) and their deterministic, atomic writing.

The records follow the contract's "Output" section and what pycocotools, Detectron2, MMDetection,
FiftyOne and CVAT read: ids are positive integers (COCOeval treats id 0 as "unmatched"), category ids
are 1..n in the given order, ``segmentation`` is compressed RLE by default, ``bbox`` is
``[x, y, w, h]`` of the visible mask exactly as ``pycocotools.mask.toBbox`` gives it, ``area`` is the
visible pixel count (= ``pycocotools.mask.area``), ``iscrowd`` is 0 and there is never an ``ignore``
key (Detectron2 reads it as a crowd flag).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pycocotools import mask as mask_utils

from bimlabel_core.config.site import LabelSettings, SegmentationFormat
from bimlabel_core.files.atomic_files import temporary_name, write_bytes_atomically
from bimlabel_core.labels.element_labels import ElementLabel, RleDict, convex_hull, extract_labels
from bimlabel_core.labels.polygon_tracing import coco_polygons, corner_polygons

SUPERCATEGORY = "building_element"
"""The one supercategory of every label category."""
DEFAULT_INFO: dict[str, Any] = {"description": "bimlabel: photos labelled from 4D BIM and COLMAP poses"}
"""The `info` block when the caller gives none (no dates or timestamps, so reruns are identical)."""
_GLOBAL_ID = re.compile(r"[0-9A-Za-z_$]{22}")


# --- categories ------------------------------------------------------------------------------------

def category_records(names: Sequence[str]) -> list[dict[str, Any]]:
    """COCO categories for an ordered tuple of names: ids 1..n in the given order.

    Build them from the configured category list (never from the data) so every split, and every run
    of the same configuration, has the same ids.
    """
    names = list(names)
    if not names:
        raise ValueError("at least one category name is needed")
    for name in names:
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"category names must be non-empty strings, got {name!r}")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"category names must be unique, repeated: {', '.join(duplicates)}")
    return [{"id": i + 1, "name": name, "supercategory": SUPERCATEGORY} for i, name in enumerate(names)]


# --- filtering --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LabelFilter:
    """Which visible elements become annotations; the rest stay unlabelled pixels (no "ignore" flag).

    The defaults drop specks too small to train a mask head on and keep everything else, however
    occluded: an element that is clearly visible but unlabelled teaches a detector to miss it.
    """

    min_visible_px: int = LabelSettings.min_visible_px
    """Fewest visible pixels ([labels] min_visible_px)."""
    min_visib_fract: float = LabelSettings.min_visib_fract
    """Smallest visible fraction of the full projection ([labels] min_visib_fract; bop_toolkit evaluates
    targets >= 0.1)."""
    drop_zero_size_boxes: bool = True
    """Drop labels whose box has no width or height (Detectron2 rejects them)."""

    def __post_init__(self) -> None:
        if self.min_visible_px < 0:
            raise ValueError(f"min_visible_px must be >= 0, got {self.min_visible_px}")
        if not 0.0 <= self.min_visib_fract <= 1.0:
            raise ValueError(f"min_visib_fract must be in [0, 1], got {self.min_visib_fract}")

    def keeps(self, label: ElementLabel, px_count_all: int) -> bool:
        """Whether `label`, whose full projection covers px_count_all pixels, becomes an annotation."""
        if label.area_px < max(1, self.min_visible_px):
            return False
        if self.drop_zero_size_boxes and (label.bbox_xywh[2] <= 0 or label.bbox_xywh[3] <= 0):
            return False
        return visib_fract(label.area_px, px_count_all) >= self.min_visib_fract


def visib_fract(px_count_visib: int, px_count_all: int) -> float:
    """Visible pixels / pixels of the full projection, clamped to [0, 1].

    The full silhouette is rendered separately, on a larger canvas; where it comes out smaller than
    the visible mask (px_count_all < px_count_visib, e.g. a sliver rasterised differently) the element
    counts as fully visible: 1.0. Both counts are still written as given.
    """
    if px_count_visib < 0 or px_count_all < 0:
        raise ValueError(f"pixel counts must be >= 0, got visible {px_count_visib}, all {px_count_all}")
    if px_count_all <= px_count_visib:
        return 1.0 if px_count_visib > 0 else 0.0
    return px_count_visib / px_count_all


# --- records ----------------------------------------------------------------------------------------

def image_record(image_id: int, file_name: str, width: int, height: int, *, observation_date: str,
                 site: str, **extra: Any) -> dict[str, Any]:
    """A COCO image: id, file_name (relative to dataset/images/<split>/), width, height, observation_date
    (ISO date), site, then any extra fields in the order given."""
    _check_id("image id", image_id)
    if width <= 0 or height <= 0:
        raise ValueError(f"image {file_name!r}: width and height must be > 0, got {width} x {height}")
    return {"id": int(image_id), "file_name": str(file_name), "width": int(width), "height": int(height),
            "observation_date": str(observation_date), "site": str(site), **extra}


def annotation_record(label: ElementLabel, *, image_id: int, ann_id: int, category_id: int, ifc_guid: str,
                      ifc_class: str, px_count_all: int,
                      segmentation_format: SegmentationFormat = LabelSettings.segmentation_format,
                      amodal_rle: RleDict | npt.NDArray[np.bool_] | None = None,
                      amodal_bbox: Sequence[float] | None = None, score: float | None | object = ...
                      ) -> dict[str, Any]:
    """One COCO annotation with the contract's fields, in this order:

    id, image_id, category_id, segmentation, area, bbox, iscrowd, ifc_guid, ifc_class, visib_fract,
    px_count_visib, px_count_all, convex_hull, attributes (the extra fields again: :data:`ATTRIBUTE_FIELDS`,
    and score where given) [, amodal_segmentation] [, bbox_amodal] [, score].

    score: given only with ``[labels] occlusion``: the share of the label that the data confirms (the
    photo's neighbours agree, or the points on it lie on the BIM surface); None where nothing could tell.

    segmentation is the compressed RLE of the visible mask, or with segmentation_format="polygon" one
    polygon per part through its boundary pixels' centres (polygon_tracing.coco_polygons: cv2.fillPoly
    gives the mask back), with "polygon_pycocotools" one around its pixels' corners (corner_polygons:
    pycocotools gives it back); a mask with a hole keeps its RLE, so area always agrees with it. area and
    px_count_visib are the visible pixels; bbox is [x, y, w, h] as pycocotools.mask.toBbox gives it;
    visib_fract is `visib_fract(area, px_count_all)`; convex_hull is a flat pixel-corner polygon.
    amodal_rle is the unoccluded mask inside the frame, as an RLE or an (h, w) bool mask; bbox_amodal
    is amodal_bbox when given (it may extend outside the frame), else the box of amodal_rle.
    """
    for what, value in (("annotation id", ann_id), ("image id", image_id), ("category id", category_id)):
        _check_id(what, value)
    if not _GLOBAL_ID.fullmatch(str(ifc_guid)):
        raise ValueError(f"ifc_guid {ifc_guid!r} is not a 22-character IFC GlobalId")
    if label.area_px <= 0:
        raise ValueError(f"element {label.element}: an annotation needs visible pixels")
    if segmentation_format == "rle":
        segmentation: Any = label.rle
    elif segmentation_format in ("polygon", "polygon_pycocotools"):
        segmentation = (coco_polygons if segmentation_format == "polygon" else corner_polygons)(label)
        if segmentation is None:
            segmentation = label.rle
    else:
        raise ValueError(f"segmentation_format must be 'rle', 'polygon' or 'polygon_pycocotools', "
                         f"got {segmentation_format!r}")
    record: dict[str, Any] = {
        "id": int(ann_id), "image_id": int(image_id), "category_id": int(category_id),
        "segmentation": segmentation, "area": int(label.area_px),
        "bbox": [float(v) for v in label.bbox_xywh], "iscrowd": 0,
        "ifc_guid": str(ifc_guid), "ifc_class": str(ifc_class),
        "visib_fract": visib_fract(label.area_px, int(px_count_all)),
        "px_count_visib": int(label.area_px), "px_count_all": int(px_count_all),
        "convex_hull": convex_hull(label),
    }
    record["attributes"] = {key: record[key] for key in ATTRIBUTE_FIELDS}
    if score is not ...:
        if score is not None and not 0.0 <= float(score) <= 1.0:
            raise ValueError(f"element {label.element}: score must be in [0, 1] or None, got {score!r}")
        record["attributes"]["score"] = None if score is None else float(score)
    if amodal_rle is not None:
        amodal = _amodal_label(amodal_rle, label)
        record["amodal_segmentation"] = amodal.rle
        if amodal_bbox is None:
            amodal_bbox = amodal.bbox_xywh
    if amodal_bbox is not None:
        box = [float(v) for v in amodal_bbox]
        if len(box) != 4 or not all(np.isfinite(box)) or box[2] < 0 or box[3] < 0:
            raise ValueError(f"element {label.element}: amodal_bbox must be finite [x, y, w >= 0, h >= 0],"
                             f" got {list(amodal_bbox)}")
        record["bbox_amodal"] = box
    if score is not ...:
        record["score"] = record["attributes"]["score"]
    return record


ATTRIBUTE_FIELDS = ("ifc_guid", "ifc_class", "visib_fract", "px_count_visib", "px_count_all")
"""The contract's extra annotation fields, also under ``attributes``: where Datumaro / CVAT and
supervision keep an annotation's own fields (they drop other top-level keys)."""


def _amodal_label(amodal: RleDict | npt.NDArray[np.bool_], label: ElementLabel) -> ElementLabel:
    if isinstance(amodal, dict):
        size = tuple(int(v) for v in amodal["size"])
        if size != label.size:
            raise ValueError(f"element {label.element}: amodal RLE size {size} is not {label.size}")
        rle = dict(amodal)
        if isinstance(rle["counts"], list):  # uncompressed RLE
            rle = mask_utils.frPyObjects(rle, *size)
        mask = mask_utils.decode(rle).astype(bool)
    else:
        mask = np.asarray(amodal, bool)
        if mask.shape != label.size:
            raise ValueError(f"element {label.element}: amodal mask shape {mask.shape} is not {label.size}")
    found = extract_labels(np.where(mask, np.int32(0), np.int32(-1)))
    if 0 not in found:
        raise ValueError(f"element {label.element}: the amodal mask is empty")
    return found[0]


def _check_id(what: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {value!r}")


# --- the document -----------------------------------------------------------------------------------

def coco_document(images: list[dict], annotations: list[dict], categories: list[dict],
                  info: dict | None = None) -> dict[str, Any]:
    """The COCO dict (info, licenses, images, annotations, categories), records sorted by id and
    checked: ids unique, every annotation's image and category exist."""
    images = sorted(images, key=lambda r: r["id"])
    annotations = sorted(annotations, key=lambda r: r["id"])
    categories = sorted(categories, key=lambda r: r["id"])
    for kind, records in (("image", images), ("annotation", annotations), ("category", categories)):
        ids = [r["id"] for r in records]
        repeated = sorted({i for i, j in zip(ids, ids[1:], strict=False) if i == j})
        if repeated:
            raise ValueError(f"{kind} ids must be unique, repeated: {repeated[:10]}")
    image_ids = {r["id"] for r in images}
    category_ids = {r["id"] for r in categories}
    for ann in annotations:
        if ann["image_id"] not in image_ids:
            raise ValueError(f"annotation {ann['id']}: image {ann['image_id']} is not in the images")
        if ann["category_id"] not in category_ids:
            raise ValueError(f"annotation {ann['id']}: category {ann['category_id']} is not known")
        if "ignore" in ann:
            raise ValueError(f"annotation {ann['id']}: has an 'ignore' key (Detectron2 reads it as crowd)")
    return {"info": dict(DEFAULT_INFO if info is None else info), "licenses": [],
            "images": images, "annotations": annotations, "categories": categories}


def write_coco(path: str | Path, images: list[dict], annotations: list[dict], categories: list[dict],
               info: dict | None = None) -> Path:
    """Write a COCO instances file atomically; the same inputs give a byte-identical file.

    Records are sorted by id and keep their key order; JSON is compact UTF-8 with a final newline, no
    NaN (a NaN raises ValueError) and no timestamps (the caller's `info` is written as given).
    """
    document = coco_document(images, annotations, categories, info)
    return write_bytes_atomically(path, _json_bytes(document) + b"\n")


def _json_bytes(value: Any) -> bytes:
    """The COCO files' JSON: compact, UTF-8, keys in their order, no NaN (ValueError)."""
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode("utf-8")


class CocoFileWriter:
    """A COCO instances file written record by record, with the bytes write_coco gives for the same
    records, holding none of them: images go to a temporary file beside `path`, annotations to a
    second one, joined by close(), which renames the result to `path` (atomic, like write_coco).

    Images come in ascending id order, each followed by its own annotations in ascending id order
    (ids ascending across the file), so the file is sorted by id as write_coco sorts it. Use it as a
    context manager: leaving the block by an exception removes both temporaries and writes nothing.
    """

    def __init__(self, path: str | Path, categories: Sequence[Mapping[str, Any]], info: dict | None = None):
        self.path = Path(path)
        self._categories = sorted((dict(c) for c in categories), key=lambda c: c["id"])
        self._category_ids = {c["id"] for c in self._categories}
        if len(self._category_ids) != len(self._categories):
            raise ValueError(f"{self.path}: category ids must be unique")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._images_tmp, self._annotations_tmp = temporary_name(self.path), temporary_name(self.path)
        self._images = open(self._images_tmp, "xb", buffering=1 << 20)
        try:
            self._annotations = open(self._annotations_tmp, "xb", buffering=1 << 20)
        except OSError:
            self._images.close()
            self._images_tmp.unlink(missing_ok=True)
            raise
        self._images.write(b'{"info":' + _json_bytes(dict(DEFAULT_INFO if info is None else info))
                           + b',"licenses":[],"images":[')
        self._last_image_id = 0
        self._last_annotation_id = 0
        self._done = False

    def add_image(self, record: Mapping[str, Any]) -> None:
        """One image record (coco.image_record); its id above every earlier image's."""
        image_id = record["id"]
        if image_id <= self._last_image_id:
            raise ValueError(f"{self.path}: image {image_id} comes after image {self._last_image_id}")
        self._images.write((b"," if self._last_image_id else b"") + _json_bytes(record))
        self._last_image_id = image_id

    def add_annotation(self, record: Mapping[str, Any]) -> None:
        """One annotation (coco.annotation_record) of the image added last; its id above every earlier one's."""
        ann_id = record["id"]
        if ann_id <= self._last_annotation_id:
            raise ValueError(f"{self.path}: annotation {ann_id} comes after annotation {self._last_annotation_id}")
        if record["image_id"] != self._last_image_id:
            raise ValueError(f"{self.path}: annotation {ann_id} names image {record['image_id']}, not the image "
                             f"added last ({self._last_image_id})")
        if record["category_id"] not in self._category_ids:
            raise ValueError(f"{self.path}: annotation {ann_id}: category {record['category_id']} is not known")
        if "ignore" in record:
            raise ValueError(f"{self.path}: annotation {ann_id} has an 'ignore' key (Detectron2 reads it as crowd)")
        self._annotations.write((b"," if self._last_annotation_id else b"") + _json_bytes(record))
        self._last_annotation_id = ann_id

    def close(self) -> Path:
        """Join the two parts, fsync and rename the file to `path`; returns `path`. Once only."""
        if self._done:
            raise ValueError(f"{self.path}: already closed")
        try:
            self._annotations.close()
            self._images.write(b'],"annotations":[')
            with open(self._annotations_tmp, "rb") as part:
                shutil.copyfileobj(part, self._images, 1 << 20)
            self._images.write(b'],"categories":' + _json_bytes(self._categories) + b"}\n")
            self._images.flush()
            os.fsync(self._images.fileno())
            self._images.close()
            os.replace(self._images_tmp, self.path)
        finally:
            self.abort()
        return self.path

    def abort(self) -> None:
        """Close and remove the temporaries (the file at `path`, if any, is left as it was)."""
        self._done = True
        for handle, tmp in ((self._images, self._images_tmp), (self._annotations, self._annotations_tmp)):
            handle.close()
            tmp.unlink(missing_ok=True)

    def __enter__(self) -> CocoFileWriter:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        if exc_type is None and not self._done:
            self.close()
        else:
            self.abort()


def read_coco(path: str | Path) -> dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)
