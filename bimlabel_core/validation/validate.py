"""Automatic labels against manual COCO labels: p_o (Braun & Borrmann eq. 8-9), IoU and boundary F.

Matching, in this order:

- Images by ``file_name``, normalised (``\\`` -> ``/``, leading ``./`` dropped): equal names first, then,
  among the images left on both sides, equal base names where the base name is unique on both sides.
  An image in one file only is counted (``images_only_in_*``), not an error.
- Annotations within an image pair: by ``ifc_guid`` where both carry one (also read from CVAT's
  ``attributes.ifc_guid``), with no IoU threshold, since the GlobalId names the element; the rest by
  category *name* (``strip().casefold()``: ids differ between files) and IoU, greedily from the
  highest IoU down, one-to-one, IoU >= ``iou_match_min``. Two labels that both carry a GlobalId but
  different ones are different elements and are never paired by IoU.

Per manual label: ``p_o = |auto ∩ manual| / |manual|`` in pixels (0 when unmatched; not symmetric),
IoU, and the DAVIS boundary F-measure (Perazzi et al. 2016): the F-score of boundary precision and
recall, a boundary pixel counting as matched within ``tolerance`` pixels (Euclidean, pixel centres,
the same as DAVIS' dilation by a disk) of the other boundary. Boundary pixels are mask pixels with a
4-neighbour outside the mask; the image's own edge is not a boundary (a truncated element ends there
in both labels). Each pair is decoded over the union of its two boxes only (plus one pixel), never the
whole image, and never more than one pair at a time.
"""

from __future__ import annotations

import math
import posixpath
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
from pycocotools import mask as mask_utils
from scipy.spatial import cKDTree

from bimlabel_core.labels import element_labels as labels
from bimlabel_core.labels.element_labels import RleDict, decode_box

BOUNDARY_TOLERANCE_FRACTION = 0.008
"""Default boundary tolerance as a fraction of the image diagonal, rounded up to whole pixels: the
DAVIS default ``bound_th = 0.008`` (davis-matlab ``f_boundary.m``, davis-2017 ``f_measure``)."""
MatchedBy = Literal["ifc_guid", "iou", "none"]


@dataclass(frozen=True)
class LabelRow:
    """One manual label and how well the automatic labels cover it."""

    file_name: str
    """The manual file's ``file_name`` of the image."""
    manual_id: int
    """Annotation id in the manual file."""
    auto_id: int | None
    """Annotation id of the matched automatic label; None when the manual label was missed."""
    category: str
    """Category name of the manual label, normalised (``strip().casefold()``)."""
    ifc_guid: str | None
    """The manual label's GlobalId, else its matched automatic label's, else None."""
    area_px: int
    """Pixels of the manual label, |manual|."""
    p_o: float
    """|auto ∩ manual| / |manual| (eq. 8-9); 0 when unmatched."""
    iou: float
    """|auto ∩ manual| / |auto ∪ manual|; 0 when unmatched."""
    boundary_f: float
    """DAVIS boundary F-measure in [0, 1]; 0 when unmatched."""
    matched_by: MatchedBy
    """How the automatic label was found."""
    category_auto: str | None = None
    """The matched automatic label's category name (differs from ``category`` only for a GlobalId match)."""
    auto_area_px: int = 0
    """Pixels of the matched automatic label, |auto|; 0 when unmatched."""
    intersection_px: int = 0
    """|auto ∩ manual|, pixels."""

    @property
    def precision(self) -> float | None:
        """|auto ∩ manual| / |auto|: how much of the automatic label is right (p_o does not see a label
        that also covers what stands in front of the element); None when unmatched."""
        return self.intersection_px / self.auto_area_px if self.auto_area_px else None


@dataclass(frozen=True)
class ExtraLabel:
    """An automatic label of a matched image that no manual label took."""

    file_name: str
    """The automatic file's ``file_name`` of the image."""
    auto_id: int
    category: str
    ifc_guid: str | None
    area_px: int


