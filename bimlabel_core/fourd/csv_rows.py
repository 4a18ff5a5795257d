"""Rows of the CSV inputs (schedule, as-built): header checked, values stripped, errors by file and line."""

from __future__ import annotations

import csv
import os
from collections.abc import Iterator, Sequence
from pathlib import Path


def iter_csv_rows(path: str | os.PathLike, required: Sequence[str]) -> Iterator[tuple[int, dict[str, str]]]:
    """(line number, row) of a CSV with a header holding at least `required`; values are stripped, missing
    trailing optional fields are "". ValueError naming the file and line for a missing file or column,
    or a row too short to hold the required ones.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in required if c not in header]
        if missing:
            raise ValueError(f"{path}:1: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
        reader.fieldnames = header
        for row in reader:
            if any(row.get(c) is None for c in required):
                raise ValueError(f"{path}:{reader.line_num}: the row has no {' or '.join(required)} field")
            yield reader.line_num, {k: (v or "").strip() for k, v in row.items() if k is not None}

