"""The small summary of a labelled batch: what a rerun, the visibility report and the clash list read.

A batch folder's records.json holds every label's run-length mask (2 to 4 MB a batch of 20 MP photos);
only the dataset writer needs those. Counts, failures, each photo's visible pixels per element and
its depth ties go to summary.json beside it (about 50 KB), written in the same atomic folder, so a
rerun with nothing changed reads kilobytes per batch instead of megabytes.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

RECORDS_FILE = "records.json"
SUMMARY_FILE = "summary.json"


def summarise_records(records: Mapping) -> dict:
    """The summary of a batch's records: images and labels (counts), labels_by_category (category ->
    labels), failed ([name, reason] pairs), visible_px (photo name -> {GlobalId -> visible pixels}) and
    ties (photo name -> [winner, loser, pixels] triples, photos that have any)."""
    images = records["images"]
    by_category: dict[str, int] = {}
    for record in images:
        for label in record["labels"]:
            by_category[label["category"]] = by_category.get(label["category"], 0) + 1
    return {
        "images": len(images),
        "labels": sum(len(r["labels"]) for r in images),
        "labels_by_category": by_category,
        "failed": [list(f) for f in records["failed"]],
        "visible_px": {r["name"]: r["visible_px"] for r in images},
        "ties": {r["name"]: r["ties"] for r in images if r.get("ties")},
    }


def summary_bytes(records: Mapping) -> bytes:
    """summary.json's content for records (keys sorted: the same records give the same bytes)."""
    return json.dumps(summarise_records(records), sort_keys=True, separators=(",", ":")).encode()


def read_batch_summary(folder: str | Path) -> dict:
    """summary.json of a batch folder; a folder written before summaries existed is summarised from
    its records.json. ValueError naming the file when neither can be read."""
    folder = Path(folder)
    path = folder / SUMMARY_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        path = folder / RECORDS_FILE
        try:
            return summarise_records(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: not a labelled batch's records ({exc})") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable batch summary ({exc})") from None


def labels_by_category(folder: str | Path, summary: Mapping | None = None) -> dict[str, int]:
    """The batch's labels per category; from its records when its summary is older than that count.
    summary: the folder's summary when the caller has read it already."""
    summary = read_batch_summary(folder) if summary is None else summary
    if "labels_by_category" in summary:
        return summary["labels_by_category"]
    path = Path(folder) / RECORDS_FILE
    try:
        return summarise_records(json.loads(path.read_text()))["labels_by_category"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a labelled batch's records ({exc})") from None


def is_labelled_batch(folder: str | Path) -> bool:
    """A complete batch folder (folders are renamed into place whole, so records.json marks one)."""
    return (Path(folder) / RECORDS_FILE).is_file()
