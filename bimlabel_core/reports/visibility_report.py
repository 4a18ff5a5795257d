"""Per observation: which built elements the photos show, and whether the as-built check found them.

For every built element (it exists at the observation: it occludes) the report counts the photos in
which it is visible and its largest visible area, and sorts it into one of three verdicts, as in
Figure 9 of Braun & Borrmann's labelling paper:
`detected` (the as-built check confirmed it), `explained` (built, not detected, and visible in no
photo: nothing could have detected it) and `suspicious` (built and visible, yet not detected).
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from bimlabel_core.files.atomic_files import write_bytes_atomically, write_file_atomically

VERDICTS = ("detected", "explained", "suspicious")
COLOURS_BGR = {"detected": (80, 160, 40), "explained": (160, 160, 160), "suspicious": (40, 40, 210)}

REPORT_SCHEMA = pa.schema([
    ("element", pa.int32()),
    ("global_id", pa.string()),
    ("ifc_class", pa.string()),
    ("category", pa.string()),
    ("photos_visible", pa.int32()),
    ("max_visible_px", pa.int64()),
    ("total_visible_px", pa.int64()),
    ("detected", pa.bool_()),
    ("verdict", pa.string()),
])
"""One row per built element, in element order; `element` is the index into the element table."""


@dataclass(frozen=True, eq=False)
class VisibilityReport:
    """The rows of one observation and their counts per verdict."""

    observation: str
    """The observation's name, normally its date (YYYY-MM-DD)."""
    table: pa.Table
    """REPORT_SCHEMA rows."""
    counts: Mapping[str, int] = field(default_factory=dict)
    """verdict -> elements, every verdict present, plus `built` (all rows) and `photos`."""


def visibility_report(observation: str, global_ids: Sequence[str], built: npt.ArrayLike,
                      detected: npt.ArrayLike, visible_px: Mapping[str, Mapping[int | str, int]],
                      ifc_classes: Sequence[str] | None = None, categories: Sequence[str] | None = None,
                      min_visible_px: int = 1) -> VisibilityReport:
    """Build the report of one observation.

    Parameters
    ----------
    global_ids : (n,) str
        The element table's GlobalIds.
    built, detected : (n,) bool
        Exists at the observation (ElementStates.exists); confirmed by the as-built check.
    visible_px : image name -> {element index (or GlobalId) -> visible pixels}
        What the renderer counted per photo (Rendering.visible_px).
    min_visible_px : int
        An element counts as visible in a photo from this many pixels on.
    """
    n = len(global_ids)
    built, detected = np.asarray(built, bool), np.asarray(detected, bool)
    if built.shape != (n,) or detected.shape != (n,):
        raise ValueError(f"built and detected must have one entry per element ({n}), "
                         f"got {built.shape} and {detected.shape}")
    index = {g: i for i, g in enumerate(global_ids)}
    photos = np.zeros(n, np.int32)
    largest = np.zeros(n, np.int64)
    total = np.zeros(n, np.int64)
    for image in sorted(visible_px):
        for key, px in visible_px[image].items():
            i = index.get(key) if isinstance(key, str) else int(key)
            if i is None or not 0 <= i < n:
                raise ValueError(f"image {image!r}: element {key!r} is not in the element table")
            if px >= min_visible_px:
                photos[i] += 1
                largest[i] = max(largest[i], int(px))
                total[i] += int(px)
    rows = np.flatnonzero(built)
    verdict = np.where(detected[rows], "detected", np.where(photos[rows] > 0, "suspicious", "explained"))
    pick = lambda values: [values[i] for i in rows] if values is not None else [""] * len(rows)  # noqa: E731
    table = pa.Table.from_arrays([
        pa.array(rows, pa.int32()), pa.array([global_ids[i] for i in rows], pa.string()),
        pa.array(pick(ifc_classes), pa.string()), pa.array(pick(categories), pa.string()),
        pa.array(photos[rows]), pa.array(largest[rows]), pa.array(total[rows]),
        pa.array(detected[rows]), pa.array(verdict.tolist(), pa.string()),
    ], schema=REPORT_SCHEMA)
    counts = {v: int(np.sum(verdict == v)) for v in VERDICTS}
    counts.update(built=len(rows), photos=len(visible_px))
    return VisibilityReport(str(observation), table, counts)