@dataclass(frozen=True)
class ValidationResult:
    """Every manual label of the matched images, the automatic labels left over, and the image pairing."""

    rows: tuple[LabelRow, ...]
    """One per manual label of a matched image, in (image, annotation id) order."""
    extra: tuple[ExtraLabel, ...]
    """Automatic labels of matched images without a manual partner."""
    image_pairs: tuple[tuple[str, str], ...]
    """(auto file_name, manual file_name) of the matched images, sorted."""
    images_only_in_auto: tuple[str, ...]
    images_only_in_manual: tuple[str, ...]
    iou_match_min: float
    boundary_tolerance_px: float | None
    """The tolerance given; None: ``BOUNDARY_TOLERANCE_FRACTION`` of each image's diagonal."""
    min_area_px: int = 0
    """Manual labels with fewer pixels (and empty ones) are left out of ``summary()``."""

    def evaluated(self) -> tuple[LabelRow, ...]:
        """The rows the statistics are over: manual labels of at least ``max(min_area_px, 1)`` pixels."""
        floor = max(self.min_area_px, 1)
        return tuple(r for r in self.rows if r.area_px >= floor)

    def summary(self) -> dict[str, Any]:
        """Statistics over ``evaluated()``; the ``validate --json`` object. Means are None when count is 0.

        Unmatched manual labels count with p_o = IoU = boundary F = 0; ``p_o_mean_matched`` leaves them out.
        ``precision_mean`` is over the matched labels; ``pixel_precision`` (|auto ∩ manual| / |auto| over every
        automatic pixel of the matched images) also counts the automatic labels no manual label took.
        ``matched + missed == count``; ``extra`` counts automatic labels of matched images only.
        """
        rows = self.evaluated()
        matched = [r for r in rows if r.auto_id is not None]
        paired = [r for r in self.rows if r.auto_id is not None]  # an excluded manual label's partner too
        auto_px = sum(r.auto_area_px for r in paired) + sum(e.area_px for e in self.extra)
        per_category = {}
        for name in sorted({r.category for r in rows}):
            group = [r for r in rows if r.category == name]
            per_category[name] = {"count": len(group), "matched": sum(r.auto_id is not None for r in group),
                                  "p_o_mean": _stat([r.p_o for r in group]), "iou_mean": _stat([r.iou for r in group]),
                                  "precision_mean": _stat(_precisions(group)),
                                  "boundary_f_mean": _stat([r.boundary_f for r in group])}
        p_o = np.array([r.p_o for r in rows], np.float64)
        return {
            "count": len(rows), "p_o_mean": _stat(p_o), "p_o_median": _stat(p_o, np.median),
            "p_o_p05": _stat(p_o, lambda a: np.percentile(a, 5)), "p_o_min": _stat(p_o, np.min),
            "p_o_max": _stat(p_o, np.max), "p_o_mean_matched": _stat([r.p_o for r in matched]),
            "iou_mean": _stat([r.iou for r in rows]), "boundary_f_mean": _stat([r.boundary_f for r in rows]),
            "precision_mean": _stat(_precisions(matched)),
            "pixel_precision": sum(r.intersection_px for r in paired) / auto_px if auto_px else None,
            "matched": len(matched), "missed": len(rows) - len(matched), "extra": len(self.extra),
            "matched_by_ifc_guid": sum(r.matched_by == "ifc_guid" for r in matched),
            "category_mismatch": sum(r.category_auto not in (None, r.category) for r in matched),
            "excluded": len(self.rows) - len(rows), "min_area_px": self.min_area_px,
            "iou_match_min": self.iou_match_min, "boundary_tolerance_px": self.boundary_tolerance_px,
            "boundary_tolerance_fraction": BOUNDARY_TOLERANCE_FRACTION,
            "images_matched": len(self.image_pairs),
            "images_matched_by_basename": sum(_normalise(a) != _normalise(m) for a, m in self.image_pairs),
            "images_only_in_auto": len(self.images_only_in_auto),
            "images_only_in_manual": len(self.images_only_in_manual),
            "per_category": per_category,
        }


def _stat(values: Sequence[float] | npt.NDArray[np.float64], fn=np.mean) -> float | None:
    return float(fn(values)) if len(values) else None


# --- reading COCO --------------------------------------------------------------------------------

