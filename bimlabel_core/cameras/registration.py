"""world_from_sfm: similarities from control points, a given matrix, IfcMapConversion, and ICP."""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from bimlabel_core.config.site import RegistrationSpec
from bimlabel_core.geometry.similarity import MatrixType, decompose_similarity, similarity_matrix, transform_points

if TYPE_CHECKING:
    import ifcopenshell


GCP_COLUMNS = ("name", "x_sfm", "y_sfm", "z_sfm", "x_world", "y_world", "z_world")
"""Columns a control-point file (the contract's ``gcp.csv``) must have; others are ignored."""


@dataclass(frozen=True, eq=False)
class Registration:
    """A similarity taking SfM coordinates to the BIM frame, and how well it fits its evidence."""

    world_from_sfm: MatrixType
    """(4, 4) float64 ``[[s R, t], [0, 1]]``: ``X_world = s R X_sfm + t``, world in metres."""
    scale: float
    """s: world metres per SfM unit."""
    inliers: npt.NDArray[np.bool_]
    """(n,) bool: the control points (or ICP points) of the final fit; empty without evidence."""
    residuals_m: MatrixType
    """(n,) float64, m: distance of each mapped point to its target (control point or mesh)."""
    rms_m: float
    """Root mean square of ``residuals_m`` over the inliers, m; nan without evidence."""
    names: tuple[str, ...] = ()
    """Control point names aligned with ``inliers``, when known."""
    method: str = "matrix"
    """'identity', 'matrix', 'gcp', 'ifc_map_conversion' or 'icp'."""


def _without_evidence(world_from_sfm: MatrixType, method: str) -> Registration:
    scale, _, _ = decompose_similarity(world_from_sfm)
    return Registration(world_from_sfm, scale, np.zeros(0, bool), np.zeros(0), math.nan, (), method)


def _point_pairs(src: npt.ArrayLike, dst: npt.ArrayLike) -> tuple[MatrixType, MatrixType]:
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"expected two (n, 3) point arrays of equal shape, got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("point arrays contain non-finite values")
    if len(src) < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {len(src)}")
    return src, dst


def similarity_from_points(
    src: npt.ArrayLike, dst: npt.ArrayLike, with_scale: bool = True, min_spread_ratio: float = 1e-3
) -> MatrixType:
    """Least-squares similarity ``dst ~ s R src + t`` in closed form (Umeyama 1991).

    Parameters
    ----------
    src, dst : (n, 3) float
        Corresponding points, n >= 3 (e.g. SfM units and world metres).
    with_scale : bool
        Estimate s; with False, s = 1 (rigid).
    min_spread_ratio : float
        Points whose centred second singular value is below this share of the first are collinear.

    Returns
    -------
    (4, 4) float64
        dst_from_src. ValueError for fewer than 3 pairs, bad shapes or values, collinear points.
    """
    src, dst = _point_pairs(src, dst)
    for points, which in ((src, "source"), (dst, "target")):
        sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
        if sv[0] <= 0.0 or sv[1] < min_spread_ratio * sv[0]:
            raise ValueError(f"{which} points are (nearly) collinear or coincident: no unique similarity")
    mean_src, mean_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    u, sv, vt = np.linalg.svd(dst_c.T @ src_c / len(src))
    signs = np.array([1.0, 1.0, -1.0 if np.linalg.det(u) * np.linalg.det(vt) < 0 else 1.0])
    rotation = u @ np.diag(signs) @ vt
    scale = float(sv @ signs / (src_c**2).sum(axis=1).mean()) if with_scale else 1.0
    return similarity_matrix(scale, rotation, mean_dst - scale * rotation @ mean_src)


def _rms(values: MatrixType) -> float:
    return float(np.sqrt(np.mean(values**2))) if len(values) else math.nan


