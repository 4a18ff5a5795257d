"""Poses of an observation in the BIM frame (thin wrapper over bimlabel_core.cameras.pose_registration)."""

from __future__ import annotations

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.cameras.pose_registration import observation_cameras as register_observation
from bimlabel_core.config.site import RegistrationSpec


@task(cache_policy=NO_CACHE, task_run_name="poses-{date}")
def observation_cameras(reconstruction: str, registration: RegistrationSpec, ifc_path: str, folder: str,
                        date: str) -> dict:
    """The observation's camera table (computed once per inputs): ``cameras`` (its path), ``images``
    (posed photo names), ``skipped`` and ``registration`` (the residual report)."""
    summary = register_observation(reconstruction, registration, ifc_path, folder)
    get_run_logger().info("%s: %d posed images, %d skipped, registration %s", date, len(summary["images"]),
                          len(summary["skipped"]), summary["method"])
    return {key: summary[key] for key in ("cameras", "images", "skipped", "registration")}
