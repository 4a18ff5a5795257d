"""Poses of an observation in the BIM frame (thin wrapper over bimlabel_core.pose_registration)."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.pose_registration import register_reconstruction, write_observation_cameras


@task(cache_policy=NO_CACHE, task_run_name="poses-{date}")
def observation_cameras(reconstruction: str, spec, base_dir: str, ifc_path: str, folder: str,
                        date: str) -> dict:
    poses, registration = register_reconstruction(reconstruction, spec, base_dir, ifc_path)
    path = write_observation_cameras(poses, registration, Path(folder))
    get_run_logger().info("%s: %d posed images, %d skipped, registration %s", date, len(poses.images),
                          len(poses.skipped), registration.method)
    return {"cameras": str(path), "images": [p.name for p in poses.images],
            "skipped": [list(s) for s in poses.skipped]}
