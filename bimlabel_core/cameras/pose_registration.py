"""An observation's poses in the BIM frame: read the reconstruction, register it, report residuals."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from bimlabel_core.cameras.photo_names import photo_name_map, renamed
from bimlabel_core.cameras.point_table import POINT_TABLE_FILE, POINT_VIEWS_FILE, write_point_table, write_point_views
from bimlabel_core.cameras.poses import (
    PoseSet,
    camera_table,
    load_reconstruction,
    reconstruction_files,
    write_camera_table,
)
from bimlabel_core.cameras.registration import Registration, registration_from_spec
from bimlabel_core.config.site import GPS_TOLERANCE_M, PoseSettings, RegistrationSpec
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.files.digests import file_digest
from bimlabel_core.files.parquet_tables import read_parquet
from bimlabel_core.files.photo_gps import GpsFix
from bimlabel_core.storage.photo_heads import PhotoFolder

POSES_VERSION = "1"
"""Bump when the same inputs would give other poses or another registration."""


def register_reconstruction(reconstruction_dir: str | Path, spec: RegistrationSpec,
                            ifc_path: str | Path | None = None,
                            photos: PhotoFolder | None = None) -> tuple[PoseSet, Registration]:
    """Poses of the reconstruction moved into the BIM frame (metres) by the site file's registration, its
    images named as the ``photos`` where they match by file name (cameras.photo_names); a GPS registration
    reads the photos' EXIF through ``photos.read_heads``."""
    return register_poses(load_reconstruction(reconstruction_dir), spec, ifc_path, photos)


def register_poses(poses: PoseSet, spec: RegistrationSpec, ifc_path: str | Path | None = None,
                   photos: PhotoFolder | None = None) -> tuple[PoseSet, Registration]:
    """:func:`register_reconstruction` of a reconstruction already read (its SfM-frame poses)."""
    if photos is not None:
        poses = renamed(poses, photo_name_map([i.name for i in poses.images], photos.names))
    ifc_file = None
    if spec.method in ("ifc_map_conversion", "gps"):
        if ifc_path is None:
            raise ValueError(f"registration {spec.method} needs an IFC file")
        from bimlabel_core.bim.ifc_model import open_ifc

        ifc_file = open_ifc(ifc_path)
    if spec.method == "gps":
        from bimlabel_core.cameras.gps_registration import gps_registration

        tolerance_m = GPS_TOLERANCE_M if spec.tolerance_m is None else spec.tolerance_m
        registration = gps_registration(poses, photo_fixes(poses, photos), ifc_file, tolerance_m)
    else:
        registration = registration_from_spec(spec, ifc_file=ifc_file)
    return poses.transformed(registration.world_from_sfm), registration


def photo_fixes(poses: PoseSet, photos: PhotoFolder | None) -> dict[str, GpsFix | None]:
    """Each posed photo's EXIF GPS fix (None: it has none, or its header cannot be read or parsed)."""
    from bimlabel_core.cameras.gps_registration import GPS_FORM
    from bimlabel_core.files.photo_gps import gps_from_head

    if photos is None or photos.read_heads is None:
        raise ValueError(f"registration {GPS_FORM} needs the photos, to read their EXIF")
    listed = set(photos.names)
    heads = photos.read_heads([image.name for image in poses.images if image.name in listed])
    fixes: dict[str, GpsFix | None] = {}
    for name, head in heads.items():
        if isinstance(head, str):  # not read (after retries): a registration from fewer photos would be kept
            raise ValueError(f"registration {GPS_FORM}: photo {name!r}: {head}")
        try:
            fixes[name] = gps_from_head(head)
        except ValueError:
            fixes[name] = None  # a broken EXIF: the photo counts as one without GPS
    return fixes


def registration_report(poses: PoseSet, registration: Registration) -> dict:
    """Residuals and counts a user needs to see where label error comes from."""
    rms = registration.rms_m
    named = registration.names  # each control point's (GPS: photo's) name, where the evidence has them
    return {
        "method": registration.method,
        "scale": float(registration.scale),
        "world_from_sfm": np.asarray(registration.world_from_sfm).round(9).tolist(),
        "residual_rms_m": None if rms is None or not np.isfinite(rms) else float(rms),
        "control_points": len(registration.residuals_m),
        "inliers": int(np.sum(registration.inliers)),
        "images": len(poses.images),
        "residuals_m": dict(zip(named, np.round(registration.residuals_m, 4).tolist(), strict=True)) if named else {},
        "outliers": [n for n, inlier in zip(named, registration.inliers, strict=True) if not inlier] if named else [],
        "skipped": [list(s) for s in poses.skipped],
        "sfm_reprojection_error_px": None if not np.isfinite(poses.mean_reprojection_error_px)
        else float(poses.mean_reprojection_error_px),
    }


def write_observation_cameras(poses: PoseSet, registration: Registration, folder: Path,
                              refinement: dict | None = None) -> tuple[Path, dict]:
    """cameras.parquet, points.parquet and point_views.parquet (the sparse points in the BIM frame and which
    photo sees which, cameras.point_table) and registration.json in folder; returns the camera table's path
    and the report."""
    folder.mkdir(parents=True, exist_ok=True)
    path = write_camera_table(camera_table(poses), folder / "cameras.parquet")
    write_point_table(poses, folder / POINT_TABLE_FILE)
    write_point_views(poses, folder / POINT_VIEWS_FILE)
    report = registration_report(poses, registration)
    if refinement is not None:  # world_from_sfm: what the poses were moved by, the refinement included
        report["refinement"] = refinement
        report["world_from_sfm"] = np.asarray(poses.world_from_sfm).round(9).tolist()
    text = json.dumps(report, indent=1, sort_keys=True)
    write_bytes_atomically(folder / "registration.json", (text + "\n").encode())
    return path, json.loads(text)  # as a rerun reads it back


