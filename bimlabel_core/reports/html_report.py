"""OUT/<site>/report/index.html: the run on one self-contained page.

Label counts per category and split, the validation's p_o and IoU histograms (when report/validation.json
is there), the built elements per observation, and a gallery of the overlays with each photo's labels.
Inline CSS and SVG, no scripts, no external URLs; images are the output folder's own files, named by
paths relative to report/ (nothing is copied). The same output folder gives the same bytes.

Cheap on a large dataset: the COCO files are streamed once (coco_stream), keeping only the records of
the photos shown in the gallery (at most `per_observation` overlays per observation).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import Any
from urllib.parse import quote

from bimlabel_core.config.site import SPLITS
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.files.parquet_tables import read_parquet
from bimlabel_core.reports.coco_stream import iter_coco_records
from bimlabel_core.reports.svg_charts import Series, bar_chart_svg, histogram_svg
from bimlabel_core.reports.visibility_report import (
    COLOURS_BGR,
    NO_DETECTION_DATA,
    NO_DETECTION_VERDICTS,
    VERDICT_LABELS,
    VERDICTS,
)

REPORT_FILE = "index.html"
GALLERY_PER_OBSERVATION = 8
"""Overlays shown per observation (the dataset keeps dataset.splits.OVERLAYS_PER_OBSERVATION)."""
THUMBNAIL_WIDTH_PX = 320
CAPTION_LABELS = 40
"""Labels listed under a thumbnail; more are counted."""
SPLIT_COLOURS = {"train": "#1f77b4", "val": "#ff7f0e", "test": "#2ca02c"}
_STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1400px; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #ccc; padding: 2px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
.charts { display: flex; flex-wrap: wrap; gap: 1em; align-items: flex-start; }
.gallery { display: flex; flex-wrap: wrap; gap: 1em; align-items: flex-start; }
figure { margin: 0; width: 320px; }
figure img { display: block; max-width: 100%; height: auto; border: 1px solid #ccc; }
figcaption { font-size: 12px; }
figcaption table { font-size: 11px; width: 100%; }
figcaption td { text-align: left; }
.note { color: #a33; }
code { font-size: 11px; }
"""


@dataclass
class GalleryPhoto:
    """One overlay and, when the COCO files have its photo, the photo's record and labels."""

    date: str
    overlay: str
    """Path of the overlay below dataset/overlays/<date>/ (<photo name>.jpg)."""
    split: str = ""
    image: Mapping[str, Any] | None = None
    labels: list[tuple[int, str, float]] = field(default_factory=list)
    """(category id, GlobalId, visib_fract) per annotation, in annotation id order."""

    @property
    def file_name(self) -> str:
        """The COCO file_name of the photo: <date>/<photo name>."""
        return f"{self.date}/{self.overlay[:-len('.jpg')]}"


INPUTS_FILE = "report-page-inputs.json"
"""In OUT/<site>/cache: the fingerprint of the files the page in place was made from."""


def write_html_report(site_out: str | os.PathLike, per_observation: int = GALLERY_PER_OBSERVATION) -> Path:
    """Write OUT/<site>/report/index.html (atomically) from what the output folder holds; returns its path.
    A page made from the same files (names, sizes, modification times) is kept: a rerun with nothing
    changed does not stream the COCO files again."""
    site_out = Path(site_out)
    path = site_out / "report" / REPORT_FILE
    inputs_file = site_out / "cache" / INPUTS_FILE
    inputs = _inputs_fingerprint(site_out, per_observation)
    try:
        if path.is_file() and json.loads(inputs_file.read_text(encoding="utf-8")) == inputs:
            return path
    except (OSError, ValueError):
        pass
    inputs_file.unlink(missing_ok=True)
    write_bytes_atomically(path, html_report(site_out, per_observation).encode("utf-8"))
    write_bytes_atomically(inputs_file, json.dumps(inputs).encode("utf-8"))
    return path


