"""The validation's outputs: `bimlabel validate`'s text, and the report folder (json, markdown, histogram,
outlines of the worst labels on their photos as in Braun & Borrmann's Figure 12).

Every file is written under a temporary name and renamed into place (``atomic_files.write_bytes_atomically``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from bimlabel_core.config.site import SPLITS
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.validation.validate import (
    LabelRow,
    ValidationResult,
    check_coco,
    pair_masks,
    segmentation_rle,
    validate_labels,
)

AUTO_BGR = (255, 255, 0)
"""Outline colour of the automatic label: cyan, as in the paper's Figure 12."""
MANUAL_BGR = (0, 140, 255)
"""Outline colour of the manual label: orange, as in the paper's Figure 12."""
THUMB_PX = 384
"""Longest side of a worst-label thumbnail's photo part, pixels."""
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# --- the command ----------------------------------------------------------------------------------

def read_coco_file(path: str | Path) -> dict[str, Any]:
    """The COCO document at path; ValueError naming the file when it is unreadable, not JSON or not COCO."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not JSON (not UTF-8 text)") from exc
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from exc
    check_coco(document, str(path))
    return document


def run_validate(auto_path: str | Path, manual_path: str | Path, as_json: bool, *, iou_match_min: float = 0.1,
                 min_area_px: int = 0) -> tuple[str, int]:
    """`bimlabel validate AUTO MANUAL [--json]`: (text to print, exit code 0).

    With as_json the text is exactly one JSON object (the summary, keys sorted); else a short table.
    Bad input raises ValueError with a one-line message naming the file.
    """
    auto, manual = read_coco_file(auto_path), read_coco_file(manual_path)
    result = validate_labels(auto, manual, iou_match_min, min_area_px=min_area_px,
                             sources=(str(auto_path), str(manual_path)))
    summary = result.summary()
    if as_json:
        return json.dumps(summary, sort_keys=True, allow_nan=False), 0
    return format_summary(summary, str(auto_path), str(manual_path)), 0


def _num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_summary(summary: Mapping[str, Any], auto_name: str = "auto", manual_name: str = "manual") -> str:
    """A few lines for a terminal: images, label counts, p_o / IoU / boundary F, one line per category."""
    s = summary
    tolerance = s["boundary_tolerance_px"]
    lines = [
        f"auto   {auto_name}", f"manual {manual_name}",
        f"images     {s['images_matched']} matched ({s['images_matched_by_basename']} by base name), "
        f"{s['images_only_in_auto']} only in auto, {s['images_only_in_manual']} only in manual",
        f"labels     {s['count']} manual evaluated: {s['matched']} matched ({s['matched_by_ifc_guid']} by "
        f"ifc_guid), {s['missed']} missed; {s['extra']} auto without manual; {s['excluded']} excluded "
        f"(< {max(s['min_area_px'], 1)} px)",
        f"p_o        mean {_num(s['p_o_mean'])}  median {_num(s['p_o_median'])}  p05 {_num(s['p_o_p05'])}  "
        f"min {_num(s['p_o_min'])}  max {_num(s['p_o_max'])}  (matched only: {_num(s['p_o_mean_matched'])})",
        f"IoU        mean {_num(s['iou_mean'])}",
        f"precision  mean {_num(s['precision_mean'])}  pixels {_num(s['pixel_precision'])}  "
        "(|auto ∩ manual| / |auto|: p_o does not see an auto label too big)",
        f"boundary F mean {_num(s['boundary_f_mean'])}  (tolerance "
        + (f"{tolerance:g} px)" if tolerance is not None
           else f"{s['boundary_tolerance_fraction']:g} x image diagonal)"),
    ]
    if s["per_category"]:
        width = max(8, *(len(name) for name in s["per_category"]))
        lines.append(f"{'category':<{width}}  count  matched  p_o_mean  iou_mean  precision  boundary_f")
        for name, c in s["per_category"].items():
            lines.append(f"{name:<{width}}  {c['count']:>5}  {c['matched']:>7}  {_num(c['p_o_mean']):>8}  "
                         f"{_num(c['iou_mean']):>8}  {_num(c['precision_mean']):>9}  "
                         f"{_num(c['boundary_f_mean']):>10}")
    return "\n".join(lines)


# --- the report folder ----------------------------------------------------------------------------

def write_validation_report(result: ValidationResult, folder: str | Path, auto_images_dir: str | Path | None = None,
                            manual_images_dir: str | Path | None = None, worst: int = 12, *,
                            auto: Mapping[str, Any] | None = None,
                            manual: Mapping[str, Any] | None = None) -> list[Path]:
    """Write validation.json, validation.md, p_o_histogram.png and, when a photo folder is given,
    worst/worst_NN.png (the ``worst`` manual labels of lowest p_o with both outlines on the photo).

    Parameters
    ----------
    result : what ``validate_labels`` returned.
    folder : report folder (created).
    auto_images_dir, manual_images_dir : folders holding the photos; a photo is looked for under its
        auto file_name, then its base name, in the first, then likewise under its manual file_name in the
        second. Thumbnails need ``auto`` and ``manual`` too.
    auto, manual : the two COCO documents given to ``validate_labels`` (for the outlines).

    validation.json is the summary (the ``validate --json`` object, same keys at the top level) plus
    ``labels`` (one object per manual label), ``extra_labels`` and ``images`` (the pairing).
    Returns the paths written.
    """
    folder = Path(folder)
    summary = result.summary()
    worst_rows = sorted(result.evaluated(), key=lambda r: (r.p_o, r.iou, r.file_name, r.manual_id))[:worst]
    thumbs: dict[int, str] = {}
    notes: list[str] = []
    written: list[Path] = []
    if auto_images_dir is not None or manual_images_dir is not None:
        if auto is None or manual is None:
            raise ValueError("thumbnails of the worst labels need the auto and manual COCO documents")
        written += _write_thumbnails(result, worst_rows, folder / "worst", auto, manual,
                                     auto_images_dir, manual_images_dir, thumbs, notes)
    document = dict(summary)
    document["labels"] = [dataclasses.asdict(r) for r in result.rows]
    document["extra_labels"] = [dataclasses.asdict(e) for e in result.extra]
    document["images"] = {"pairs": [list(p) for p in result.image_pairs],
                          "only_in_auto": list(result.images_only_in_auto),
                          "only_in_manual": list(result.images_only_in_manual)}
    text = json.dumps(document, sort_keys=True, indent=1, ensure_ascii=False, allow_nan=False) + "\n"
    written.append(write_bytes_atomically(folder / "validation.json", text.encode("utf-8")))
    histogram = p_o_histogram([r.p_o for r in result.evaluated()])
    written.append(write_bytes_atomically(folder / "p_o_histogram.png", _png(histogram)))
    markdown = _markdown(summary, worst_rows, thumbs, notes)
    written.append(write_bytes_atomically(folder / "validation.md", markdown.encode("utf-8")))
    return written


def _png(image: npt.NDArray[np.uint8]) -> bytes:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} image as PNG")
    return data.tobytes()


def p_o_histogram(p_o: list[float], bins: int = 20, size: tuple[int, int] = (400, 640)) -> npt.NDArray[np.uint8]:
    """A bar chart (h, w, 3) uint8 BGR of p_o over [0, 1] in ``bins`` bins (the last one closed)."""
    h, w = size
    image = np.full((h, w, 3), 255, np.uint8)
    counts, _ = np.histogram(np.asarray(p_o, np.float64), bins=bins, range=(0.0, 1.0))
    left, right, top, bottom = 60, w - 20, 40, h - 45
    top_count = max(int(counts.max(initial=0)), 1)
    for k, n in enumerate(counts):
        x0 = left + (right - left) * k // bins
        x1 = left + (right - left) * (k + 1) // bins - 2
        y0 = bottom - int(round((bottom - top) * n / top_count))
        if n:
            cv2.rectangle(image, (x0, y0), (x1, bottom), (180, 120, 60), thickness=-1)
    cv2.line(image, (left, bottom), (right, bottom), (0, 0, 0), 1)
    cv2.line(image, (left, bottom), (left, top), (0, 0, 0), 1)
    for t in (0.0, 0.25, 0.5, 0.75, 1.0):
        x = left + int(round((right - left) * t))
        cv2.line(image, (x, bottom), (x, bottom + 5), (0, 0, 0), 1)
        cv2.putText(image, f"{t:g}", (x - 12, bottom + 22), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, str(top_count), (8, top + 5), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, "0", (40, bottom + 5), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    mean = f", mean {np.mean(p_o):.3f}" if len(p_o) else ""
    cv2.putText(image, f"p_o = |auto & manual| / |manual| of {len(p_o)} manual labels{mean}", (left, 25),
                _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, "p_o", (right - 30, h - 8), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def _find_photo(names: list[tuple[Path | None, str]]) -> Path | None:
    for folder, name in names:
        if folder is None:
            continue
        in_dataset = [folder / "images" / split / name for split in SPLITS]  # a bimlabel dataset folder
        for candidate in (folder / name, folder / Path(name.replace("\\", "/")).name, *in_dataset):
            if candidate.is_file():
                return candidate
    return None


def _write_thumbnails(result: ValidationResult, rows: list[LabelRow], folder: Path, auto: Mapping[str, Any],
                      manual: Mapping[str, Any], auto_dir: str | Path | None, manual_dir: str | Path | None,
                      thumbs: dict[int, str], notes: list[str]) -> list[Path]:
    auto_name = {m: a for a, m in result.image_pairs}
    auto_anns = {a["id"]: a for a in auto["annotations"]}
    manual_anns = {a["id"]: a for a in manual["annotations"]}
    sizes = {img["file_name"]: (img["height"], img["width"]) for img in manual["images"]}
    written, photo_path, photo = [], None, None
    for k, row in enumerate(rows, start=1):
        path = _find_photo([(Path(auto_dir) if auto_dir else None, auto_name[row.file_name]),
                            (Path(manual_dir) if manual_dir else None, row.file_name)])
        if path is None:
            notes.append(f"worst label {k} (manual id {row.manual_id}): photo {row.file_name!r} not found")
            continue
        if path != photo_path:
            photo_path, photo = path, cv2.imread(str(path), cv2.IMREAD_COLOR)
        h, w = sizes[row.file_name]
        if photo is None or photo.shape[:2] != (h, w):
            notes.append(f"worst label {k} (manual id {row.manual_id}): {path} is unreadable or not {w}x{h}")
            continue
        where = f"image {row.file_name!r}"
        manual_rle = segmentation_rle(manual_anns[row.manual_id]["segmentation"], h, w, where)
        auto_seg = auto_anns[row.auto_id]["segmentation"] if row.auto_id is not None else []
        a_mask, m_mask, x0, y0 = pair_masks(segmentation_rle(auto_seg, h, w, where), manual_rle)
        thumb = outline_thumbnail(photo, a_mask, m_mask, x0, y0, row)
        name = f"worst_{k:02d}.png"
        written.append(write_bytes_atomically(folder / name, _png(thumb)))
        thumbs[k] = f"worst/{name}"
    keep = {p.name for p in written}
    for stale in folder.glob("worst_*.png") if folder.is_dir() else ():
        if stale.name not in keep:
            stale.unlink()
    return written


def outline_thumbnail(photo: npt.NDArray[np.uint8], auto_mask: npt.NDArray[np.uint8],
                      manual_mask: npt.NDArray[np.uint8], x0: int, y0: int, row: LabelRow) -> npt.NDArray[np.uint8]:
    """The photo around one label, auto outline cyan, manual orange, under a legend band.

    auto_mask, manual_mask : (bh, bw) uint8 masks whose top-left pixel is photo pixel (x0, y0).
    """
    bh, bw = manual_mask.shape
    margin = max(16, (bw + bh) // 8)
    h, w = photo.shape[:2]
    cx0, cy0 = max(x0 - margin, 0), max(y0 - margin, 0)
    cx1, cy1 = min(x0 + bw + margin, w), min(y0 + bh + margin, h)
    crop = photo[cy0:cy1, cx0:cx1]
    scale = min(THUMB_PX / max(crop.shape[:2]), 4.0)
    view = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    for mask, colour in ((auto_mask, AUTO_BGR), (manual_mask, MANUAL_BGR)):
        contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
        shifted = [np.round((c.astype(np.float64) + (x0 - cx0 + 0.5, y0 - cy0 + 0.5)) * scale - 0.5)
                   .astype(np.int32) for c in contours]
        cv2.polylines(view, shifted, isClosed=True, color=colour, thickness=2, lineType=cv2.LINE_AA)
    band = np.full((44, max(view.shape[1], 360), 3), 32, np.uint8)
    cv2.putText(band, "auto", (6, 17), _FONT, 0.5, AUTO_BGR, 1, cv2.LINE_AA)
    cv2.putText(band, "manual" if row.auto_id is not None else "manual (no auto label)", (56, 17), _FONT, 0.5,
                MANUAL_BGR, 1, cv2.LINE_AA)
    cv2.putText(band, f"p_o {row.p_o:.3f}  IoU {row.iou:.3f}  F {row.boundary_f:.3f}  {row.category}",
                (6, 37), _FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    out = np.full((band.shape[0] + view.shape[0], band.shape[1], 3), 255, np.uint8)
    out[:band.shape[0]] = band
    out[band.shape[0]:, :view.shape[1]] = view
    return out


def _cell(value: Any) -> str:
    text = "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))
    return text.replace("|", "\\|")


def _markdown(summary: Mapping[str, Any], worst: list[LabelRow], thumbs: Mapping[int, str],
              notes: list[str]) -> str:
    lines = ["# Validation: automatic against manual labels", "",
             "p_o = |auto ∩ manual| / |manual| per manual label (Braun & Borrmann, eq. 8-9); a missed manual "
             "label counts with p_o = 0.", "", "| statistic | value |", "|---|---|"]
    lines += [f"| {key} | {_cell(value)} |" for key, value in sorted(summary.items()) if key != "per_category"]
    lines += ["", "## Per category", "",
              "| category | count | matched | p_o mean | IoU mean | precision mean | boundary F mean |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {_cell(name)} | {c['count']} | {c['matched']} | {_cell(c['p_o_mean'])} | {_cell(c['iou_mean'])} "
              f"| {_cell(c['precision_mean'])} | {_cell(c['boundary_f_mean'])} |"
              for name, c in summary["per_category"].items()]
    lines += ["", "![p_o histogram](p_o_histogram.png)", "", f"## The {len(worst)} labels of lowest p_o", "",
              "| # | image | manual id | auto id | category | ifc_guid | area px | p_o | IoU | boundary F | outline |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, r in enumerate(worst, start=1):
        thumb = f"![{k}]({thumbs[k]})" if k in thumbs else "-"
        lines.append(f"| {k} | {_cell(r.file_name)} | {r.manual_id} | {_cell(r.auto_id)} | {_cell(r.category)} | "
                     f"{_cell(r.ifc_guid)} | {r.area_px} | {_cell(r.p_o)} | {_cell(r.iou)} | "
                     f"{_cell(r.boundary_f)} | {thumb} |")
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"
