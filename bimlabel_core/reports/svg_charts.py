"""Inline SVG charts for the HTML report: grouped bars and histograms, each with a title, axis labels and
(for bars) a legend. Plain text out, the same text for the same numbers; no scripts, no external files.

Lengths are SVG user units (px at 100 % zoom); text widths are estimated at CHAR_PX per character.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from html import escape

import numpy as np
import numpy.typing as npt

CHAR_PX = 7.0
"""Estimated width of one character of the 12 px sans-serif text [px]."""
_FONT = 'font-family="sans-serif" font-size="12"'


@dataclass(frozen=True)
class Series:
    """One colour of bars: a value per group."""

    name: str
    colour: str
    """Any CSS colour, e.g. "#2ca02c"."""
    values: Sequence[float]


@dataclass(frozen=True)
class _Frame:
    """A plot area [px] and its y scale."""

    left: float
    top: float
    width: float
    height: float
    y_max: float

    @property
    def base(self) -> float:
        return self.top + self.height

    def y(self, value: float) -> float:
        return self.base - self.height * value / self.y_max


def nice_ticks(peak: float, most: int = 6, integer: bool = True) -> list[float]:
    """0, step, 2 step, ... up to the first tick >= peak, at most about `most` ticks, the step 1, 2 or 5
    times a power of ten (at least 1 when `integer`: counts); [0, 1] for a peak of 0."""
    if peak <= 0:
        return [0.0, 1.0]
    raw = max(peak / max(1, most - 1), 1.0 if integer else 0.0)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    count = int(math.ceil(peak / step - 1e-9))
    return [round(k * step, 10) for k in range(count + 1)]


def number_text(value: float) -> str:
    """A tick or bar value: integers without a point, others with up to 3 significant decimals."""
    return str(int(round(value))) if abs(value - round(value)) < 1e-9 else f"{value:.3g}"


def bar_chart_svg(chart_id: str, title: str, x_label: str, y_label: str, groups: Sequence[str],
                  series: Sequence[Series], notes: Sequence[str] = (), bar_px: float = 18.0,
                  height_px: float = 300.0) -> str:
    """Grouped bars: per group (x) one bar per series, its value on top, a legend of the series.

    chart_id names the SVG's title element (unique in the page); notes, one per group or none, are
    small lines under the group labels (e.g. "no as-built detection data").
    """
    for s in series:
        if len(s.values) != len(groups):
            raise ValueError(f"chart {chart_id!r}: series {s.name!r} has {len(s.values)} values for "
                             f"{len(groups)} groups")
    if notes and len(notes) != len(groups):
        raise ValueError(f"chart {chart_id!r}: {len(notes)} notes for {len(groups)} groups")
    group_px = max(1, len(series)) * bar_px + bar_px
    label_px = max([CHAR_PX * len(g) for g in groups] + [0.0])
    turned = label_px > group_px - 4  # long labels are turned, so that they never overlap
    under = (label_px * 0.6 + 16 if turned else 22) + (16 if any(notes) else 0)
    ticks = nice_ticks(max([v for s in series for v in s.values] + [0]))
    legend, legend_px = _legend_items(series)
    width = max(70 + len(groups) * group_px + 20, 70 + legend_px + 20, 20 + 8.5 * len(title), 360)
    frame = _Frame(70, 40, width - 90, height_px, ticks[-1])
    parts = _axes(frame, ticks, [])
    for g, group in enumerate(groups):
        x0 = frame.left + g * group_px + bar_px / 2
        for k, s in enumerate(series):
            value = float(s.values[g])
            x, y = x0 + k * bar_px, frame.y(value)
            parts.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{bar_px - 2:.1f}" height="{frame.base - y:.1f}" '
                         f'fill="{escape(s.colour)}"><title>{escape(f"{group}, {s.name}: {number_text(value)}")}'
                         f'</title></rect>')
            parts.append(f'<text x="{x + (bar_px - 2) / 2:.1f}" y="{y - 3:.1f}" text-anchor="middle" '
                         f'font-size="10">{number_text(value)}</text>')
        centre = x0 + len(series) * bar_px / 2
        parts.append(_group_label(group, centre, frame.base, turned))
        if notes and notes[g]:
            parts.append(f'<text x="{x0:.1f}" y="{frame.base + under - 4:.1f}" font-size="10" '
                         f'class="note">{escape(notes[g])}</text>')
    bottom = frame.base + under
    parts += _labels(frame, x_label, y_label, bottom + 18)
    parts += [f'<g class="legend" transform="translate({frame.left:.1f},{bottom + 34:.1f})">']
    for x, s in legend:
        parts.append(f'<rect x="{x:.1f}" y="0" width="12" height="12" fill="{escape(s.colour)}"/>'
                     f'<text x="{x + 16:.1f}" y="11">{escape(s.name)}</text>')
    parts.append("</g>")
    return _svg(chart_id, title, width, bottom + 56, parts)


def histogram_svg(chart_id: str, title: str, x_label: str, y_label: str, values: npt.ArrayLike, bins: int = 20,
                  value_range: tuple[float, float] = (0.0, 1.0), colour: str = "#1f77b4",
                  width_px: float = 480.0, height_px: float = 220.0) -> str:
    """A histogram of `values` in `bins` equal bins over value_range (the last bin closed, as numpy's);
    values outside the range are not counted."""
    counts, edges = np.histogram(np.asarray(values, np.float64), bins, value_range)
    ticks = nice_ticks(float(counts.max()) if counts.size else 0.0)
    frame = _Frame(70, 40, width_px - 90, height_px, ticks[-1])
    lo, hi = value_range
    x_of = lambda v: frame.left + frame.width * (v - lo) / (hi - lo)  # noqa: E731
    x_ticks = [(x_of(v), number_text(v)) for v in np.linspace(lo, hi, 6)]
    parts = _axes(frame, ticks, x_ticks)
    for count, a, b in zip(counts.tolist(), edges[:-1].tolist(), edges[1:].tolist(), strict=True):
        if count:
            y = frame.y(count)
            parts.append(f'<rect x="{x_of(a):.1f}" y="{y:.1f}" width="{x_of(b) - x_of(a) - 1:.1f}" '
                         f'height="{frame.base - y:.1f}" fill="{escape(colour)}"><title>'
                         f'{number_text(a)} to {number_text(b)}: {count}</title></rect>')
    parts += _labels(frame, x_label, y_label, frame.base + 38)
    return _svg(chart_id, title, width_px, frame.base + 50, parts)


def _legend_items(series: Sequence[Series]) -> tuple[list[tuple[float, Series]], float]:
    """(x offset [px], series) of each legend entry, and the legend's width [px]."""
    items, x = [], 0.0
    for s in series:
        items.append((x, s))
        x += 16 + CHAR_PX * len(s.name) + 18
    return items, x


def _axes(frame: _Frame, y_ticks: Sequence[float], x_ticks: Sequence[tuple[float, str]]) -> list[str]:
    """The two axes, y ticks with grid lines, x ticks at (x px, text)."""
    right = frame.left + frame.width
    parts = [f'<line x1="{frame.left:.1f}" y1="{frame.base:.1f}" x2="{right:.1f}" y2="{frame.base:.1f}" '
             'stroke="black"/>',
             f'<line x1="{frame.left:.1f}" y1="{frame.top:.1f}" x2="{frame.left:.1f}" y2="{frame.base:.1f}" '
             'stroke="black"/>']
    for value in y_ticks:
        y = frame.y(value)
        parts.append(f'<line x1="{frame.left - 4:.1f}" y1="{y:.1f}" x2="{right:.1f}" y2="{y:.1f}" '
                     f'stroke="#ddd"/><text x="{frame.left - 6:.1f}" y="{y + 4:.1f}" text-anchor="end" '
                     f'font-size="10">{number_text(value)}</text>')
    for x, text in x_ticks:
        parts.append(f'<line x1="{x:.1f}" y1="{frame.base:.1f}" x2="{x:.1f}" y2="{frame.base + 4:.1f}" '
                     f'stroke="black"/><text x="{x:.1f}" y="{frame.base + 16:.1f}" text-anchor="middle" '
                     f'font-size="10">{escape(text)}</text>')
    return parts


def _group_label(text: str, centre: float, base: float, turned: bool) -> str:
    if turned:
        return (f'<text x="{centre:.1f}" y="{base + 12:.1f}" text-anchor="end" font-size="11" '
                f'transform="rotate(-35 {centre:.1f} {base + 12:.1f})">{escape(text)}</text>')
    return f'<text x="{centre:.1f}" y="{base + 16:.1f}" text-anchor="middle" font-size="11">{escape(text)}</text>'


def _labels(frame: _Frame, x_label: str, y_label: str, x_label_y: float) -> list[str]:
    """The axis labels: x centred under the plot at x_label_y, y turned along the y axis."""
    cx, cy = frame.left + frame.width / 2, frame.top + frame.height / 2
    return [f'<text class="axis-label x-label" x="{cx:.1f}" y="{x_label_y:.1f}" text-anchor="middle">'
            f'{escape(x_label)}</text>',
            f'<text class="axis-label y-label" x="16" y="{cy:.1f}" text-anchor="middle" '
            f'transform="rotate(-90 16 {cy:.1f})">{escape(y_label)}</text>']


def _svg(chart_id: str, title: str, width: float, height: float, parts: list[str]) -> str:
    title_id = escape(f"{chart_id}-title")
    head = (f'<svg class="chart" id="{escape(chart_id)}" '
            f'width="{width:.0f}" height="{height:.0f}" viewBox="0 0 {width:.0f} {height:.0f}" role="img" '
            f'aria-labelledby="{title_id}" {_FONT}>')
    return "\n".join([head, f'<title id="{title_id}">{escape(title)}</title>',
                      f'<text class="chart-title" x="10" y="20" font-size="14" font-weight="bold">'
                      f'{escape(title)}</text>', *parts, "</svg>"])