def _inputs_fingerprint(site_out: Path, per_observation: int) -> list:
    """What the page reads: the report and dataset files (name, size, modification time) and the overlays."""
    files = [site_out / "report" / name for name in ("run.json", "validation.json", "validation.md", "run.md",
                                                        "clashes.md")]
    files += [site_out / "dataset" / name for name in ("summary.json", "summary.md")]
    files += sorted((site_out / "dataset" / "annotations").glob("*.json"))
    files += sorted((site_out / "report" / "visibility").glob("*"))
    stamps = []
    for file in files:
        try:
            stat = file.stat()
            stamps.append([str(file.relative_to(site_out)), stat.st_size, stat.st_mtime_ns])
        except OSError:
            stamps.append([str(file.relative_to(site_out)), None, None])
    photos = gallery_photos(site_out / "dataset", per_observation)
    return [REPORT_LAYOUT, per_observation, stamps, [[p.date, p.overlay] for p in photos]]


REPORT_LAYOUT = 2
"""The page's drawing; a new one rewrites pages of unchanged inputs."""


def html_report(site_out: Path, per_observation: int = GALLERY_PER_OBSERVATION) -> str:
    """The page's text (see the module's docstring)."""
    run = _read_json(site_out / "report" / "run.json") or {}
    site = str(run.get("site") or site_out.name)
    summary = _read_json(site_out / "dataset" / "summary.json")
    validation = _read_json(site_out / "report" / "validation.json")
    photos = gallery_photos(site_out / "dataset", per_observation)
    categories = read_gallery_labels(site_out / "dataset", photos)
    body = [f"<h1>bimlabel: site {escape(site)}</h1>", _navigation(validation is not None),
            *_run_section(site_out, run), *_labels_section(summary), *_validation_section(validation),
            *_visibility_section(site_out), *_gallery_section(site_out, photos, categories)]
    return "\n".join(["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
                      f"<title>bimlabel report: {escape(site)}</title>", f"<style>{_STYLE}</style>", "</head>",
                      "<body>", *body, "</body>", "</html>"]) + "\n"


def _read_json(path: Path) -> Any:
    """The document at path, or None when there is no such file."""
    if not path.is_file():
        return None
    return json.loads(path.read_text(encoding="utf-8"))


def _url(*parts: str) -> str:
    """A relative URL (from report/) of the path parts, each percent-encoded, escaped for an attribute."""
    return escape("/".join(quote(p, safe="/") for p in parts))


def _link_if_there(site_out: Path, relative: str, text: str) -> str:
    """A link from report/ to site_out/relative (a posix path) when that file exists, else ""."""
    if not (site_out / relative).is_file():
        return ""
    inside = relative.startswith("report/")
    return f'<a href="{_url(relative[len("report/"):]) if inside else _url("..", relative)}">{escape(text)}</a>'


def _navigation(with_validation: bool) -> str:
    sections = [("run", "Run"), ("labels", "Labels"), ("validation", "Validation"), ("visibility", "Visibility"),
                ("gallery", "Gallery")]
    return "<nav>" + " | ".join(f'<a href="#{key}">{name}</a>' for key, name in sections
                                if key != "validation" or with_validation) + "</nav>"