def bar_chart(reports: Sequence[VisibilityReport], bar_px: int = 36, height_px: int = 360) -> np.ndarray:
    """(h, w, 3) uint8 BGR image: per observation one bar per verdict, with its count on top."""
    import cv2

    if not reports:
        raise ValueError("a bar chart needs at least one report")
    left, bottom, top, gap = 60, 70, 40, bar_px
    group = len(VERDICTS) * bar_px + gap
    width = left + len(reports) * group + 20
    image = np.full((height_px, max(width, 420), 3), 255, np.uint8)
    peak = max(1, max(r.counts.get(v, 0) for r in reports for v in VERDICTS))
    plot_h = height_px - bottom - top
    base = height_px - bottom
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.line(image, (left - 5, base), (image.shape[1] - 10, base), (0, 0, 0), 1)
    cv2.line(image, (left - 5, base), (left - 5, top - 10), (0, 0, 0), 1)
    cv2.putText(image, str(peak), (5, top + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, "0", (5, base + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for g, report in enumerate(reports):
        x0 = left + g * group
        for k, verdict in enumerate(VERDICTS):
            count = report.counts.get(verdict, 0)
            h = int(round(plot_h * count / peak))
            x = x0 + k * bar_px
            cv2.rectangle(image, (x + 2, base - h), (x + bar_px - 3, base), COLOURS_BGR[verdict], -1)
            cv2.putText(image, str(count), (x + 3, base - h - 5), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(image, report.observation[:12], (x0, base + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, verdict in enumerate(VERDICTS):
        x = left + k * 130
        cv2.rectangle(image, (x, height_px - 30), (x + 14, height_px - 16), COLOURS_BGR[verdict], -1)
        cv2.putText(image, verdict, (x + 20, height_px - 18), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def report_markdown(reports: Sequence[VisibilityReport], top: int = 20) -> str:
    """A markdown summary: counts per observation, then the most visible suspicious elements."""
    lines = ["# Built elements: visible and detected", "",
             "| observation | photos | built | detected | built, not visible, not detected (explained) "
             "| built, visible, not detected (suspicious) |", "|---|---|---|---|---|---|"]
    for r in reports:
        c = r.counts
        lines.append(f"| {r.observation} | {c['photos']} | {c['built']} | {c['detected']} | {c['explained']} "
                     f"| {c['suspicious']} |")
    for r in reports:
        rows = [row for row in r.table.to_pylist() if row["verdict"] == "suspicious"]
        if not rows:
            continue
        rows.sort(key=lambda row: (-row["max_visible_px"], row["global_id"]))
        lines += ["", f"## {r.observation}: suspicious elements (largest visible area first)", "",
                  "| GlobalId | IFC class | category | photos | largest visible px |",
                  "|---|---|---|---|---|"]
        lines += [f"| {x['global_id']} | {x['ifc_class']} | {x['category']} | {x['photos_visible']} "
                  f"| {x['max_visible_px']} |" for x in rows[:top]]
        if len(rows) > top:
            lines.append(f"| ... {len(rows) - top} more | | | | |")
    return "\n".join(lines) + "\n"


def write_visibility_report(report: VisibilityReport, folder: str | os.PathLike,
                            stem: str | None = None) -> dict[str, Path]:
    """Write `<stem>.parquet`, `.csv`, `.md` and `.png` (stem: `visibility_<observation>`), atomically."""
    return _write_all([report], Path(folder), stem or f"visibility_{report.observation}", table=report.table)


def write_visibility_summary(reports: Sequence[VisibilityReport], folder: str | os.PathLike,
                             stem: str = "visibility_summary") -> dict[str, Path]:
    """Every observation in one markdown file, one chart and one table (with an `observation` column)."""
    tables = [r.table.add_column(0, "observation", pa.array([r.observation] * r.table.num_rows, pa.string()))
              for r in reports]
    empty = REPORT_SCHEMA.insert(0, pa.field("observation", pa.string())).empty_table()
    table = pa.concat_tables(tables) if tables else empty
    return _write_all(list(reports), Path(folder), stem, table=table)


def _write_all(reports: list[VisibilityReport], folder: Path, stem: str, table: pa.Table) -> dict[str, Path]:
    import pyarrow.parquet as pq

    def csv_bytes() -> bytes:
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(table.column_names)
        writer.writerows(zip(*(table.column(c).to_pylist() for c in table.column_names), strict=True))
        return text.getvalue().encode()

    def png_bytes() -> bytes:
        import cv2

        ok, buffer = cv2.imencode(".png", bar_chart(reports))
        if not ok:
            raise ValueError("cv2 could not encode the bar chart")
        return buffer.tobytes()

    folder.mkdir(parents=True, exist_ok=True)
    paths = {ext: folder / f"{stem}.{ext}" for ext in ("parquet", "csv", "md", "png")}
    markdown = report_markdown(reports)
    # The markdown holds every count and name the chart draws: the same markdown, the same chart (and a
    # rerun need not load OpenCV).
    chart_current = paths["png"].is_file() and paths["md"].is_file() and \
        paths["md"].read_text(encoding="utf-8") == markdown
    write_file_atomically(paths["parquet"], lambda p: pq.write_table(table, p))
    write_bytes_atomically(paths["csv"], csv_bytes())
    write_bytes_atomically(paths["md"], markdown.encode("utf-8"))
    if not chart_current:
        write_bytes_atomically(paths["png"], png_bytes())
    return paths


def observation_visibility(observation: str, global_ids: Sequence[str], ifc_classes: Sequence[str],
                           categories: Sequence[str], states: pa.Table, batch_folders: Sequence[str | os.PathLike]
                           ) -> VisibilityReport:
    """The report of one labelled observation, from its element states (exists, reason) and the
    visible pixel counts its batches recorded per photo."""
    from bimlabel_core.labels.batch_summary import read_batch_summary

    visible: dict[str, dict[str, int]] = {}
    for folder in batch_folders:
        visible.update(read_batch_summary(folder)["visible_px"])
    built = np.asarray(states.column("exists").to_numpy(zero_copy_only=False), bool)
    detected = np.array([r == "detected" for r in states.column("reason").to_pylist()], bool)
    return visibility_report(observation, global_ids, built, detected, visible, ifc_classes, categories)