def _site_file_form(spec: RegistrationSpec) -> str | dict[str, Any]:
    """The registration as the site file writes it ("identity", {"gcp": path}, {"world_from_sfm": rows},
    {"ifc_map_conversion": true}): the form the camera digest has always hashed, so that the caches of
    earlier runs stay valid."""
    if spec.method == "identity":
        return "identity"
    if spec.method == "gcp":
        return {"gcp": spec.gcp}
    if spec.method == "matrix":
        return {"world_from_sfm": [list(row) for row in spec.world_from_sfm]}
    if spec.method == "ifc_map_conversion":
        return {"ifc_map_conversion": True}
    if spec.method == "gps":
        return {"gps": "exif", "tolerance_m": spec.tolerance_m}
    raise ValueError(f"registration method {spec.method!r} is not known")


def observation_inputs_digest(reconstruction_dir: str | Path, spec: RegistrationSpec,
                              ifc_path: str | Path | None = None, photos: PhotoFolder | None = None) -> str:
    """SHA-256 over what an observation's poses depend on: the model files pycolmap reads (or the one file
    of another tool's reconstruction, with the photo names its images are matched to), the registration,
    the control point file or the IFC model that it names, and for a GPS registration the photos as listed
    (a changed photo may carry another position)."""
    files = reconstruction_files(reconstruction_dir)
    if spec.method == "gcp":
        files.append(Path(spec.gcp))
    if spec.method in ("ifc_map_conversion", "gps") and ifc_path is not None:
        files.append(Path(ifc_path))
    present = [f for f in files if f.is_file()]  # a missing one fails in the registration, by name
    form = {"spec": _site_file_form(spec), "missing": [str(f) for f in files if f not in present],
            "version": POSES_VERSION}
    if photos is not None and (spec.method == "gps" or Path(reconstruction_dir).is_file()):
        listed = sorted(zip(photos.names, photos.versions or [""] * len(photos.names), strict=True))
        form["photos"] = hashlib.sha256(json.dumps(listed if spec.method == "gps" else [n for n, _ in listed])
                                        .encode()).hexdigest()
    extra = json.dumps(form, sort_keys=True, default=str)
    return file_digest(present, extra)


def observation_cameras(reconstruction_dir: str | Path, spec: RegistrationSpec, ifc_path: str | Path | None,
                        folder: str | Path, photos: PhotoFolder | None = None, refine: str = PoseSettings.refine,
                        model_folder: str | Path | None = None) -> dict:
    """The observation's cameras.parquet and registration.json in folder, computed once per inputs.

    A rerun whose inputs hash as before reads the summary back instead of reading the reconstruction
    again. ``photos`` (the image folder's) name the images of a reconstruction that names them otherwise
    (cameras.photo_names), and give a GPS registration the photos' EXIF. ``refine = "icp"``
    ([poses] refine) refines the registration against the surface of the model in ``model_folder`` (the
    model cache's, bim.model_cache). Returns ``cameras`` (the table's
    path), ``images`` (posed image names, table order), ``skipped`` ([name, reason] pairs), ``method`` (of
    the registration), ``registration`` (the report of registration.json: residuals, scale, counts) and
    ``points`` (the path of points.parquet).
    """
    folder = Path(folder)
    digest = observation_inputs_digest(reconstruction_dir, spec, ifc_path, photos)
    if refine != "none":  # the model folder is named by the hash of the IFC files
        if model_folder is None:
            raise ValueError(f"[poses] refine = {refine!r} needs the model")
        digest = file_digest([], f"{digest}:{refine}:{Path(model_folder).name}")
    cameras, report, key = folder / "cameras.parquet", folder / "registration.json", folder / "cameras.digest"
    if key.is_file() and key.read_text().strip() == digest and cameras.is_file() and report.is_file() \
            and (folder / POINT_TABLE_FILE).is_file() and (folder / POINT_VIEWS_FILE).is_file():
        summary = json.loads(report.read_text())
        names = read_parquet(cameras, columns=["image_name"]).column("image_name").to_pylist()
        if photos is None or not photo_name_map(names, photos.names):  # a COLMAP folder's digest has no
            return {"cameras": str(cameras), "images": names, "skipped": summary["skipped"],  # listing
                    "method": summary["method"], "registration": summary, "points": str(folder / POINT_TABLE_FILE)}
    key.unlink(missing_ok=True)  # the outputs below are of new inputs until the digest says so
    poses, registration = register_reconstruction(reconstruction_dir, spec, ifc_path, photos)
    refinement = None
    if refine == "icp":
        from bimlabel_core.bim.model_cache import read_cached_model
        from bimlabel_core.cameras.pose_refinement import refine_registration

        model = read_cached_model(Path(model_folder))
        poses, refinement = refine_registration(poses, model.vertices_m, model.faces)
    elif refine != "none":
        raise ValueError(f"[poses] refine {refine!r} is not one of none, icp")
    path, summary = write_observation_cameras(poses, registration, folder, refinement)
    write_bytes_atomically(key, (digest + "\n").encode())
    return {"cameras": str(path), "images": [p.name for p in poses.images],
            "skipped": [list(s) for s in poses.skipped], "method": registration.method, "registration": summary,
            "points": str(folder / POINT_TABLE_FILE)}
