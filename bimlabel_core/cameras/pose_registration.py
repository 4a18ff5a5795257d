"""An observation's poses in the BIM frame: read the reconstruction, register it, report residuals."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bimlabel_core.cameras.poses import (
    PoseSet,
    camera_table,
    load_reconstruction,
    reconstruction_files,
    write_camera_table,
)
from bimlabel_core.cameras.registration import Registration, registration_from_spec
from bimlabel_core.config.site import RegistrationSpec
from bimlabel_core.files.atomic_files import write_bytes_atomically
from bimlabel_core.files.digests import file_digest
from bimlabel_core.files.parquet_tables import read_parquet

POSES_VERSION = "1"
"""Bump when the same inputs would give other poses or another registration."""


def register_reconstruction(reconstruction_dir: str | Path, spec: RegistrationSpec,
                            ifc_path: str | Path | None = None) -> tuple[PoseSet, Registration]:
    """Poses of the reconstruction moved into the BIM frame (metres) by the site file's registration."""
    poses = load_reconstruction(reconstruction_dir)
    ifc_file = None
    if spec.method == "ifc_map_conversion":
        if ifc_path is None:
            raise ValueError("registration ifc_map_conversion needs an IFC file")
        from bimlabel_core.bim.ifc_model import open_ifc

        ifc_file = open_ifc(ifc_path)
    registration = registration_from_spec(spec, ifc_file=ifc_file)
    return poses.transformed(registration.world_from_sfm), registration


def registration_report(poses: PoseSet, registration: Registration) -> dict:
    """Residuals and counts a user needs to see where label error comes from."""
    rms = registration.rms_m
    return {
        "method": registration.method,
        "scale": float(registration.scale),
        "world_from_sfm": np.asarray(registration.world_from_sfm).round(9).tolist(),
        "residual_rms_m": None if rms is None or not np.isfinite(rms) else float(rms),
        "control_points": len(registration.residuals_m),
        "inliers": int(np.sum(registration.inliers)),
        "images": len(poses.images),
        "skipped": [list(s) for s in poses.skipped],
        "sfm_reprojection_error_px": None if not np.isfinite(poses.mean_reprojection_error_px)
        else float(poses.mean_reprojection_error_px),
    }


def write_observation_cameras(poses: PoseSet, registration: Registration, folder: Path) -> tuple[Path, dict]:
    """cameras.parquet and registration.json in folder; returns the camera table's path and the report."""
    folder.mkdir(parents=True, exist_ok=True)
    path = write_camera_table(camera_table(poses), folder / "cameras.parquet")
    report = registration_report(poses, registration)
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
    raise ValueError(f"registration method {spec.method!r} is not known")


def observation_inputs_digest(reconstruction_dir: str | Path, spec: RegistrationSpec,
                              ifc_path: str | Path | None = None) -> str:
    """SHA-256 over what an observation's poses depend on: the model files pycolmap reads, the
    registration, and the control point file or the IFC model that it names."""
    files = reconstruction_files(reconstruction_dir)
    if spec.method == "gcp":
        files.append(Path(spec.gcp))
    if spec.method == "ifc_map_conversion" and ifc_path is not None:
        files.append(Path(ifc_path))
    present = [f for f in files if f.is_file()]  # a missing one fails in the registration, by name
    extra = json.dumps({"spec": _site_file_form(spec), "missing": [str(f) for f in files if f not in present],
                        "version": POSES_VERSION}, sort_keys=True, default=str)
    return file_digest(present, extra)


def observation_cameras(reconstruction_dir: str | Path, spec: RegistrationSpec, ifc_path: str | Path | None,
                        folder: str | Path) -> dict:
    """The observation's cameras.parquet and registration.json in folder, computed once per inputs.

    A rerun whose inputs hash as before reads the summary back instead of reading the reconstruction
    again. Returns ``cameras`` (the table's path), ``images`` (posed image names, table order),
    ``skipped`` ([name, reason] pairs), ``method`` (of the registration) and ``registration`` (the
    report of registration.json: residuals, scale, counts).
    """
    folder = Path(folder)
    digest = observation_inputs_digest(reconstruction_dir, spec, ifc_path)
    cameras, report, key = folder / "cameras.parquet", folder / "registration.json", folder / "cameras.digest"
    if key.is_file() and key.read_text().strip() == digest and cameras.is_file() and report.is_file():
        summary = json.loads(report.read_text())
        names = read_parquet(cameras, columns=["image_name"]).column("image_name").to_pylist()
        return {"cameras": str(cameras), "images": names, "skipped": summary["skipped"],
                "method": summary["method"], "registration": summary}
    key.unlink(missing_ok=True)  # the outputs below are of new inputs until the digest says so
    poses, registration = register_reconstruction(reconstruction_dir, spec, ifc_path)
    path, summary = write_observation_cameras(poses, registration, folder)
    write_bytes_atomically(key, (digest + "\n").encode())
    return {"cameras": str(path), "images": [p.name for p in poses.images],
            "skipped": [list(s) for s in poses.skipped], "method": registration.method, "registration": summary}