def check_coco(document: Any, source: str) -> None:
    """ValueError naming ``source`` unless document is a COCO object with images, annotations, categories."""
    if not isinstance(document, dict):
        raise ValueError(f"{source}: not COCO (the JSON is a {type(document).__name__}, not an object)")
    for key in ("images", "annotations", "categories"):
        if not isinstance(document.get(key), list):
            raise ValueError(f"{source}: not COCO (no {key!r} list)")


@dataclass(frozen=True)
class _Image:
    file_name: str
    height: int
    width: int
    annotations: tuple[dict, ...]


@dataclass(frozen=True)
class _Label:
    ann_id: int
    category: str
    guid: str | None
    rle: RleDict


def _index(document: Mapping[str, Any], source: str) -> tuple[dict[str, _Image], dict[int, str]]:
    """normalised file_name -> image, category id -> normalised name."""
    check_coco(document, source)
    categories = {}
    for c in document["categories"]:
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or "id" not in c:
            raise ValueError(f"{source}: category {c!r} has no id and name")
        categories[c["id"]] = c["name"].strip().casefold()
    by_id: dict[Any, dict] = {}
    for img in document["images"]:
        if not isinstance(img, dict) or not isinstance(img.get("file_name"), str) or "id" not in img:
            raise ValueError(f"{source}: image record {str(img)[:80]!r} has no id and file_name")
        if not all(isinstance(img.get(k), int) and img[k] > 0 for k in ("height", "width")):
            raise ValueError(f"{source}: image {img['file_name']!r}: height and width must be positive integers")
        by_id[img["id"]] = img
    anns: dict[Any, list[dict]] = {k: [] for k in by_id}
    for ann in document["annotations"]:
        if not isinstance(ann, dict) or not isinstance(ann.get("id"), int):
            raise ValueError(f"{source}: annotation {str(ann)[:60]!r} has no integer id")
        if ann.get("image_id") not in by_id:
            raise ValueError(f"{source}: annotation {ann['id']} names no image of the file")
        if ann.get("category_id") not in categories:
            raise ValueError(f"{source}: annotation {ann['id']}: category_id {ann.get('category_id')!r} "
                             "is not in 'categories'")
        anns[ann["image_id"]].append(ann)
    images = {_normalise(img["file_name"]): _Image(img["file_name"], img["height"], img["width"],
                                                   tuple(sorted(anns[key], key=lambda a: a["id"])))
              for key, img in by_id.items()}
    if len(images) < len(by_id):
        raise ValueError(f"{source}: two images have the same file_name")
    return images, categories


def _normalise(file_name: str) -> str:
    name = file_name.replace("\\", "/")
    while name.startswith("./"):
        name = name[2:]
    return name


def match_images(auto_names: Sequence[str], manual_names: Sequence[str]) -> tuple[
        list[tuple[str, str]], list[str], list[str]]:
    """(pairs (auto, manual), only in auto, only in manual) of normalised names: equal names, then equal
    base names unique among the names left on each side. All lists sorted."""
    common = set(auto_names) & set(manual_names)
    bases: tuple[dict[str, list[str]], dict[str, list[str]]] = ({}, {})
    for names, base in zip((auto_names, manual_names), bases, strict=True):
        for n in (n for n in names if n not in common):
            base.setdefault(posixpath.basename(n), []).append(n)
    pairs = [(n, n) for n in common] + [(found[0], bases[1][b][0]) for b, found in bases[0].items()
                                        if len(found) == 1 and len(bases[1].get(b, ())) == 1]
    paired_a, paired_m = {a for a, _ in pairs}, {m for _, m in pairs}
    return (sorted(pairs), sorted(n for n in auto_names if n not in paired_a),
            sorted(n for n in manual_names if n not in paired_m))


