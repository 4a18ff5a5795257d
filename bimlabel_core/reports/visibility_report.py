"""Per observation: which built elements the photos show, and whether the as-built check found them.

For every built element (it exists at the observation: it occludes) the report counts the photos in
which it is visible and its largest visible area, and sorts it into one of three verdicts, as in
Figure 9 of Braun & Borrmann's labelling paper:
`detected` (the as-built check confirmed it), `explained` (built, not detected, and visible in no
photo: nothing could have detected it) and `suspicious` (built and visible, yet not detected).

An observation without as-built detection data (no as-built row for any element: neither an as_built.csv
nor `as_built = "computed"`, so every state comes from the schedule) has nothing to confirm or miss:
its built elements are only `visible` (in at least one photo) or `not_visible`, and the markdown and the
chart say "no as-built detection data" instead of counting them as suspicious or explained.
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
"""The verdicts of an observation with as-built detection data."""
NO_DETECTION_VERDICTS = ("visible", "not_visible")
"""The verdicts of an observation without: seen in at least one photo, or in none."""
VERDICT_LABELS = {"detected": "detected", "explained": "explained", "suspicious": "suspicious",
                  "visible": "visible", "not_visible": "not visible"}
COLOURS_BGR = {"detected": (80, 160, 40), "explained": (160, 160, 160), "suspicious": (40, 40, 210),
               "visible": (200, 130, 40), "not_visible": (200, 200, 200)}
NO_DETECTION_DATA = "no as-built detection data"
CHART_STYLE = 2
"""The drawing of bar_chart; the markdown names it, so that a new drawing redraws charts of unchanged counts."""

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
    ("detection_data", pa.bool_()),
])
"""One row per built element, in element order; `element` is the index into the element table.
`detection_data` (the observation's, on every row) tells the two sets of verdicts apart; tables written
before it was added have the first set only."""


@dataclass(frozen=True, eq=False)
class VisibilityReport:
    """The rows of one observation and their counts per verdict."""

    observation: str
    """The observation's name, normally its date (YYYY-MM-DD)."""
    table: pa.Table
    """REPORT_SCHEMA rows."""
    counts: Mapping[str, int] = field(default_factory=dict)
    """verdict -> elements, every verdict of both sets present (0 for those of the other set), plus `built`
    (all rows) and `photos`."""
    detection_data: bool = True
    """Whether the observation has as-built detection data (else the verdicts are NO_DETECTION_VERDICTS)."""

    @property
    def verdicts(self) -> tuple[str, ...]:
        """The verdicts its rows take: VERDICTS, or NO_DETECTION_VERDICTS without detection data."""
        return VERDICTS if self.detection_data else NO_DETECTION_VERDICTS


def visibility_report(observation: str, global_ids: Sequence[str], built: npt.ArrayLike,
                      detected: npt.ArrayLike, visible_px: Mapping[str, Mapping[int | str, int]],
                      ifc_classes: Sequence[str] | None = None, categories: Sequence[str] | None = None,
                      min_visible_px: int = 1, detection_data: bool | None = None) -> VisibilityReport:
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
    detection_data : bool or None
        Whether the observation has as-built detection data (observation_visibility tells it from the
        states' reasons). None: only when some built element is detected, since `detected` alone cannot
        tell "the check ran and confirmed none" from "no check ran"; without data nothing is called
        suspicious.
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
    if detection_data is None:
        detection_data = bool(detected[rows].any())
    elif not detection_data and detected[rows].any():
        raise ValueError(f"observation {observation}: built elements are detected, yet detection_data is False")
    if detection_data:
        verdict = np.where(detected[rows], "detected", np.where(photos[rows] > 0, "suspicious", "explained"))
    else:
        verdict = np.where(photos[rows] > 0, "visible", "not_visible")
    pick = lambda values: [values[i] for i in rows] if values is not None else [""] * len(rows)  # noqa: E731
    table = pa.Table.from_arrays([
        pa.array(rows, pa.int32()), pa.array([global_ids[i] for i in rows], pa.string()),
        pa.array(pick(ifc_classes), pa.string()), pa.array(pick(categories), pa.string()),
        pa.array(photos[rows]), pa.array(largest[rows]), pa.array(total[rows]),
        pa.array(detected[rows]), pa.array(verdict.tolist(), pa.string()),
        pa.array(np.full(len(rows), detection_data), pa.bool_()),
    ], schema=REPORT_SCHEMA)
    counts = {v: int(np.sum(verdict == v)) for v in VERDICTS + NO_DETECTION_VERDICTS}
    counts.update(built=len(rows), photos=len(visible_px))
    return VisibilityReport(str(observation), table, counts, detection_data)


def bar_chart(reports: Sequence[VisibilityReport], bar_px: int = 36, height_px: int = 400) -> np.ndarray:
    """(h, w, 3) uint8 BGR image: per observation one bar per verdict with its count on top, a title, axis
    labels (x: observation, y: built elements) and a legend; an observation without detection data shows
    visible / not visible and says "no as-built detection data" under its name."""
    import cv2

    if not reports:
        raise ValueError("a bar chart needs at least one report")
    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    left, bottom, top = 80, 115, 50
    group = len(VERDICTS) * bar_px + bar_px
    used = [v for v in VERDICTS + NO_DETECTION_VERDICTS if any(v in r.verdicts for r in reports)]
    width = max(left + len(reports) * group + 20, left + 130 * len(used) + 20, 480)
    image = np.full((height_px, width, 3), 255, np.uint8)
    peak = max(1, max(r.counts.get(v, 0) for r in reports for v in r.verdicts))
    base, plot_h = height_px - bottom, height_px - bottom - top

    def text(s: str, xy: tuple[int, int], scale: float = 0.45, thickness: int = 1) -> None:
        cv2.putText(image, s, xy, font, scale, black, thickness, cv2.LINE_AA)

    text("Built elements per observation: visible and detected", (10, 25), 0.55)
    cv2.line(image, (left - 5, base), (width - 10, base), black, 1)
    cv2.line(image, (left - 5, base), (left - 5, top - 10), black, 1)
    for value in sorted({0, peak // 2, peak}):
        y = base - int(round(plot_h * value / peak))
        cv2.line(image, (left - 9, y), (left - 5, y), black, 1)
        text(str(value), (left - 12 - 9 * len(str(value)), y + 5), 0.4)
    _put_vertical_text(image, "built elements", (16, top + plot_h // 2), 0.45)
    for g, report in enumerate(reports):
        x0 = left + g * group
        for k, verdict in enumerate(report.verdicts):
            count = report.counts.get(verdict, 0)
            h = int(round(plot_h * count / peak))
            x = x0 + k * bar_px
            cv2.rectangle(image, (x + 2, base - h), (x + bar_px - 3, base), COLOURS_BGR[verdict], -1)
            text(str(count), (x + 3, base - h - 5), 0.4)
        text(report.observation[:12], (x0, base + 18))
        if not report.detection_data:
            text("no as-built", (x0, base + 34), 0.35)
            text("detection data", (x0, base + 47), 0.35)
    text("observation", (left + (width - left) // 2 - 45, base + 70))
    for k, verdict in enumerate(used):
        x = left + k * 130
        cv2.rectangle(image, (x, height_px - 30), (x + 14, height_px - 16), COLOURS_BGR[verdict], -1)
        text(VERDICT_LABELS[verdict], (x + 20, height_px - 18))
    return image


def _put_vertical_text(image: np.ndarray, text: str, centre: tuple[int, int], scale: float) -> None:
    """Draw `text` turned 90 degrees counter-clockwise, centred on centre (x, y) px, in black."""
    import cv2

    (w, h), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    patch = np.full((h + baseline + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(patch, text, (2, h + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    y0 = max(0, min(image.shape[0] - patch.shape[0], centre[1] - patch.shape[0] // 2))
    x0 = max(0, centre[0] - patch.shape[1] // 2)
    image[y0:y0 + patch.shape[0], x0:x0 + patch.shape[1]] = patch


def report_markdown(reports: Sequence[VisibilityReport], top: int = 20) -> str:
    """A markdown summary: counts per observation (those without detection data in a table of their own),
    then the most visible suspicious elements."""
    lines = ["# Built elements: visible and detected", ""]
    checked = [r for r in reports if r.detection_data]
    unchecked = [r for r in reports if not r.detection_data]
    if checked:
        lines += ["| observation | photos | built | detected | built, not visible, not detected (explained) "
                  "| built, visible, not detected (suspicious) |", "|---|---|---|---|---|---|"]
        lines += [f"| {r.observation} | {r.counts['photos']} | {r.counts['built']} | {r.counts['detected']} "
                  f"| {r.counts['explained']} | {r.counts['suspicious']} |" for r in checked]
    if unchecked:
        lines += [""] if checked else []
        lines += [f"Observations with {NO_DETECTION_DATA} (no element has an as-built status: no as_built.csv "
                  "row names one, and no as_built = \"computed\"): their built elements are visible in at least "
                  "one photo or in none; none is suspicious or explained.", "",
                  "| observation | photos | built | detection | built, visible | built, not visible |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r.observation} | {r.counts['photos']} | {r.counts['built']} | {NO_DETECTION_DATA} "
                  f"| {r.counts['visible']} | {r.counts['not_visible']} |" for r in unchecked]
    for r in checked:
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
    lines += ["", f"<!-- chart style {CHART_STYLE} -->"]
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
    visible pixel counts its batches recorded per photo.

    The observation has as-built detection data when some element's reason is an as-built status
    (fourd.as_built.STATUSES: an as_built.csv row, or the point-cloud detection of `as_built =
    "computed"`, which gives every element one); with none, every state came from the schedule, and
    nothing was there to detect the built elements."""
    from bimlabel_core.labels.batch_summary import read_batch_summary

    visible: dict[str, dict[str, int]] = {}
    for folder in batch_folders:
        visible.update(read_batch_summary(folder)["visible_px"])
    built = np.asarray(states.column("exists").to_numpy(zero_copy_only=False), bool)
    reasons = states.column("reason").to_pylist()
    detected = np.array([r == "detected" for r in reasons], bool)
    return visibility_report(observation, global_ids, built, detected, visible, ifc_classes, categories,
                             detection_data=has_detection_data(reasons))


def has_detection_data(reasons: Sequence[str]) -> bool:
    """Whether element states with these reasons (fourd.schedule.REASONS) came in part from as-built data."""
    from bimlabel_core.fourd.as_built import STATUSES

    return not set(STATUSES).isdisjoint(reasons)
