"""An observation's sparse SfM points in the BIM frame (metres), as Parquet beside its camera table: what
``[labels] occlusion = "points"`` compares with the rendered BIM surface of each photo."""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from bimlabel_core.cameras.poses import PoseSet
from bimlabel_core.files.atomic_files import write_file_atomically
from bimlabel_core.files.parquet_tables import read_parquet

POINT_TABLE_FILE = "points.parquet"
POINT_VIEWS_FILE = "point_views.parquet"
"""Which photo observes which point (the reconstruction's tracks): columns image_name, point (the row in
points.parquet), sorted by photo; without rows where the reconstruction gives no tracks."""
POINT_TABLE_SCHEMA = pa.schema([("x_m", pa.float64()), ("y_m", pa.float64()), ("z_m", pa.float64()),
                                ("error_px", pa.float32()), ("track_length", pa.int32())])


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Sparse points of a reconstruction in the BIM frame."""

    xyz_m: npt.NDArray[np.float64]
    """(n, 3) world (BIM) frame, metres."""
    error_px: npt.NDArray[np.float32]
    """(n,) mean reprojection error of each point, px."""
    track_length: npt.NDArray[np.int32]
    """(n,) number of photos that observe each point."""

    def reliable(self, min_track_length: int, max_error_px: float) -> npt.NDArray[np.bool_]:
        """(n,) the points seen by at least min_track_length photos with at most max_error_px error (an
        unknown error, NaN, passes: OpenSfM and the other formats give none)."""
        return (self.track_length >= min_track_length) & ~(self.error_px > max_error_px)


def point_table(poses: PoseSet) -> pa.Table:
    """The points of ``poses`` (its ``world_from_sfm`` applied) as a table of POINT_TABLE_SCHEMA."""
    xyz = poses.points_world
    return pa.table({"x_m": xyz[:, 0], "y_m": xyz[:, 1], "z_m": xyz[:, 2],
                     "error_px": np.asarray(poses.point_errors_px, np.float32),
                     "track_length": np.asarray(poses.point_track_lengths, np.int32)}, schema=POINT_TABLE_SCHEMA)


def write_point_table(poses: PoseSet, path: str | PathLike[str]) -> Path:
    """Write :func:`point_table` of ``poses`` to ``path`` atomically; returns ``path``."""
    table = point_table(poses)
    return write_file_atomically(path, lambda temporary: pq.write_table(table, temporary))


def write_point_views(poses: PoseSet, path: str | PathLike[str]) -> Path:
    """Write ``poses.point_views`` as the table of POINT_VIEWS_FILE to ``path`` atomically."""
    names = sorted(poses.point_views)
    rows = [np.asarray(poses.point_views[n], np.int32) for n in names]
    table = pa.table({"image_name": pa.array(np.repeat(np.array(names, dtype=object), [len(r) for r in rows]),
                                             pa.string()).dictionary_encode(),
                      "point": np.concatenate(rows) if rows else np.zeros(0, np.int32)})
    return write_file_atomically(path, lambda temporary: pq.write_table(table, temporary))


def read_point_views(path: str | PathLike[str], names: set[str]) -> dict[str, npt.NDArray[np.int64]]:
    """Image name -> the rows of the points it observes, for the photos ``names`` (one that has none is
    left out); an empty dict where the file is missing (an older cache) or the reconstruction had no tracks."""
    import pyarrow.compute as pc

    if not Path(path).is_file():
        return {}
    table = read_parquet(path)
    table = table.filter(pc.is_in(table.column("image_name").cast(pa.string()),
                                  value_set=pa.array(sorted(names), pa.string())))
    image = np.asarray(table.column("image_name").cast(pa.string()).to_numpy(zero_copy_only=False), object)
    point = table.column("point").to_numpy().astype(np.int64)
    return {name: point[image == name] for name in np.unique(image)} if len(image) else {}


def read_point_table(path: str | PathLike[str]) -> PointCloud:
    """The points of a table written by :func:`write_point_table`; ValueError naming the file when it is
    not one."""
    table = read_parquet(path)
    missing = [n for n in POINT_TABLE_SCHEMA.names if n not in table.column_names]
    if missing:
        raise ValueError(f"{path}: not a point table (no column {', '.join(missing)})")
    xyz = np.column_stack([table.column(n).to_numpy().astype(np.float64) for n in ("x_m", "y_m", "z_m")])
    return PointCloud(xyz.reshape(-1, 3), table.column("error_px").to_numpy().astype(np.float32),
                      table.column("track_length").to_numpy().astype(np.int32))
