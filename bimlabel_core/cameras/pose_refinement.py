"""``[poses] refine = "icp"``: an observation's registration refined against the BIM surface.

The reconstruction's reliable points (seen by 3 or more photos, at most 2 px reprojection error) are
moved into the BIM frame by the registration. Those within NEAR_M of the model's surface are fitted to
it by point-to-plane ICP (cameras.registration.refine_icp, the farthest TRIM_FRACTION left out of each
step), twice, the second time from the points near the surface after the first; a rigid fit, as a
registration error of a few centimetres is a shift and a turn. The points far from the surface (the
ground, occluders, what the model does not hold) never pull. The correction is applied to every pose only where it
is small (a registration error, not another fit: at most MAX_SHIFT_M at any point, MAX_TURN_DEG,
MAX_SCALE_CHANGE) and brings the kept points closer to the surface by at least MIN_GAIN; otherwise the
registration stays as it is. Either way the report says why.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.poses import PoseSet
from bimlabel_core.geometry.similarity import decompose_similarity, transform_points

MIN_TRACK_LENGTH, MAX_ERROR_PX = 3, 2.0
"""The points the fit uses."""
MIN_POINTS = 50
NEAR_M = (0.25, 0.1)
"""The points of the first and the second fit: this close to the surface before it, metres."""
TRIM_FRACTION = 0.1
MAX_SHIFT_M = 0.25
"""The correction moves no point of the cloud by more than this, metres ..."""
MAX_TURN_DEG = 1.5
MAX_SCALE_CHANGE = 0.02
MIN_GAIN = 0.1
"""... and must lower the median distance of the points near the surface to it by at least this share ..."""
MIN_MEDIAN_M = 0.002
"""... from more than this: a registration whose points lie this close to the surface is kept."""


def refine_registration(poses: PoseSet, vertices_m: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[PoseSet, dict]:
    """(poses, report): the poses moved by the ICP correction where it is applied, else unchanged.

    poses: registered (their points in the BIM frame, metres); vertices_m, faces: the BIM surface.
    The report: ``applied``, ``reason``, ``points``, ``median_distance_m`` before and after, and the
    correction (``shift_m``: the largest move of a point, ``turn_deg``, ``scale``, ``world_from_world``).
    """
    from bimlabel_core.cameras.registration import refine_icp

    errors = np.asarray(poses.point_errors_px, np.float64)
    keep = (np.asarray(poses.point_track_lengths) >= MIN_TRACK_LENGTH) & ~(errors > MAX_ERROR_PX)
    points = poses.points_world[keep]
    report: dict = {"method": "icp", "applied": False, "points": int(len(points))}
    if len(points) < MIN_POINTS:
        report["reason"] = f"{len(points)} reliable points, fewer than {MIN_POINTS}"
        return poses, report
    def distances(correction: np.ndarray) -> np.ndarray:
        return refine_icp(transform_points(correction, points), vertices_m, faces, np.eye(4), 0.0,
                          iterations=0).residuals_m

    start = distances(np.eye(4))
    correction = np.eye(4)
    for near_m in NEAR_M:
        near = distances(correction) <= near_m if near_m != NEAR_M[0] else start <= near_m
        if near.sum() < MIN_POINTS:
            report["reason"] = f"{int(near.sum())} points lie within {near_m} m of the surface, fewer than {MIN_POINTS}"
            return poses, report
        step = refine_icp(transform_points(correction, points[near]), vertices_m, faces, np.eye(4), TRIM_FRACTION,
                          with_scale=False)
        correction = step.world_from_sfm @ correction
    scale, rotation, _ = decompose_similarity(correction)
    shift = float(np.linalg.norm(transform_points(correction, points) - points, axis=1).max())
    turn = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))
    near = start <= NEAR_M[0]  # the same points before and after
    median_before = float(np.median(start[near]))
    median_after = float(np.median(distances(correction)[near]))
    report["points_near_surface"] = int(near.sum())
    report.update({"median_distance_m": {"before": round(median_before, 5), "after": round(median_after, 5)},
                   "shift_m": round(shift, 4), "turn_deg": round(turn, 4), "scale": round(float(scale), 6),
                   "world_from_world": np.asarray(correction).round(9).tolist()})
    if shift > MAX_SHIFT_M or turn > MAX_TURN_DEG or abs(scale - 1) > MAX_SCALE_CHANGE:
        report["reason"] = (f"the correction is too large to be a registration error (moves a point {shift:.3f} m, "
                            f"turns {turn:.2f} deg, scales {scale:.4f}; at most {MAX_SHIFT_M} m, {MAX_TURN_DEG} deg, "
                            f"{MAX_SCALE_CHANGE:.0%})")
        return poses, report
    if not median_after <= (1 - MIN_GAIN) * median_before or median_before <= MIN_MEDIAN_M:
        report["reason"] = (f"it brings the points no closer to the surface (median {median_before:.4f} m -> "
                            f"{median_after:.4f} m; it needs {MIN_GAIN:.0%} less, from more than {MIN_MEDIAN_M} m)")
        return poses, report
    report.update({"applied": True, "reason": "the points lie closer to the BIM surface"})
    return poses.transformed(correction), report
