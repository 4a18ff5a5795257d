"""Read one Parquet file into an Arrow table, without pyarrow.dataset.

``pyarrow.parquet.read_table`` goes through ``pyarrow.dataset``, whose first import is a visible share
of a short run that only reads small cached tables. A single file needs none of it.
"""

from __future__ import annotations

import os

import pyarrow as pa


def read_parquet(path: str | os.PathLike, columns: list[str] | None = None) -> pa.Table:
    """The file (or some of its columns) as a table, schema metadata included: what
    ``pq.read_table`` gives for one file."""
    import pyarrow.parquet as pq

    with open(path, "rb") as fh:
        return pq.ParquetFile(fh).read(columns=columns)
