"""COLMAP reconstructions -> image poses and the camera table (Parquet) the renderer reads.

Frames: COLMAP's ``cam_from_world`` takes SfM-frame points to the camera frame (x right, y down,
z forward, SfM units). :meth:`PoseSet.transformed` moves every pose into another frame, normally the
BIM frame in metres, through a similarity ``world_from_sfm``; the camera frame stays metric there.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.files.atomic_files import write_file_atomically
from bimlabel_core.files.parquet_tables import read_parquet
from bimlabel_core.geometry.similarity import decompose_similarity, transform_points

MatrixType = npt.NDArray[np.float64]

CAMERA_TABLE_SCHEMA = pa.schema(
    [
        ("image_name", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("model", pa.string()),
        ("params", pa.list_(pa.float64())),
        ("cam_from_world", pa.list_(pa.float64())),
    ]
)
"""Columns of the camera table: one row per image; ``cam_from_world`` is [R | t] row-major (12)."""

MODEL_FILES = ("cameras", "images", "points3D")
"""Files every COLMAP sparse model holds (as .bin or .txt); >= 3.12 adds rigs and frames."""


def image_name_problem(name: str) -> str | None:
    """Why ``name`` cannot be an image path relative to the photo folder, or None when it can.

    Rejected: empty names, absolute paths (POSIX or Windows) and ``..`` components.
    """
    if not name:
        return "empty image name"
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).is_absolute() or name.startswith("\\"):
        return "absolute image name"
    if ".." in name.replace("\\", "/").split("/"):
        return "image name has a '..' component"
    return None


def _read_only(array: npt.ArrayLike, shape: tuple[int, ...]) -> MatrixType:
    out = np.array(array, dtype=np.float64).reshape(shape)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class ImagePose:
    """One registered image: its name, lens and pose."""

    name: str
    """Relative POSIX path of the photo, as in the reconstruction."""
    camera: Camera
    """Intrinsics."""
    cam_from_world: MatrixType
    """(3, 4) float64 [R | t], read-only: points of the pose set's frame -> camera frame."""

    def __post_init__(self) -> None:
        problem = image_name_problem(self.name) if isinstance(self.name, str) else "name is not a string"
        if problem:
            raise ValueError(f"image {self.name!r}: {problem}")
        if not isinstance(self.camera, Camera):
            raise ValueError(f"image {self.name!r}: camera must be a camera_models.Camera")
        pose = np.asarray(self.cam_from_world, dtype=np.float64)
        if pose.shape != (3, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"image {self.name!r}: cam_from_world must be a finite (3, 4) matrix")
        rotation = pose[:, :3]
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
            raise ValueError(f"image {self.name!r}: cam_from_world rotation is not orthonormal")
        object.__setattr__(self, "cam_from_world", _read_only(pose, (3, 4)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ImagePose):
            return NotImplemented
        return (self.name, self.camera) == (other.name, other.camera) and bool(
            np.array_equal(self.cam_from_world, other.cam_from_world)
        )

    def __hash__(self) -> int:
        return hash((self.name, self.camera, self.cam_from_world.tobytes()))

    @property
    def center_world(self) -> MatrixType:
        """(3,) float64: the projection centre ``-R^T t`` in the pose set's frame."""
        return -self.cam_from_world[:, :3].T @ self.cam_from_world[:, 3]


@dataclass(frozen=True, eq=False)
class PoseSet:
    """The usable images of a reconstruction, the ones left out and why, and the sparse points."""

    images: tuple[ImagePose, ...]
    """Registered, valid images sorted by name."""
    skipped: tuple[tuple[str, str], ...]
    """(name, reason) of every image left out, sorted by name."""
    points_sfm: MatrixType
    """(n, 3) float64: points3D in the SfM frame (sorted by point id), read-only."""
    point_errors_px: MatrixType
    """(n,) float64, px: each point's mean reprojection error."""
    point_track_lengths: npt.NDArray[np.int64]
    """(n,) int64: number of observations of each point."""
    mean_reprojection_error_px: float
    """Mean reprojection error over all observations, px; nan without points."""
    world_from_sfm: MatrixType
    """(4, 4) float64: the frame of ``cam_from_world`` relative to SfM (identity when loaded)."""
    source: str = ""
    """Where the poses came from (the model folder), for messages."""
    point_views: Mapping[str, npt.NDArray[np.int64]] = field(default_factory=dict)
    """Image name -> the rows of the points it observes (its track elements), where the reconstruction
    gives tracks; empty where it does not."""

    @property
    def points_world(self) -> MatrixType:
        """(n, 3) float64: the points in the frame of the poses (``world_from_sfm`` applied)."""
        return transform_points(self.world_from_sfm, self.points_sfm)

    def by_name(self, name: str) -> ImagePose:
        """The pose of image ``name``; ValueError naming the source when there is none."""
        for image in self.images:
            if image.name == name:
                return image
        reasons = dict(self.skipped)
        why = f"it was skipped: {reasons[name]}" if name in reasons else "no such image"
        raise ValueError(f"{self.source or 'pose set'}: image {name!r}: {why}")

    def transformed(self, world_from_sfm: npt.ArrayLike) -> PoseSet:
        """Move every pose through a similarity ``X_new = s R X + t`` (usually SfM -> BIM, metres).

        With ``X_cam = R_c X + t_c`` (camera in this set's units) and ``X = R^T (X_new - t) / s``,
        the camera frame is rescaled by s so it stays metric::

            R_c' = R_c R^T,    t_c' = s t_c - R_c R^T t

        which leaves every pixel unchanged (a camera-frame scale does not move projections).

        Parameters
        ----------
        world_from_sfm : (4, 4) float
            Similarity from this set's current frame to the new one.

        Returns
        -------
        PoseSet
            Same images and points; ``world_from_sfm`` composed onto the current one.
        """
        scale, rotation, translation = decompose_similarity(world_from_sfm)
        similarity = np.eye(4)
        similarity[:3, :3], similarity[:3, 3] = scale * rotation, translation
        moved = []
        for image in self.images:
            rotation_c, translation_c = image.cam_from_world[:, :3], image.cam_from_world[:, 3]
            new_rotation = rotation_c @ rotation.T
            new_translation = scale * translation_c - new_rotation @ translation
            pose = np.column_stack([new_rotation, new_translation])
            moved.append(ImagePose(image.name, image.camera, pose))
        return PoseSet(
            tuple(moved),
            self.skipped,
            self.points_sfm,
            self.point_errors_px,
            self.point_track_lengths,
            self.mean_reprojection_error_px,
            _read_only(similarity @ self.world_from_sfm, (4, 4)),
            self.source,
            self.point_views,
        )


def _model_format(path: Path) -> str:
    """'bin' or 'txt' after checking that the folder holds the files of one COLMAP model."""
    if not path.is_dir():
        raise ValueError(f"{path}: reconstruction folder does not exist")
    suffix = "bin" if (path / "cameras.bin").is_file() else "txt"
    for stem in MODEL_FILES:
        if not (path / f"{stem}.{suffix}").is_file():
            hint = "" if (path / "cameras.bin").is_file() else f" (nor {stem}.bin)"
            raise ValueError(f"{path}: reconstruction folder has no {stem}.{suffix}{hint}")
    return suffix


def reconstruction_files(path: str | PathLike[str]) -> list[Path]:
    """The files of the COLMAP model in path that pycolmap reads (rigs and frames when present).

    Raises
    ------
    ValueError
        When the folder or one of cameras/images/points3D is missing.
    """
    path = Path(path)
    if path.is_file():  # an OpenSfM, Metashape or nerfstudio file (pose_files)
        return [path]
    suffix = _model_format(path)
    return [path / f"{stem}.{suffix}" for stem in (*MODEL_FILES, "rigs", "frames")
            if (path / f"{stem}.{suffix}").is_file()]


def load_reconstruction(path: str | PathLike[str]) -> PoseSet:
    """Read a COLMAP sparse model (binary or text; with or without rigs and frames), or a file of another
    tool's reconstruction (OpenSfM / OpenDroneMap, Metashape, nerfstudio: :mod:`pose_files`).

    Parameters
    ----------
    path : path-like
        The model folder (e.g. ``sparse/0``), or the file.

    Returns
    -------
    PoseSet
        In the SfM frame; images that cannot be used are listed in ``skipped``.

    Raises
    ------
    ValueError
        When the folder or one of cameras/images/points3D is missing, or pycolmap cannot read it
        (this includes an image whose camera the files do not hold: COLMAP's reader refuses it); for a
        file, when it is none of the formats or holds a variant that cannot be converted exactly.
    """
    import pycolmap

    path = Path(path)
    if path.is_file():
        from bimlabel_core.cameras.pose_files import load_pose_file

        return load_pose_file(path)
    _model_format(path)
    try:
        reconstruction = pycolmap.Reconstruction(str(path))
    except Exception as error:  # pycolmap raises ValueError, IndexError, RuntimeError ...
        raise ValueError(f"{path}: pycolmap cannot read the reconstruction: {error}") from error
    return pose_set_from_reconstruction(reconstruction, source=str(path))


def _pose_matrix(image: Any) -> MatrixType:
    pose = image.cam_from_world
    pose = pose() if callable(pose) else pose  # a method since pycolmap 3.12 (rigs), a property before
    return np.asarray(pose.matrix(), dtype=np.float64)


def pose_set_from_reconstruction(reconstruction: Any, source: str = "reconstruction") -> PoseSet:
    """Turn a ``pycolmap.Reconstruction`` into a PoseSet, skipping unusable images with a reason.

    An image is skipped when it is not registered, its name is absolute or has ``..``, its name
    repeats, its camera is missing or of an unsupported model, or its pose is not finite.

    Parameters
    ----------
    reconstruction : pycolmap.Reconstruction
        The model.
    source : str
        Label of the model in messages.

    Returns
    -------
    PoseSet
        In the SfM frame.
    """
    cameras: dict[int, Camera | str] = {}
    usable: dict[str, ImagePose] = {}
    skipped: list[tuple[str, str]] = []
    for image_id in sorted(reconstruction.images):
        image = reconstruction.images[image_id]
        name = str(image.name)
        reason = image_name_problem(name) or ("duplicate image name" if name in usable else None)
        if reason is None and not image.has_pose:
            reason = "not registered"
        if reason is None:
            camera = cameras.get(image.camera_id)
            if camera is None:
                camera = cameras[image.camera_id] = _camera_or_reason(reconstruction, image.camera_id)
            if isinstance(camera, str):
                reason = camera
        if reason is None:
            pose = _pose_matrix(image)
            if not np.all(np.isfinite(pose)):
                reason = "non-finite pose"
        if reason is None:
            try:
                usable[name] = ImagePose(name, camera, pose)
            except ValueError as error:
                reason = str(error)
        if reason is not None:
            skipped.append((name, reason))
    ids = sorted(reconstruction.points3D)
    points = [reconstruction.points3D[i] for i in ids]
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    errors = np.array([p.error for p in points], dtype=np.float64)
    tracks = np.array([p.track.length() for p in points], dtype=np.int64)
    seen_by = np.array([e.image_id for p in points for e in p.track.elements], np.int64)
    rows = np.repeat(np.arange(len(points), dtype=np.int64), tracks)
    order = np.argsort(seen_by, kind="stable")
    ids, starts = np.unique(seen_by[order], return_index=True)
    name_of = {image_id: str(reconstruction.images[image_id].name) for image_id in reconstruction.images}
    ends = np.r_[starts[1:], len(order)] if len(starts) else starts
    views = {name_of[int(i)]: rows[order][a:b] for i, a, b in zip(ids, starts, ends, strict=True)
             if int(i) in name_of and name_of[int(i)] in usable}
    mean_error = float(reconstruction.compute_mean_reprojection_error()) if len(ids) else math.nan
    return PoseSet(
        tuple(usable[name] for name in sorted(usable)),
        tuple(sorted(skipped)),
        _read_only(xyz, (-1, 3)),
        _read_only(errors, (-1,)),
        tracks,
        mean_error,
        _read_only(np.eye(4), (4, 4)),
        source,
        views,
    )


def cam_from_world_of(world_from_cam: npt.ArrayLike, what: str) -> tuple[MatrixType | None, str | None]:
    """(cam_from_world (3, 4), None) of a camera-to-world similarity (another tool's camera transform; its
    scale, if any, dropped: it does not move pixels), or (None, why it is not one, naming ``what``)."""
    try:
        _, rotation, centre = decompose_similarity(world_from_cam, tolerance=1e-5, what=what)
    except ValueError as error:
        return None, str(error)
    return np.column_stack([rotation.T, -rotation.T @ centre]), None


def pose_set_from_images(images: Iterable[tuple[str, Camera | str, npt.ArrayLike | None]],
                         points_sfm: npt.ArrayLike | None = None, point_views: npt.ArrayLike | None = None,
                         source: str = "reconstruction") -> PoseSet:
    """A PoseSet from the images of another format's reconstruction, skipping unusable ones with a reason.

    Parameters
    ----------
    images : iterable of (name, camera or reason, cam_from_world or None)
        Each image's name, its Camera (or why it has none usable) and its (3, 4) pose in the file's frame
        (None: not posed). Skipped: a bad name, every image of a name given more than once (Metashape
        labels repeat across flights), a reason instead of a camera, no pose, a pose that is not a
        rotation and translation.
    points_sfm : (n, 3) float, optional
        The reconstruction's points in the same frame.
    point_views : (n,) int, optional
        Each point's track length where the file gives it; else 2 for every point (a triangulated point
        has at least two views).
    source : str
        The file, for messages.
    """
    images = list(images)
    counts: dict[str, int] = {}
    for name, _, _ in images:
        counts[name] = counts.get(name, 0) + 1
    usable: dict[str, ImagePose] = {}
    skipped: list[tuple[str, str]] = []
    for name, camera, pose in images:
        repeated = f"image name given {counts[name]} times: which photo it is cannot be told"
        reason = image_name_problem(name) or (repeated if counts[name] > 1 else None)
        if reason is None and isinstance(camera, str):
            reason = camera
        if reason is None and pose is None:
            reason = "not registered"
        if reason is None:
            try:
                usable[name] = ImagePose(name, camera, np.asarray(pose, dtype=np.float64))
            except ValueError as error:
                reason = str(error)
        if reason is not None:
            skipped.append((name, reason))
    xyz = np.zeros((0, 3)) if points_sfm is None else np.asarray(points_sfm, dtype=np.float64).reshape(-1, 3)
    views = np.full(len(xyz), 2, np.int64) if point_views is None else np.asarray(point_views, np.int64)
    return PoseSet(
        tuple(usable[name] for name in sorted(usable)),
        tuple(sorted(skipped)),
        _read_only(xyz, (-1, 3)),
        _read_only(np.full(len(xyz), np.nan), (-1,)),
        views,
        math.nan,
        _read_only(np.eye(4), (4, 4)),
        source,
    )


def _camera_or_reason(reconstruction: Any, camera_id: int) -> Camera | str:
    """The Camera of ``camera_id``, or why there is none (a missing or unsupported camera)."""
    if camera_id not in reconstruction.cameras:
        return f"camera {camera_id} does not exist"
    colmap_camera = reconstruction.cameras[camera_id]
    try:
        return Camera.from_pycolmap(colmap_camera)
    except ValueError as error:
        return f"camera {camera_id}: {error}"


def camera_table(poses: PoseSet | Iterable[ImagePose]) -> pa.Table:
    """One row per image: name, size, lens model and params, and row-major ``cam_from_world``.

    Parameters
    ----------
    poses : PoseSet or iterable of ImagePose
        The images (in the frame the renderer should use, normally the BIM frame in metres).

    Returns
    -------
    pyarrow.Table
        With :data:`CAMERA_TABLE_SCHEMA`.
    """
    images = poses.images if isinstance(poses, PoseSet) else tuple(poses)
    columns = {
        "image_name": [i.name for i in images],
        "width": [i.camera.width for i in images],
        "height": [i.camera.height for i in images],
        "model": [i.camera.model for i in images],
        "params": [i.camera.params.tolist() for i in images],
        "cam_from_world": [i.cam_from_world.reshape(-1).tolist() for i in images],
    }
    return pa.table(columns, schema=CAMERA_TABLE_SCHEMA)


def write_camera_table(table: pa.Table, path: str | PathLike[str]) -> Path:
    """Write the camera table as Parquet atomically (atomic_files.write_file_atomically).

    Returns
    -------
    Path
        ``path``.
    """
    return write_file_atomically(path, lambda temporary: pq.write_table(table, temporary))


def read_camera_table(path: str | PathLike[str]) -> tuple[ImagePose, ...]:
    """Read a camera table written by :func:`write_camera_table`.

    Returns
    -------
    tuple of ImagePose
        In file order.

    Raises
    ------
    ValueError
        Unreadable file, a missing column, or a row with an invalid camera or pose; the message names
        the file and the image.
    """
    path = Path(path)
    try:
        table = read_parquet(path)
    except (OSError, pa.ArrowException) as error:
        raise ValueError(f"{path}: cannot read camera table: {error}") from error
    missing = [name for name in CAMERA_TABLE_SCHEMA.names if name not in table.column_names]
    if missing:
        raise ValueError(f"{path}: camera table lacks column(s) {missing}")
    images = []
    for row, record in enumerate(table.select(CAMERA_TABLE_SCHEMA.names).to_pylist()):
        name = record["image_name"]
        try:
            pose = record["cam_from_world"] or []
            if len(pose) != 12:
                raise ValueError(f"cam_from_world has {len(pose)} values, expected 12")
            params = np.array(record["params"], dtype=np.float64)
            camera = Camera(record["model"], record["width"], record["height"], params)
            images.append(ImagePose(name, camera, np.array(pose, dtype=np.float64).reshape(3, 4)))
        except (ValueError, TypeError) as error:
            raise ValueError(f"{path}, row {row} (image {name!r}): {error}") from error
    return tuple(images)