def similarity_ransac(
    src: npt.ArrayLike,
    dst: npt.ArrayLike,
    threshold_m: float = 0.1,
    iterations: int = 1000,
    seed: int = 0,
    names: Sequence[str] = (),
    with_scale: bool = True,
) -> Registration:
    """Robust similarity from point pairs: RANSAC over 3-point samples, then refits on the inliers.

    When there are at most ``iterations`` 3-point subsets, all are tried in order; else ``iterations``
    random ones from ``numpy.random.default_rng(seed)``. Ties in inlier count go to the lower RMS.

    Parameters
    ----------
    src, dst : (n, 3) float
        SfM points and their world positions, m.
    threshold_m : float
        Inlier distance in the world, m.
    iterations, seed : int
        Number of random minimal samples and the sampler's seed.
    names : sequence of str
        Optional point names, copied into the result.

    Returns
    -------
    Registration
        ``method='gcp'``, residuals of every pair; ValueError for fewer than 3 pairs or when no
        similarity brings 3 pairs within ``threshold_m``.
    """
    src, dst = _point_pairs(src, dst)
    n = len(src)
    if names and len(names) != n:
        raise ValueError(f"{len(names)} names for {n} point pairs")
    if math.comb(n, 3) <= iterations:
        samples = np.array(list(itertools.combinations(range(n), 3)))
    else:
        rng = np.random.default_rng(seed)
        samples = np.array([rng.choice(n, size=3, replace=False) for _ in range(iterations)])
    best, best_rms = np.zeros(n, bool), math.inf
    for sample in samples:
        try:
            model = similarity_from_points(src[sample], dst[sample], with_scale)
        except ValueError:  # a collinear sample: try the next
            continue
        residuals = np.linalg.norm(transform_points(model, src) - dst, axis=1)
        inliers = residuals < threshold_m
        rms = _rms(residuals[inliers])
        if inliers.sum() > best.sum() or (inliers.sum() == best.sum() and rms < best_rms):
            best, best_rms = inliers, rms
    if best.sum() < 3:
        raise ValueError(f"no similarity brings 3 of {n} control points within {threshold_m} m")
    inliers = best
    for _ in range(10):  # refit until the inlier set is stable
        model = similarity_from_points(src[inliers], dst[inliers], with_scale)
        residuals = np.linalg.norm(transform_points(model, src) - dst, axis=1)
        refit = residuals < threshold_m
        if refit.sum() < 3 or np.array_equal(refit, inliers):
            break
        inliers = refit
    scale, _, _ = decompose_similarity(model)
    return Registration(model, scale, inliers, residuals, _rms(residuals[inliers]), tuple(names), "gcp")


