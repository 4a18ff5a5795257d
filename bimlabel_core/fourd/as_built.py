"""As-built status per element from the contract's as_built.csv: detected, built or not_built."""

from __future__ import annotations

import os
from typing import Literal

from bimlabel_core.fourd.csv_rows import iter_csv_rows

AsBuiltStatus = Literal["detected", "built", "not_built"]
STATUSES: tuple[str, ...] = ("detected", "built", "not_built")
"""`detected`: built and confirmed (occludes, labelled); `built`: exists, unconfirmed (occludes, not
labelled); `not_built`: absent (neither)."""


def read_as_built_csv(path: str | os.PathLike) -> dict[str, str]:
    """GlobalId -> status from a contract `as_built.csv` (`GlobalId,status`, other columns allowed)."""
    out: dict[str, str] = {}
    for line, row in iter_csv_rows(path, ("GlobalId", "status")):
        gid, status = row["GlobalId"], row["status"].lower()
        if not gid:
            raise ValueError(f"{path}:{line}: empty GlobalId")
        if status not in STATUSES:
            raise ValueError(f"{path}:{line}: status {row['status']!r} of {gid} is not one of "
                             f"{', '.join(STATUSES)}")
        if out.get(gid, status) != status:
            raise ValueError(f"{path}:{line}: {gid} is {status} here but {out[gid]} on an earlier line")
        out[gid] = status
    return out


















