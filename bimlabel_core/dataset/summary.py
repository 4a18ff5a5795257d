"""The dataset's summary: images and labels per split and category, sizes against COCO's area ranges."""

from __future__ import annotations

from array import array
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bimlabel_core.dataset.splits import SPLITS

AREA_RANGES = {"small": (0, 32**2), "medium": (32**2, 96**2), "large": (96**2, float("inf"))}
"""COCO's area ranges, pixels (pycocotools COCOeval.Params.areaRng)."""


SIDE_EDGES_PX = (0, 8, 16, 32, 64, 128, 256, 512, 1024, 2048)
"""Edges of the histogram of sqrt(area), pixels; the last bin is open."""


SUMMARY_FIELDS = ("image_id", "category_id", "area", "visib_fract")
"""The annotation fields dataset_summary reads."""


def dataset_summary(coco_by_split: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Counts of a written dataset: per split, images and labels; per category and split, labels and
    images showing it; COCO area ranges; histograms of sqrt(area) (edges SIDE_EDGES_PX) and
    visib_fract (tenths). The COCO dicts in memory; SummaryCounter counts the same image by image."""
    splits = [s for s in SPLITS if s in coco_by_split] + sorted(set(coco_by_split) - set(SPLITS))
    names: dict[int, str] = {}
    for split in splits:
        for cat in coco_by_split[split].get("categories", []):
            names.setdefault(cat["id"], cat["name"])
    counter = SummaryCounter(names, splits)
    for split in splits:
        coco = coco_by_split[split]
        counter.add_images(split, len(coco.get("images", [])))
        by_image: dict[int, list] = {}
        for ann in coco.get("annotations", []):
            by_image.setdefault(ann["image_id"], []).append(ann)
        for anns in by_image.values():
            counter.add_labels(split, anns)
    return counter.summary()


class SummaryCounter:
    """dataset_summary's counts, gathered image by image while a dataset is written: it keeps counts and
    histograms, never the annotations (a few buffered areas and visible fractions at most)."""

    FLUSH_AT = 1 << 14
    """Buffered values per split that are binned at once (np.histogram per image would be slow)."""

    def __init__(self, category_names: Mapping[int, str], splits: Sequence[str] = SPLITS):
        self._names = dict(sorted(category_names.items()))
        self._splits = list(splits)
        self._counts = {s: {"images": 0, "images_with_labels": 0, "labels": 0} for s in self._splits}
        self._by_category = {s: {c: [0, 0] for c in self._names} for s in self._splits}  # labels, images
        self._ranges = {s: dict.fromkeys(AREA_RANGES, 0) for s in self._splits}
        self._side = {s: np.zeros(len(SIDE_EDGES_PX), np.int64) for s in self._splits}
        self._visib = {s: np.zeros(10, np.int64) for s in self._splits}
        self._pending = {s: (array("d"), array("d")) for s in self._splits}  # areas, visible fractions

    def add_images(self, split: str, count: int = 1) -> None:
        """Count `count` more images of `split` (with or without labels)."""
        self._check(split)
        self._counts[split]["images"] += count

    def add_labels(self, split: str, annotations: Sequence[Mapping[str, Any]]) -> None:
        """The annotations (category_id, area, visib_fract: SUMMARY_FIELDS) of one image of `split`."""
        self._check(split)
        if not annotations:
            return
        counts = self._counts[split]
        counts["images_with_labels"] += 1
        counts["labels"] += len(annotations)
        by_category = self._by_category[split]
        for cat_id in {a["category_id"] for a in annotations} & by_category.keys():
            by_category[cat_id][1] += 1
        areas, visibs = self._pending[split]
        for ann in annotations:
            if ann["category_id"] in by_category:
                by_category[ann["category_id"]][0] += 1
            areas.append(float(ann["area"]))
            visibs.append(float(ann.get("visib_fract", 1.0)))
        if len(areas) >= self.FLUSH_AT:
            self._flush(split)

    def summary(self) -> dict[str, Any]:
        """The summary (dataset_summary's dict) of everything counted so far."""
        out: dict[str, Any] = {"splits": {}, "categories": {}}
        for split in self._splits:
            self._flush(split)
            out["splits"][split] = {**self._counts[split], "area_ranges": dict(self._ranges[split]),
                                    "side_px_histogram": self._side[split].tolist(),
                                    "visib_fract_histogram": self._visib[split].tolist()}
        for cat_id, name in self._names.items():
            entry = out["categories"].setdefault(name, {"id": cat_id, "labels": {}, "images": {}})
            for split in self._splits:
                entry["labels"][split], entry["images"][split] = self._by_category[split][cat_id]
        out["side_px_edges"] = list(SIDE_EDGES_PX)
        out["empty_categories"] = [n for n, e in out["categories"].items() if sum(e["labels"].values()) == 0]
        return out

    def _check(self, split: str) -> None:
        if split not in self._counts:
            raise ValueError(f"split {split!r} is not one of {self._splits}")

    def _flush(self, split: str) -> None:
        areas, visibs = self._pending[split]
        area, visib = np.frombuffer(areas, float), np.frombuffer(visibs, float)
        for name, (lo, hi) in AREA_RANGES.items():
            self._ranges[split][name] += int(((area >= lo) & (area < hi)).sum())
        self._side[split] += np.histogram(np.sqrt(area), [*SIDE_EDGES_PX, np.inf])[0]
        self._visib[split] += np.histogram(visib, np.linspace(0, 1, 11))[0]
        del area, visib  # an array with views on it cannot shrink
        del areas[:], visibs[:]


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """The summary as Markdown tables (splits, then categories)."""
    splits = list(summary["splits"])
    lines = ["| split | images | with labels | labels | small | medium | large |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for split in splits:
        s = summary["splits"][split]
        r = s["area_ranges"]
        lines.append(f"| {split} | {s['images']} | {s['images_with_labels']} | {s['labels']} | "
                     f"{r['small']} | {r['medium']} | {r['large']} |")
    lines += ["", "| id | category | " + " | ".join(f"{s} labels (images)" for s in splits) + " |",
              "|---:|---|" + "---:|" * len(splits)]
    for name, entry in summary["categories"].items():
        cells = " | ".join(f"{entry['labels'][s]} ({entry['images'][s]})" for s in splits)
        lines.append(f"| {entry['id']} | {name} | {cells} |")
    if summary.get("empty_categories"):
        lines += ["", "Categories without labels: " + ", ".join(summary["empty_categories"]) + "."]
    return "\n".join(lines) + "\n"