def segmentation_rle(segmentation: Any, height: int, width: int, where: str = "segmentation") -> RleDict:
    """A COCO segmentation of any kind -> compressed RLE ``{"size": [h, w], "counts": bytes}``.

    Accepts polygons (list of flat ``[x0, y0, x1, y1, ...]`` lists, as CVAT exports; polygons of fewer than
    three points are dropped, since pycocotools would read a 4-number one as a box), uncompressed RLE
    (``counts`` a list, as for ``iscrowd`` 1) and compressed RLE (``counts`` a string).
    """
    if isinstance(segmentation, list):
        polygons = []
        for poly in segmentation:
            if not isinstance(poly, list) or len(poly) % 2 or not all(isinstance(v, (int, float)) for v in poly):
                raise ValueError(f"{where}: a polygon must be a flat list of x, y numbers")
            if len(poly) >= 6:
                polygons.append([float(v) for v in poly])
        if not polygons:
            return mask_utils.frPyObjects({"size": [height, width], "counts": [height * width]}, height, width)
        return mask_utils.merge(mask_utils.frPyObjects(polygons, height, width))
    if isinstance(segmentation, dict) and "counts" in segmentation and "size" in segmentation:
        if not isinstance(segmentation["size"], list) or segmentation["size"] != [height, width]:
            raise ValueError(f"{where}: RLE size {segmentation['size']} is not the image's [{height}, {width}]")
        counts = segmentation["counts"]
        if isinstance(counts, (str, bytes)):
            data = counts.encode("ascii", "replace") if isinstance(counts, str) else counts
            _check_compressed(data, height * width, where)
            return {"size": [height, width], "counts": data}
        if (isinstance(counts, list) and all(isinstance(c, int) and c >= 0 for c in counts)
                and sum(counts) == height * width):
            return mask_utils.frPyObjects({"size": [height, width], "counts": counts}, height, width)
        raise ValueError(f"{where}: RLE counts must be a string or non-negative integers summing to h x w")
    raise ValueError(f"{where}: segmentation is neither polygons nor RLE")


def _check_compressed(data: bytes, n_pixels: int, where: str) -> None:
    """ValueError unless data is a well-formed compressed RLE whose counts cover exactly n_pixels (pycocotools
    loops forever on one that does not, and reads past the end of an unterminated one)."""
    codes = np.frombuffer(data, np.uint8)
    well_formed = codes.size and codes.min() >= 48 and codes.max() < 48 + 64 and not (codes[-1] - 48) & 0x20
    counts = labels._counts_from_string(codes) if well_formed else None  # labels' numba decoder
    if counts is None or (counts < 0).any() or int(counts.sum()) != n_pixels:
        raise ValueError(f"{where}: compressed RLE counts are malformed or do not sum to height x width")


def _labels(image: _Image, categories: Mapping[Any, str], source: str) -> list[_Label]:
    out = []
    for ann in image.annotations:
        where = f"{source}: image {image.file_name!r}, annotation {ann['id']}"
        rle = segmentation_rle(ann.get("segmentation"), image.height, image.width, where)
        out.append(_Label(ann["id"], categories[ann["category_id"]], _guid(ann), rle))
    return out


def _guid(ann: Mapping[str, Any]) -> str | None:
    attributes = ann.get("attributes")
    guid = ann.get("ifc_guid") or (attributes.get("ifc_guid") if isinstance(attributes, dict) else None)
    return guid.strip() if isinstance(guid, str) and guid.strip() else None


# --- matching and measuring ------------------------------------------------------------------------

def _greedy(iou: npt.NDArray[np.float64], allowed: npt.NDArray[np.bool_], taken_m: set[int],
            taken_a: set[int]) -> list[tuple[int, int]]:
    """(manual, auto) index pairs, highest IoU first (ties: lower indices), one-to-one, updating taken_*."""
    mi, ai = np.nonzero(allowed)
    pairs = []
    for k in np.lexsort((ai, mi, -iou[mi, ai])):
        m, a = int(mi[k]), int(ai[k])
        if m not in taken_m and a not in taken_a:
            taken_m.add(m)
            taken_a.add(a)
            pairs.append((m, a))
    return pairs


def default_tolerance_px(height: int, width: int) -> float:
    """DAVIS: ceil(BOUNDARY_TOLERANCE_FRACTION x image diagonal), pixels."""
    return float(math.ceil(BOUNDARY_TOLERANCE_FRACTION * math.hypot(height, width)))


