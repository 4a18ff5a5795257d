"""Poses of an observation in the BIM frame (thin wrapper over bimlabel_core.cameras.pose_registration)."""

from __future__ import annotations

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from bimlabel_core.cameras.pose_registration import observation_cameras as register_observation
from bimlabel_core.config.site import RegistrationSpec, Site
from bimlabel_core.storage.photo_heads import PhotoFolder
from bimlabel_core.storage.photo_heads import photo_folder as listed_folder
from bimlabel_core.storage.photos import RemoteFile


def photo_folder(images: str, photos: list[RemoteFile], site: Site) -> PhotoFolder:
    """The observation's listed photos, their first bytes read from where they lie (a GPS registration's
    EXIF) through this process's transfer gates."""
    from bimlabel_core.storage.options import storage_options_for
    from tasks.fetch import transfer_gates

    return listed_folder(images, photos, storage_options_for(images, site), gates=transfer_gates())


@task(cache_policy=NO_CACHE, task_run_name="poses-{date}")
def observation_cameras(reconstruction: str, registration: RegistrationSpec, ifc_path: str, folder: str,
                        date: str, images: str, photos: list[RemoteFile], site: Site, model_folder: str) -> dict:
    """The observation's camera table (computed once per inputs): ``cameras`` (its path), ``images``
    (posed photo names, matched to the listed ``photos`` by file name), ``skipped`` and ``registration``
    (the residual report) and ``points`` (the point table's path)."""
    summary = register_observation(reconstruction, registration, ifc_path, folder, photo_folder(images, photos, site),
                                   site.poses.refine, model_folder)
    get_run_logger().info("%s: %d posed images, %d skipped, registration %s", date, len(summary["images"]),
                          len(summary["skipped"]), summary["method"])
    refinement = summary["registration"].get("refinement")
    if refinement is not None:
        get_run_logger().info("%s: registration refinement %s: %s", date,
                              "applied" if refinement["applied"] else "not applied", refinement["reason"])
    return {key: summary[key] for key in ("cameras", "images", "skipped", "registration", "points")}
