"""Posed images matched to the photos an image folder holds, by file name.

COLMAP and OpenSfM name an image by its path relative to the photo folder, so the names match exactly. Other tools
name them otherwise: nerfstudio by the path relative to its ``transforms.json`` (``images/frame_00001.png``),
Metashape by a label that is often the file name without its extension (``DJI_0001``). A posed name that matches no
photo exactly is matched to the one photo whose path it ends with, or that ends with it, at a folder boundary; failing
that, to the one photo whose file name without its extension it is (or ends with, at a folder boundary). A name that
matches several photos, a photo that another name matches exactly, and a photo that two names match are left
unmatched (and those names reported missing).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import PurePosixPath

from bimlabel_core.cameras.poses import ImagePose, PoseSet


def photo_name_map(posed: Sequence[str], photos: Sequence[str]) -> dict[str, str]:
    """posed name -> photo name, for the posed names that match no photo exactly but one by file name."""
    exact = set(photos)
    taken = {name for name in posed if name in exact}
    by_suffix: dict[str, list[str]] = {}
    by_stem: dict[str, list[str]] = {}
    for photo in photos:
        parts = photo.split("/")
        for start in range(len(parts)):
            by_suffix.setdefault("/".join(parts[start:]), []).append(photo)
        stem = str(PurePosixPath(photo).with_suffix("")).split("/")
        for start in range(len(stem)):
            by_stem.setdefault("/".join(stem[start:]), []).append(photo)
    matched: dict[str, str] = {}
    for name in posed:
        if name in exact:
            continue
        parts = name.split("/")
        candidates = set(by_suffix.get(name, ()))  # the photo's path ends with the name
        candidates |= {"/".join(parts[start:]) for start in range(1, len(parts))} & exact  # the name ends with it
        if not candidates:
            candidates = set(by_stem.get(name, ()))
        if len(candidates) == 1:
            matched[name] = next(iter(candidates))
    claims: dict[str, int] = {}
    for photo in matched.values():
        claims[photo] = claims.get(photo, 0) + 1
    return {name: photo for name, photo in matched.items() if photo not in taken and claims[photo] == 1}


def renamed(poses: PoseSet, mapping: dict[str, str]) -> PoseSet:
    """The pose set with its images renamed by ``mapping`` (names it does not hold kept), sorted by name."""
    images = sorted((ImagePose(mapping.get(i.name, i.name), i.camera, i.cam_from_world) for i in poses.images),
                    key=lambda image: image.name)
    return PoseSet(tuple(images), poses.skipped, poses.points_sfm, poses.point_errors_px, poses.point_track_lengths,
                   poses.mean_reprojection_error_px, poses.world_from_sfm, poses.source,
                   {mapping.get(name, name): rows for name, rows in poses.point_views.items()})