def _table(header: Sequence[str], rows: Iterator[Sequence[Any]] | Sequence[Sequence[Any]]) -> str:
    """A table of escaped cells (numbers as they are)."""
    head = "".join(f"<th>{escape(str(h))}</th>" for h in header)
    body = ["<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in row) + "</tr>" for row in rows]
    return "\n".join([f"<table><tr>{head}</tr>", *body, "</table>"])


# --- sections ---------------------------------------------------------------------------------------------

def _run_section(site_out: Path, run: Mapping[str, Any]) -> list[str]:
    files = [("report/run.md", "run.md"), ("report/run.json", "run.json"), ("dataset/summary.md", "summary.md"),
             ("report/visibility/visibility_summary.md", "visibility_summary.md"),
             ("report/validation.md", "validation.md"), ("report/clashes.md", "clashes.md")]
    links = [link for relative, text in files if (link := _link_if_there(site_out, relative, text))]
    rows = [(o.get("date", ""), o.get("photos", 0), o.get("labelled_photos", 0), o.get("labels", 0),
             len(o.get("failed", [])), len(o.get("skipped", []))) for o in run.get("observations", [])]
    out = ['<h2 id="run">Run</h2>', "<p>Files: " + " · ".join(links) + "</p>"]
    if rows:
        out.append(_table(["observation", "photos", "labelled photos", "labels", "failed", "skipped (no pose)"],
                          rows))
    return out


def _labels_section(summary: Mapping[str, Any] | None) -> list[str]:
    out = ['<h2 id="labels">Labels per category and split</h2>']
    if not summary:
        return out + ["<p>No dataset summary (dataset/summary.json).</p>"]
    splits = [s for s in SPLITS if s in summary.get("splits", {})]
    categories = summary.get("categories", {})
    names = sorted(categories, key=lambda n: (categories[n].get("id", 0), n))
    series = [Series(split, SPLIT_COLOURS.get(split, "#777"), [categories[n]["labels"].get(split, 0) for n in names])
              for split in splits]
    out.append(bar_chart_svg("labels-chart", "Labels per category and split", "category", "labels", names,
                             series, bar_px=14))
    out.append(_table(["category", "id", *splits, "total"],
                      [(n, categories[n].get("id", ""), *(categories[n]["labels"].get(s, 0) for s in splits),
                        sum(categories[n]["labels"].values())) for n in names]))
    out.append(_table(["split", "images", "images with labels", "labels"],
                      [(s, summary["splits"][s].get("images", 0), summary["splits"][s].get("images_with_labels", 0),
                        summary["splits"][s].get("labels", 0)) for s in splits]))
    return out


def _validation_section(validation: Mapping[str, Any] | None) -> list[str]:
    if validation is None:
        return []
    floor = max(int(validation.get("min_area_px") or 0), 1)  # the rows the statistics are over
    rows = [r for r in validation.get("labels", []) if r.get("area_px", 0) >= floor]
    out = ['<h2 id="validation">Validation against manual labels</h2>',
           "<p>p_o = |auto ∩ manual| / |manual| per manual label; a missed manual label counts 0.</p>"]
    stats = [(key, _number(validation.get(key))) for key in
             ("count", "matched", "missed", "extra", "p_o_mean", "p_o_median", "p_o_p05", "p_o_min", "iou_mean",
              "precision_mean", "pixel_precision", "boundary_f_mean") if key in validation]
    out.append(_table(["statistic", "value"], stats))
    if rows:
        out.append('<div class="charts">')
        for key, name in (("p_o", "p_o"), ("iou", "IoU")):
            values = [float(r.get(key, 0.0)) for r in rows]
            out.append(histogram_svg(f"{key}-histogram", f"{name} of {len(values)} manual labels", name,
                                     "manual labels", values))
        precision = [r.get("intersection_px", 0) / r["auto_area_px"] for r in rows if r.get("auto_area_px")]
        if precision:  # |auto ∩ manual| / |auto| of the matched labels (validation files before it: none)
            out.append(histogram_svg("precision-histogram", f"precision of {len(precision)} matched labels",
                                     "precision", "matched labels", precision))
        out.append("</div>")
    per_category = validation.get("per_category", {})
    if per_category:
        out.append(_table(["category", "count", "matched", "p_o mean", "IoU mean", "precision mean",
                           "boundary F mean"],
                          [(name, c.get("count", 0), c.get("matched", 0), _number(c.get("p_o_mean")),
                            _number(c.get("iou_mean")), _number(c.get("precision_mean")),
                            _number(c.get("boundary_f_mean")))
                           for name, c in sorted(per_category.items())]))
    return out


def _number(value: Any) -> str:
    if value is None:
        return "–"
    return f"{value:.4f}" if isinstance(value, float) else str(value)


def _visibility_section(site_out: Path) -> list[str]:
    out = ['<h2 id="visibility">Built elements per observation: visible and detected</h2>']
    observations = read_visibility_counts(site_out / "report" / "visibility" / "visibility_summary.parquet")
    if not observations:
        return out + ["<p>No visibility report (report/visibility/).</p>"]
    out.append('<div class="charts">')
    for observation, detection_data, counts in observations:
        verdicts = VERDICTS if detection_data else NO_DETECTION_VERDICTS
        series = [Series(VERDICT_LABELS[v], _hex(COLOURS_BGR[v]), [counts.get(v, 0)]) for v in verdicts]
        title = f"Built elements, {observation}" + ("" if detection_data else f" ({NO_DETECTION_DATA})")
        out.append(bar_chart_svg(f"visibility-{observation}", title, "observation", "built elements", [observation],
                                 series, notes=[] if detection_data else [NO_DETECTION_DATA], bar_px=40,
                                 height_px=200))
    out.append("</div>")
    rows = []
    for observation, detection_data, counts in observations:
        detail = " ".join(_link_if_there(site_out, f"report/visibility/visibility_{observation}.{ext}", ext)
                          for ext in ("md", "csv", "png"))
        if detection_data:
            verdicts = ", ".join(f"{VERDICT_LABELS[v]} {counts.get(v, 0)}" for v in VERDICTS)
        else:
            verdicts = f"{NO_DETECTION_DATA}: " + ", ".join(f"{VERDICT_LABELS[v]} {counts.get(v, 0)}"
                                                              for v in NO_DETECTION_VERDICTS)
        rows.append(f"<tr><td>{escape(observation)}</td><td>{sum(counts.values())}</td><td>{escape(verdicts)}</td>"
                    f"<td>{detail}</td></tr>")
    out += ["<table><tr><th>observation</th><th>built</th><th>elements</th><th>details</th></tr>", *rows,
            "</table>"]
    return out


def read_visibility_counts(path: Path) -> list[tuple[str, bool, dict[str, int]]]:
    """(observation, has detection data, verdict -> built elements) per observation of a visibility summary
    table, sorted by observation; [] without the file. A table written before `detection_data` had detection
    data."""
    if not path.is_file():
        return []
    table = read_parquet(path)  # small: a row per built element and observation; no pyarrow.dataset
    names = table.column_names
    observations, verdicts = table.column("observation").to_pylist(), table.column("verdict").to_pylist()
    data = (table.column("detection_data").to_pylist() if "detection_data" in names
            else [v in VERDICTS for v in verdicts])  # a table from before the column: detection data
    detection: dict[str, bool] = {}
    counts: dict[str, dict[str, int]] = {}
    for (observation, verdict, has_data), count in Counter(zip(observations, verdicts, data, strict=True)).items():
        detection[observation] = detection.get(observation, True) and bool(has_data)
        counts.setdefault(observation, {})[verdict] = count
    return [(observation, detection[observation], counts[observation]) for observation in sorted(counts)]


def _hex(bgr: tuple[int, int, int]) -> str:
    return "#{2:02x}{1:02x}{0:02x}".format(*bgr)


# --- the gallery ------------------------------------------------------------------------------------------

def gallery_photos(dataset: Path, per_observation: int = GALLERY_PER_OBSERVATION) -> list[GalleryPhoto]:
    """The first `per_observation` overlays (by name) of each observation under dataset/overlays/<date>/."""
    root = dataset / "overlays"
    photos = []
    for date in sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        names = sorted(p.relative_to(root / date).as_posix() for p in (root / date).rglob("*.jpg") if p.is_file())
        photos += [GalleryPhoto(date, name) for name in names[:per_observation]]
    return photos


def read_gallery_labels(dataset: Path, photos: Sequence[GalleryPhoto]) -> dict[int, str]:
    """Fill in each photo's split, image record and labels from the COCO files (each streamed once,
    keeping only these photos' records); returns category id -> name."""
    by_name = {p.file_name: p for p in photos}
    categories: dict[int, str] = {}
    for split in SPLITS:
        path = dataset / "annotations" / f"instances_{split}.json"
        if not path.is_file():
            continue
        by_id: dict[int, GalleryPhoto] = {}
        for key, record in iter_coco_records(path, lambda image: image.get("file_name") in by_name):
            if key == "images":
                photo = by_name[record["file_name"]]
                photo.split, photo.image = split, record
                by_id[record["id"]] = photo
            elif key == "annotations":
                attributes = record.get("attributes") or {}
                guid = record.get("ifc_guid", attributes.get("ifc_guid", ""))
                visib = record.get("visib_fract", attributes.get("visib_fract", float("nan")))
                by_id[record["image_id"]].labels.append((record["category_id"], str(guid), float(visib)))
            elif key == "categories":
                categories.update({c["id"]: c["name"] for c in record})
    return categories


def _gallery_section(site_out: Path, photos: Sequence[GalleryPhoto], categories: Mapping[int, str]) -> list[str]:
    out = ['<h2 id="gallery">Gallery: overlays and their labels</h2>']
    if not photos:
        return out + ["<p>No overlays (dataset/overlays/).</p>"]
    for date in sorted({p.date for p in photos}):
        shown = [p for p in photos if p.date == date]
        out += [f"<h3>{escape(date)}</h3>", '<div class="gallery">']
        out += [_figure(site_out, photo, categories) for photo in shown]
        out.append("</div>")
    return out


def _figure(site_out: Path, photo: GalleryPhoto, categories: Mapping[int, str]) -> str:
    """A thumbnail linking to the full-size overlay, and a caption with the photo's labels."""
    overlay = _url("..", "dataset", "overlays", photo.date, photo.overlay)
    size = ""
    if photo.image and photo.image.get("width") and photo.image.get("height"):
        height = round(THUMBNAIL_WIDTH_PX * photo.image["height"] / photo.image["width"])
        size = f' height="{height}"'
    name = photo.overlay[:-len(".jpg")]
    caption = [f"<b>{escape(name)}</b>"]
    if photo.image is None:
        caption.append('<br><span class="note">not in the dataset\'s COCO files</span>')
    else:
        count = len(photo.labels)
        caption.append(f" ({escape(photo.split)}, {count} label{'' if count == 1 else 's'})")
        image_path = f"dataset/images/{photo.split}/{photo.file_name}"
        if os.path.lexists(site_out / image_path):
            caption.append(f' · <a href="{_url("..", image_path)}">photo</a>')
        rows = [(categories.get(c, str(c)), guid, f"{visib:.3f}") for c, guid, visib in photo.labels]
        if rows:
            body = "".join(f"<tr><td>{escape(c)}</td><td><code>{escape(g)}</code></td><td>{v}</td></tr>"
                           for c, g, v in rows[:CAPTION_LABELS])
            more = (f'<tr><td colspan="3">… and {len(rows) - CAPTION_LABELS} more labels</td></tr>'
                    if len(rows) > CAPTION_LABELS else "")
            caption.append("<table><tr><th>category</th><th>GlobalId</th><th>visib_fract</th></tr>"
                           f"{body}{more}</table>")
    return (f'<figure><a href="{overlay}"><img loading="lazy" width="{THUMBNAIL_WIDTH_PX}"{size} src="{overlay}" '
            f'alt="{escape(f"overlay of {photo.file_name}")}"></a><figcaption>{"".join(caption)}</figcaption>'
            "</figure>")