def read_gcp_csv(path: str | PathLike[str]) -> tuple[tuple[str, ...], MatrixType, MatrixType]:
    """Read control points from ``name,x_sfm,y_sfm,z_sfm,x_world,y_world,z_world`` (world in m).

    Returns
    -------
    names : tuple of str
        Unique, one per row.
    points_sfm, points_world : (n, 3) float64
        SfM coordinates and BIM-frame coordinates, m.

    Raises
    ------
    ValueError
        A missing file or column, an empty or repeated name, a value that is not a finite number, or
        no rows; the message names the file and the line.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: control point file does not exist")
    names: list[str] = []
    rows: list[list[float]] = []
    with path.open(newline="", encoding="utf-8-sig") as handle:
        reader = csv.DictReader(handle)
        reader.fieldnames = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in GCP_COLUMNS if c not in reader.fieldnames]
        if missing:
            raise ValueError(f"{path}, line 1: missing column(s) {missing}; expected {list(GCP_COLUMNS)}")
        for record in reader:
            line, name = reader.line_num, (record["name"] or "").strip()
            if not name or name in names:
                problem = f"duplicate name {name!r}" if name else "empty name"
                raise ValueError(f"{path}, line {line}: {problem}")
            values = []
            for column in GCP_COLUMNS[1:]:
                text = (record[column] or "").strip()
                try:
                    values.append(float(text))
                except ValueError:
                    raise ValueError(f"{path}, line {line}: {column} = {text!r} is not a number") from None
                if not math.isfinite(values[-1]):
                    raise ValueError(f"{path}, line {line}: {column} = {text!r} is not finite")
            names.append(name)
            rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no control points")
    table = np.array(rows, dtype=np.float64)
    return tuple(names), table[:, :3].copy(), table[:, 3:].copy()


def _conversion_matrix(conversion: Any, ifc_unit_m: float, label: str) -> MatrixType:
    """map_from_ifc_m (4, 4) of one IfcMapConversion(Scaled); see :func:`map_from_ifc`."""
    import ifcopenshell.util.placement
    import ifcopenshell.util.unit

    where = f"{label}: {conversion.is_a()} #{conversion.id()}"
    map_unit = getattr(conversion.TargetCRS, "MapUnit", None)
    map_unit_m = float(ifcopenshell.util.unit.get_unit_scale(map_unit)) if map_unit else ifc_unit_m
    unit_ratio = ifc_unit_m / map_unit_m
    scale = unit_ratio if conversion.Scale is None else float(conversion.Scale)
    if not (scale > 0.0 and abs(scale / unit_ratio - 1.0) <= 0.1):
        raise ValueError(
            f"{where}: Scale {scale:g} does not convert the project length unit ({ifc_unit_m:g} m) to the "
            f"map unit ({map_unit_m:g} m); expected about {unit_ratio:g}"
        )
    factors = [1.0, 1.0, 1.0]
    if conversion.is_a("IfcMapConversionScaled"):
        factors = [float(conversion.FactorX), float(conversion.FactorY), float(conversion.FactorZ)]
        if min(factors) <= 0.0:
            raise ValueError(f"{where}: factors {factors} must be positive")
    source = conversion.SourceCRS
    wcs = getattr(source, "WorldCoordinateSystem", None)
    if wcs is not None and not np.allclose(ifcopenshell.util.placement.get_axis2placement(wcs), np.eye(4)):
        raise ValueError(f"{where}: context #{source.id()} has a non-identity WorldCoordinateSystem")
    abscissa, ordinate = float(conversion.XAxisAbscissa or 0.0), float(conversion.XAxisOrdinate or 0.0)
    theta = math.atan2(ordinate, abscissa) if abscissa or ordinate else 0.0  # both omitted: no rotation
    cos, sin = math.cos(theta), math.sin(theta)
    offset_map_units = np.array([conversion.Eastings, conversion.Northings, conversion.OrthogonalHeight])
    # The unit change: p_ifc_m / ifc_unit_m is in project units; map units * map_unit_m are metres.
    linear = np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]]) @ np.diag(factors)
    matrix = np.eye(4)
    matrix[:3, :3] = linear * (scale * map_unit_m / ifc_unit_m)
    matrix[:3, 3] = offset_map_units * map_unit_m
    return matrix


def map_from_ifc(ifc_file: ifcopenshell.file) -> MatrixType:
    """The model's IfcMapConversion as a transform from IFC metres to map metres.

    As IFC 4.3 defines IfcMapConversion (and IfcMapConversionScaled, IFC4X3_ADD2), a point p of the
    engineering CRS in project length units maps to ``R(theta) F Scale p + (Eastings, Northings,
    OrthogonalHeight)`` in map units, ``theta = atan2(XAxisOrdinate, XAxisAbscissa)`` anticlockwise
    about z, F = diag(FactorX, FactorY, FactorZ) or I. The map unit is IfcProjectedCRS.MapUnit, else
    the project length unit (as the schema says). Choices made here:

    - Scale converts project length units to map units ("one scale ... to convert units", IFC 4.3).
      When omitted it is derived from the units: 1.0 when they agree (the schema's default), 0.001
      for a millimetre model on a metre map (what such files mean). A Scale more than 10 % away from
      that unit ratio is refused as inconsistent rather than trusted.
    - Eastings, Northings and OrthogonalHeight are in map units (as IfcOpenShell reads them).
    - The source context's WorldCoordinateSystem must be the identity.

    Parameters
    ----------
    ifc_file : ifcopenshell.file
        An IFC4 or IFC4X3 model; several IfcMapConversions must agree.

    Returns
    -------
    (4, 4) float64
        map_from_ifc_m, a similarity unless an IfcMapConversionScaled has unequal factors. ValueError
        for IFC2X3, no or conflicting IfcMapConversions, a bad Scale or factor, a non-identity WCS.
    """
    import ifcopenshell.util.unit

    model, name = ifc_file, ifc_file.header.file_name.name  # the name the authoring tool wrote
    label = f"IFC model {name!r}" if name and name != "/dev/null" else f"{model.schema} model"
    if model.schema == "IFC2X3":
        raise ValueError(f"{label}: IFC2X3 has no IfcMapConversion (ePSet_MapConversion is not supported)")
    conversions = model.by_type("IfcMapConversion")
    if not conversions:
        raise ValueError(f"{label}: no IfcMapConversion; the model is not georeferenced")
    ifc_unit_m = float(ifcopenshell.util.unit.calculate_unit_scale(model))
    matrices = [_conversion_matrix(c, ifc_unit_m, label) for c in conversions]
    for matrix, conversion in zip(matrices[1:], conversions[1:], strict=True):
        if not np.allclose(matrix, matrices[0], rtol=1e-9, atol=1e-6):
            first = conversions[0].id()
            raise ValueError(f"{label}: IfcMapConversion #{conversion.id()} disagrees with #{first}")
    return matrices[0]


def world_from_map(ifc_file: ifcopenshell.file) -> MatrixType:
    """(4, 4) float64 inverse of :func:`map_from_ifc`: map metres -> the IFC frame in metres."""
    return np.linalg.inv(map_from_ifc(ifc_file))


IFC_MAP_CONVERSION_FORM = "{'ifc_map_conversion': True}"
"""How errors of an IfcMapConversion registration name it: its site-file form."""


def registration_from_spec(
    spec: RegistrationSpec,
    ifc_file: ifcopenshell.file | None = None,
    threshold_m: float = 0.1,
    iterations: int = 1000,
    seed: int = 0,
) -> Registration:
    """Resolve an observation's ``registration`` (the site file's, parsed by bimlabel_core.config.site).

    Parameters
    ----------
    spec : RegistrationSpec
        'identity'; 'matrix' (its world_from_sfm, re-orthonormalised); 'gcp' (RANSAC over the control
        points of its file); 'ifc_map_conversion' (the reconstruction is in map coordinates, metres,
        so world_from_sfm = :func:`world_from_map`).
    ifc_file : ifcopenshell.file, optional
        The model, needed for 'ifc_map_conversion'.
    threshold_m, iterations, seed
        For :func:`similarity_ransac` on control points.

    Returns
    -------
    Registration
        ValueError for an unreadable control-point file, a fit that fails, or a map conversion that is
        not a similarity.
    """
    if spec.method == "identity":
        return _without_evidence(np.eye(4), "identity")
    if spec.method == "matrix":
        scale, rotation, translation = decompose_similarity(spec.world_from_sfm, what="registration world_from_sfm")
        return _without_evidence(similarity_matrix(scale, rotation, translation), "matrix")
    if spec.method == "gcp":
        names, points_sfm, points_world = read_gcp_csv(spec.gcp)
        return similarity_ransac(points_sfm, points_world, threshold_m, iterations, seed, names)
    if spec.method == "ifc_map_conversion":
        if ifc_file is None:
            raise ValueError(f"registration {IFC_MAP_CONVERSION_FORM} needs the IFC model, none was given")
        matrix = world_from_map(ifc_file)
        decompose_similarity(matrix, what=f"registration {IFC_MAP_CONVERSION_FORM} (IfcMapConversionScaled factors)")
        return _without_evidence(matrix, "ifc_map_conversion")
    raise ValueError(f"registration method {spec.method!r} is not known")


def _surface_samples(triangles: MatrixType, samples_per_m2: float) -> tuple[Any, npt.NDArray[np.int64]]:
    """A cKDTree over every triangle centroid plus random surface samples (seed 0), and their faces."""
    from scipy.spatial import cKDTree

    edges = triangles[:, 1:] - triangles[:, :1]
    areas = 0.5 * np.linalg.norm(np.cross(edges[:, 0], edges[:, 1]), axis=1)
    count = int(min(2_000_000, math.ceil(areas.sum() * samples_per_m2))) if areas.sum() > 0 else 0
    rng = np.random.default_rng(0)
    faces = rng.choice(len(triangles), size=count, p=areas / areas.sum()) if count else np.zeros(0, int)
    samples = np.einsum("ij,ijk->ik", rng.dirichlet(np.ones(3), size=count), triangles[faces])
    sample_faces = np.concatenate([np.arange(len(triangles)), faces]).astype(np.int64)
    return cKDTree(np.vstack([triangles.mean(axis=1), samples])), sample_faces


def _closest_points(
    points: MatrixType, triangles: MatrixType, index: tuple[Any, npt.NDArray[np.int64]], candidates: int = 8
) -> tuple[MatrixType, MatrixType, npt.NDArray[np.int64]]:
    """Closest surface point, distance and face of (n, 3) points: the exact point-triangle closest
    point over the triangles of the ``candidates`` nearest samples of ``index`` (see _surface_samples).
    """
    import trimesh

    tree, sample_faces = index
    k = min(candidates, len(sample_faces))
    faces = sample_faces[np.asarray(tree.query(points, k=k)[1]).reshape(len(points), k)]
    repeated = np.repeat(points, k, axis=0)
    closest = trimesh.triangles.closest_point(triangles[faces.ravel()], repeated)
    distance = np.linalg.norm(closest - repeated, axis=1).reshape(len(points), k)
    best, rows = distance.argmin(axis=1), np.arange(len(points))
    return closest.reshape(len(points), k, 3)[rows, best], distance[rows, best], faces[rows, best]


def _point_to_plane_step(
    points: MatrixType, targets: MatrixType, normals: MatrixType, with_scale: bool
) -> MatrixType:
    """One Gauss-Newton similarity step for sum((n . (x' - q))^2), (4, 4) float64.

    Linearised about the identity, scale and rotation about the centroid c:
    ``x' = c + (1 + ds) (I + [w]x) (p - c) + t``; the step is then made an exact similarity.
    """
    centroid = points.mean(axis=0)
    centred = points - centroid
    columns = [np.cross(centred, normals), normals]
    if with_scale:
        columns.append(np.einsum("ij,ij->i", normals, centred)[:, None])
    residual = np.einsum("ij,ij->i", normals, targets - points)
    x = np.linalg.lstsq(np.hstack(columns), residual, rcond=None)[0]
    from scipy.spatial.transform import Rotation  # scipy.spatial is slow to import: only here

    rotation = Rotation.from_rotvec(x[:3]).as_matrix()
    scale = 1.0 + x[6] if with_scale else 1.0
    return similarity_matrix(scale, rotation, centroid + x[3:6] - scale * rotation @ centroid)


def refine_icp(
    points_sfm_in_world: npt.ArrayLike,
    mesh_vertices: npt.ArrayLike,
    mesh_faces: npt.ArrayLike,
    world_from_sfm: npt.ArrayLike,
    trim_fraction: float = 0.2,
    iterations: int = 30,
    with_scale: bool = True,
    tolerance: float = 1e-9,
) -> Registration:
    """Refine a registration by trimmed point-to-plane ICP of SfM points against the BIM surface.

    Each iteration takes every point's closest mesh point, drops the ``trim_fraction`` farthest, and
    makes a similarity step on the point-to-plane distances of the rest (converges far faster than
    point-to-point on flat walls); it stops once a step moves no point by more than ``tolerance``
    times the points' extent.

    Parameters
    ----------
    points_sfm_in_world : (n, 3) float, m
        SfM points already mapped into the world with ``world_from_sfm``, n >= 7.
    mesh_vertices, mesh_faces : (m, 3) float, m and (k, 3) int
        The BIM surface in the world.
    world_from_sfm : (4, 4) float
        The registration that produced ``points_sfm_in_world``.
    trim_fraction : float
        Share of points, by distance, left out of each fit; in [0, 1).

    Returns
    -------
    Registration
        ``world_from_sfm = correction @ world_from_sfm``; point-to-mesh residuals after the
        correction, m; inliers are the points of the last fit; ``method='icp'``.
    """
    points = np.asarray(points_sfm_in_world, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 7 or not np.all(np.isfinite(points)):
        raise ValueError(f"ICP needs finite (n, 3) points with n >= 7, got shape {points.shape}")
    if not 0.0 <= trim_fraction < 1.0:
        raise ValueError(f"trim_fraction must be in [0, 1), got {trim_fraction}")
    initial = np.asarray(world_from_sfm, dtype=np.float64)
    decompose_similarity(initial)
    triangles = np.asarray(mesh_vertices, np.float64)[np.asarray(mesh_faces, np.int64).reshape(-1, 3)]
    if len(triangles) == 0:
        raise ValueError("ICP needs a mesh with at least one triangle")
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, lengths, out=np.zeros_like(normals), where=lengths > 0)  # degenerate: 0
    index = _surface_samples(triangles, 400.0)
    keep = max(7, int(math.ceil(len(points) * (1.0 - trim_fraction))))
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    correction, inliers = np.eye(4), np.ones(len(points), bool)
    for _ in range(iterations):
        moved = transform_points(correction, points)
        closest, distance, face = _closest_points(moved, triangles, index)
        inliers = np.zeros(len(points), bool)
        inliers[np.argsort(distance, kind="stable")[:keep]] = True
        step = _point_to_plane_step(moved[inliers], closest[inliers], normals[face[inliers]], with_scale)
        correction = step @ correction
        if np.abs(transform_points(step, moved) - moved).max() <= tolerance * extent:
            break
    _, distance, _ = _closest_points(transform_points(correction, points), triangles, index)
    refined = correction @ initial
    scale, _, _ = decompose_similarity(refined)
    return Registration(refined, scale, inliers, distance, _rms(distance[inliers]), (), "icp")
