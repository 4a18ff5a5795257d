"""An observation's poses in the BIM frame: read the reconstruction, register it, report residuals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bimlabel_core.poses import PoseSet, camera_table, load_reconstruction, write_camera_table
from bimlabel_core.registration import Registration, registration_from_spec


def register_reconstruction(reconstruction_dir: str | Path, spec, base_dir: str | Path,
                            ifc_path: str | Path | None = None) -> tuple[PoseSet, Registration]:
    """Poses of the reconstruction moved into the BIM frame (metres) by the site file's registration."""
    poses = load_reconstruction(reconstruction_dir)
    ifc_file = None
    if isinstance(spec, dict) and spec.get("ifc_map_conversion"):
        if ifc_path is None:
            raise ValueError("registration ifc_map_conversion needs an IFC file")
        from bimlabel_core.ifc_model import open_ifc

        ifc_file = open_ifc(ifc_path)
    registration = registration_from_spec(spec, base_dir, ifc_file=ifc_file)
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


def write_observation_cameras(poses: PoseSet, registration: Registration, folder: Path) -> Path:
    """cameras.parquet and registration.json in folder; returns the camera table's path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = write_camera_table(camera_table(poses), folder / "cameras.parquet")
    text = json.dumps(registration_report(poses, registration), indent=1, sort_keys=True)
    tmp = folder / ".registration.json.tmp"
    tmp.write_text(text + "\n")
    tmp.replace(folder / "registration.json")
    return path
