"""The site's schedule as Parquet in the cache, made again only when its source changed.

A schedule.csv is cheap to read and is read every run. The 4D data of IFC files is not: finding it
opens every file with ifcopenshell (and imports it), so the
table made from them, or the finding that they hold none, is kept under the files' digest.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.fourd.schedule import load_schedule, write_schedule_table

TABLE_FILE = "schedule.parquet"
SOURCE_FILE = "schedule-source.json"
"""Beside the table: the IFC digest it was made from, and whether the files held any 4D data."""


def schedule_table(schedule_csv: str | os.PathLike | None, ifc_paths: Sequence[str | os.PathLike], ifc_digest: str,
                   cache_dir: str | os.PathLike) -> Path | None:
    """The schedule of load_schedule(schedule_csv, ifc_paths) as cache_dir/schedule.parquet, or None
    when there is none (everything is due). ifc_digest: a digest of the IFC files' contents (the
    model cache folder's name), which keys the table made from their 4D data."""
    cache_dir = Path(cache_dir)
    table, source = cache_dir / TABLE_FILE, cache_dir / SOURCE_FILE
    if schedule_csv is None:
        try:
            recorded = json.loads(source.read_text())
        except (OSError, ValueError):
            recorded = None
        if isinstance(recorded, dict) and recorded.get("ifc_digest") == ifc_digest and \
                (not recorded.get("scheduled") or table.is_file()):
            return table if recorded.get("scheduled") else None
    source.unlink(missing_ok=True)  # no stale claim while the table is rewritten
    schedule = load_schedule(schedule_csv, ifc_paths)
    if schedule is not None:
        write_schedule_table(schedule, table)
    if schedule_csv is None:
        write_bytes_atomically(source, json.dumps({"ifc_digest": ifc_digest, "scheduled": schedule is not None},
                                                  sort_keys=True).encode() + b"\n")
    return table if schedule is not None else None