def pair_masks(auto_rle: RleDict, manual_rle: RleDict) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8],
                                                                   int, int]:
    """(auto, manual) masks (bh, bw) uint8 over the union of both boxes grown by one pixel (clipped to the
    image), and the box's top-left (x0, y0)."""
    h, w = (int(v) for v in manual_rle["size"])
    parts = (decode_box(auto_rle), decode_box(manual_rle))
    boxes = [(x, y, x + m.shape[1], y + m.shape[0]) for m, x, y in parts if m.size]
    if not boxes:
        return np.zeros((0, 0), np.uint8), np.zeros((0, 0), np.uint8), 0, 0
    x0, y0 = max(min(b[0] for b in boxes) - 1, 0), max(min(b[1] for b in boxes) - 1, 0)
    x1, y1 = min(max(b[2] for b in boxes) + 1, w), min(max(b[3] for b in boxes) + 1, h)
    out = np.zeros((2, y1 - y0, x1 - x0), np.uint8)
    for k, (m, x, y) in enumerate(parts):
        out[k, y - y0:y - y0 + m.shape[0], x - x0:x - x0 + m.shape[1]] = m
    return out[0], out[1], x0, y0


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def boundary(mask: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
    """Mask pixels with a 4-neighbour outside the mask; beyond the array counts as inside (no boundary at the
    image edge), so an array cut from an image needs a background margin wherever it is not the edge."""
    return (mask != 0) & (cv2.erode(mask, _CROSS) == 0)


def boundary_f(auto: npt.NDArray[np.uint8], manual: npt.NDArray[np.uint8], tolerance_px: float) -> float:
    """DAVIS boundary F-measure of two masks of one shape (empty boundaries as in DAVIS' f_measure)."""
    b_auto, b_manual = boundary(auto), boundary(manual)
    n_auto, n_manual = int(b_auto.sum()), int(b_manual.sum())
    if n_auto == 0 or n_manual == 0:
        return 1.0 if n_auto == n_manual else 0.0
    p_auto, p_manual = (cv2.findNonZero(b.view(np.uint8)).reshape(-1, 2) for b in (b_auto, b_manual))
    precision = _share_within(p_auto, p_manual, tolerance_px)
    recall = _share_within(p_manual, p_auto, tolerance_px)
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def _share_within(points: npt.NDArray[np.intp], others: npt.NDArray[np.intp], tolerance_px: float) -> float:
    """Share of points (n, 2) pixel coordinates within tolerance_px (Euclidean, inclusive) of any of others.
    A k-d tree over boundary pixels costs O(perimeter log perimeter), not O(box area) like a distance
    transform. Squared lattice distances are integers, so the 1e-6 slack only makes the bound inclusive."""
    distance, _ = cKDTree(others).query(points, distance_upper_bound=tolerance_px + 1e-6)
    return float(np.mean(distance <= tolerance_px + 1e-6))


def _precisions(rows: Sequence[LabelRow]) -> list[float]:
    """The precision of every row that has one (matched to a non-empty automatic label)."""
    return [p for r in rows if (p := r.precision) is not None]


def _measure(auto_rle: RleDict, manual_rle: RleDict, tolerance_px: float
             ) -> tuple[int, float, float, float, int, int]:
    """(|manual|, p_o, IoU, boundary F, |auto|, |auto ∩ manual|) of one pair."""
    auto, manual, _, _ = pair_masks(auto_rle, manual_rle)
    area_m, area_a = int(np.count_nonzero(manual)), int(np.count_nonzero(auto))
    inter = int(np.count_nonzero(auto & manual))
    union = area_a + area_m - inter
    p_o = inter / area_m if area_m else 0.0
    return area_m, p_o, (inter / union if union else 0.0), boundary_f(auto, manual, tolerance_px), area_a, inter


def _evaluate_image(auto: _Image, manual: _Image, cats: tuple[Mapping, Mapping], sources: tuple[str, str],
                    iou_match_min: float, tolerance_px: float | None) -> tuple[list[LabelRow], list[ExtraLabel]]:
    if (auto.height, auto.width) != (manual.height, manual.width):
        raise ValueError(f"image {manual.file_name!r} is {auto.width}x{auto.height} in {sources[0]} but "
                         f"{manual.width}x{manual.height} in {sources[1]}")
    a_labels, m_labels = _labels(auto, cats[0], sources[0]), _labels(manual, cats[1], sources[1])
    tolerance = default_tolerance_px(manual.height, manual.width) if tolerance_px is None else tolerance_px
    shape = (len(m_labels), len(a_labels))
    iou = np.zeros(shape)
    if all(shape):
        iou = np.asarray(mask_utils.iou([m.rle for m in m_labels], [a.rle for a in a_labels],
                                        [0] * len(a_labels)), np.float64).reshape(shape)
    m_guid = np.array([m.guid or "" for m in m_labels], object)[:, None]
    a_guid = np.array([a.guid or "" for a in a_labels], object)[None, :]
    both = (m_guid != "") & (a_guid != "")
    m_cat = np.array([m.category for m in m_labels], object)[:, None]
    a_cat = np.array([a.category for a in a_labels], object)[None, :]
    taken_m: set[int] = set()
    taken_a: set[int] = set()
    by_guid = _greedy(iou, both & (m_guid == a_guid), taken_m, taken_a)
    by_iou = _greedy(iou, ~both & (m_cat == a_cat) & (iou >= iou_match_min) & (iou > 0), taken_m, taken_a)
    partner = {m: (a, "ifc_guid") for m, a in by_guid} | {m: (a, "iou") for m, a in by_iou}
    rows = []
    for i, m in enumerate(m_labels):
        if i in partner:
            a = a_labels[partner[i][0]]
            area, p_o, iou_i, bf, area_a, inter = _measure(a.rle, m.rle, tolerance)
            rows.append(LabelRow(manual.file_name, m.ann_id, a.ann_id, m.category, m.guid or a.guid, area,
                                 p_o, iou_i, bf, partner[i][1], a.category, area_a, inter))
        else:
            area = int(mask_utils.area(m.rle))
            rows.append(LabelRow(manual.file_name, m.ann_id, None, m.category, m.guid, area, 0.0, 0.0, 0.0,
                                 "none"))
    extra = [ExtraLabel(auto.file_name, a.ann_id, a.category, a.guid, int(mask_utils.area(a.rle)))
             for j, a in enumerate(a_labels) if j not in taken_a]
    return rows, extra


def validate_labels(auto: Mapping[str, Any], manual: Mapping[str, Any], iou_match_min: float = 0.1,
                    boundary_tolerance_px: float | None = None, *, min_area_px: int = 0,
                    sources: tuple[str, str] = ("auto", "manual")) -> ValidationResult:
    """Compare automatic with manual COCO labels (see the module docstring for the matching).

    Parameters
    ----------
    auto, manual : COCO instance documents (dicts with images, annotations, categories).
    iou_match_min : least IoU at which two labels without a common GlobalId are paired.
    boundary_tolerance_px : boundary F tolerance [px]; None: ceil(0.008 x image diagonal) per image.
    min_area_px : manual labels smaller than this [px] are left out of the summary (kept in rows).
    sources : how error messages name the two documents (run_validate passes the file paths).

    Raises ValueError (naming the document) for anything that is not COCO, for no image in common and
    for an image whose size differs between the two.
    """
    if not 0 <= iou_match_min <= 1:
        raise ValueError(f"iou_match_min {iou_match_min!r} is not in [0, 1]")
    if boundary_tolerance_px is not None and not boundary_tolerance_px >= 0:
        raise ValueError(f"boundary_tolerance_px {boundary_tolerance_px!r} is not a non-negative number")
    (a_images, a_cats), (m_images, m_cats) = _index(auto, sources[0]), _index(manual, sources[1])
    pairs, only_a, only_m = match_images(list(a_images), list(m_images))
    if not pairs:
        raise ValueError(f"{sources[0]} ({len(a_images)} images) and {sources[1]} ({len(m_images)} images) "
                         "have no image file name in common")
    per_image = [_evaluate_image(a_images[a], m_images[m], (a_cats, m_cats), sources, iou_match_min,
                                 boundary_tolerance_px) for a, m in pairs]
    return ValidationResult(
        rows=tuple(r for rows, _ in per_image for r in rows), extra=tuple(e for _, ex in per_image for e in ex),
        image_pairs=tuple((a_images[a].file_name, m_images[m].file_name) for a, m in pairs),
        images_only_in_auto=tuple(a_images[n].file_name for n in only_a),
        images_only_in_manual=tuple(m_images[n].file_name for n in only_m),
        iou_match_min=float(iou_match_min), boundary_tolerance_px=boundary_tolerance_px,
        min_area_px=int(min_area_px))
