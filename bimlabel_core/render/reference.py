"""The reference backend: one Embree ray per pixel centre, along the ray the lens model gives.

Slow and simple on purpose: the tests take it as the truth for the fast backends. Rays leave the camera
centre in the world frame with direction R^T (x, y, 1), so Embree's hit distance is the z-depth.
Depth ties follow the rule of depth_ties exactly: among the elements hit within the coincidence window
of the nearest hit (the coordinate noise along the ray) or, for copies of the nearest hit's element,
within the tie window (the tie tolerance along the ray), the best (lowest) priority wins, then the
nearest of that priority. The
coincident candidates are found by descending a binary tree of Embree scenes over the priority ranks
(built lazily, once per scene): a pixel goes to the better half whenever that half has a hit within
the window; each copy is cast on its own.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.camera_models import Camera, cam_from_img
from bimlabel_core.render.base import (
    DEFAULT_AMODAL_MARGIN,
    NEAR_M,
    Rendering,
    Scene,
    canvas_margin_px,
    check_renderable,
    pose_matrix,
    visible_counts,
)
from bimlabel_core.render.depth_ties import window_along_ray_m, window_cap_m

_DEVICE = None


def _embree_scene(vertices: np.ndarray, faces: np.ndarray):
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    global _DEVICE
    if _DEVICE is None:
        from embreex.rtcore import EmbreeDevice

        _DEVICE = EmbreeDevice()  # one device for all scenes: a device per scene exhausts threads
    scene = rtcore_scene.EmbreeScene(_DEVICE)
    mesh = TriangleMesh(scene, np.ascontiguousarray(vertices[faces], np.float32))
    return _Embree(scene, mesh)


class _Embree:
    """An Embree scene with the mesh it was built from, which must outlive it."""

    def __init__(self, scene, mesh):
        self.scene, self.mesh = scene, mesh

    def run(self, origins, directions, **kwargs):
        return self.scene.run(origins, directions, **kwargs)


def _pixel_rays(camera: Camera, margin_px: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """(rows * cols, 3) camera-frame directions (x, y, 1) of every canvas pixel centre (NaN: none)."""
    mx, my = margin_px
    cols = np.arange(camera.width + 2 * mx) - mx + 0.5
    rows = np.arange(camera.height + 2 * my) - my + 0.5
    uu, vv = np.meshgrid(cols, rows)
    xy = cam_from_img(camera, np.stack([uu.ravel(), vv.ravel()], axis=1))
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1), (len(rows), len(cols))


def _cast(scene, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(primitive id or -1, depth along the direction) per ray; NaN directions and hits nearer than
    NEAR_M (z) count as no hit."""
    ok = np.isfinite(directions).all(axis=1)
    prim = np.full(len(directions), -1, np.int64)
    depth = np.full(len(directions), np.inf)
    if ok.any():
        origins = np.broadcast_to(origin.astype(np.float32), (int(ok.sum()), 3)).copy()
        result = scene.run(origins, directions[ok].astype(np.float32), output=1, dists=None)
        hit = (result["geomID"] >= 0) & (result["tfar"] >= NEAR_M)
        prim[ok] = np.where(hit, result["primID"], -1)
        depth[ok] = np.where(hit, result["tfar"], np.inf)
    return prim, depth


class ReferenceRenderer:
    """One ray per pixel with Embree (embreex); scenes are built once, in the world frame."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.ranges = scene.element_ranges()
        self.vertices = scene.vertices_m.astype(np.float64)
        rank = scene.priorities()[scene.face_element]
        self._ranks, self._face_rank = np.unique(rank, return_inverse=True)
        self._order = np.argsort(self._face_rank, kind="stable")
        self._rank_start = np.searchsorted(self._face_rank[self._order], np.arange(len(self._ranks) + 1))
        self._nodes: dict[tuple[int, int], object] = {}
        self._element_scenes: dict[int, object] = {}
        a, b, c = (self.vertices[scene.faces[:, k]] for k in range(3))
        normal = np.cross(b - a, c - a)
        self._normal = normal / np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]
        self._plane = np.einsum("ij,ij->i", self._normal, a)  # unit normal . x of every point of the face
        self._priority = scene.priorities()
        groups = scene.groups()
        self._copies: dict[int, list[int]] = {}
        drawn = np.zeros(len(groups), bool)
        drawn[list(self.ranges)] = True
        for element in np.flatnonzero(drawn & (np.bincount(groups[drawn], minlength=len(groups))[groups] > 1)):
            self._copies.setdefault(int(groups[element]), []).append(int(element))
        self._group = groups

    def _node(self, lo: int, hi: int):
        """Embree scene of the faces whose priority rank index is in [lo, hi)."""
        if (lo, hi) not in self._nodes:
            faces = self._order[self._rank_start[lo]:self._rank_start[hi]]
            self._nodes[(lo, hi)] = (faces, _embree_scene(self.vertices, self.scene.faces[faces]))
        return self._nodes[(lo, hi)]

    def _world_rays(self, camera: Camera, cam_from_world, margin_px=(0, 0)):
        matrix = pose_matrix(cam_from_world)
        rotation = matrix[:, :3]
        centre = -rotation.T @ matrix[:, 3]
        directions, shape = _pixel_rays(camera, margin_px)
        return centre, directions @ rotation, shape  # rows of R^T d; |d_z| = 1 keeps depth = z

    def render(self, camera: Camera, cam_from_world: npt.ArrayLike, scratch=None,
               with_depth: bool = True) -> Rendering:
        """scratch and with_depth are not used: this backend allocates its own buffers."""
        check_renderable(camera)
        centre, directions, shape = self._world_rays(camera, cam_from_world)
        index = np.full(len(directions), -1, np.int64)
        depth = np.full(len(directions), np.inf)
        n_ranks = len(self._ranks)
        if n_ranks:
            all_faces, embree = self._node(0, n_ranks)
            prim, nearest = _cast(embree, centre, directions)
            hit = np.flatnonzero(prim >= 0)
            nearest_face = all_faces[prim[hit]]
            with np.errstate(divide="ignore"):
                inverse_distance = 1.0 / np.abs(self._normal[nearest_face] @ centre - self._plane[nearest_face])
            tie_m, noise_m = self.scene.tie_tolerance_m, self.scene.coordinate_noise_m
            cap = window_cap_m(tie_m, noise_m)
            limit = nearest.copy()
            limit[hit] += window_along_ray_m(nearest[hit], inverse_distance, noise_m, cap)
            copy_limit = nearest[hit] + window_along_ray_m(nearest[hit], inverse_distance, tie_m, cap)
            pending = [(0, n_ranks, hit)]
            while pending:
                lo, hi, pixels = pending.pop()
                if len(pixels) == 0:
                    continue
                faces, embree = self._node(lo, hi) if hi - lo == 1 else self._node(lo, (lo + hi) // 2)
                p, d = _cast(embree, centre, directions[pixels])
                inside = (p >= 0) & (d <= limit[pixels])
                if hi - lo == 1:
                    index[pixels[inside]] = self.scene.face_element[faces[p[inside]]]
                    depth[pixels[inside]] = d[inside]
                    continue
                mid = (lo + hi) // 2
                pending.append((lo, mid, pixels[inside]))
                pending.append((mid, hi, pixels[~inside]))
            self._copies_win(centre, directions, hit, self.scene.face_element[nearest_face], copy_limit, index, depth)
        index = index.astype(np.int32).reshape(shape)
        return Rendering(index, depth.reshape(shape).astype(np.float32), visible_counts(index))

    def _copies_win(self, centre, directions, pixels, nearest_element, copy_limit, index, depth) -> None:
        """In place: a pixel whose nearest hit is an element with copies goes to the copy of best
        priority (then the nearest) hit at or before copy_limit (the nearest hit's depth plus the tie
        tolerance along the ray), when it beats the winner so far."""
        for group, members in self._copies.items():
            at = np.flatnonzero(self._group[nearest_element] == group)
            for member in members:
                if len(at) == 0:
                    break
                p, d = _cast(self._element_scene(member), centre, directions[pixels[at]])
                shown = index[pixels[at]]
                better = (self._priority[member] < self._priority[shown]) | (
                    (self._priority[member] == self._priority[shown]) & (d < depth[pixels[at]]))
                take = (p >= 0) & (d <= copy_limit[at]) & better
                index[pixels[at[take]]] = member
                depth[pixels[at[take]]] = d[take]

    def _element_scene(self, element: int):
        """Embree scene of one element's faces (built once)."""
        if element not in self._element_scenes:
            start, end = self.ranges[element]
            self._element_scenes[element] = _embree_scene(self.vertices, self.scene.faces[start:end])
        return self._element_scenes[element]

    def full_silhouette_px(self, camera: Camera, cam_from_world: npt.ArrayLike, elements: list[int],
                           margin: float = DEFAULT_AMODAL_MARGIN) -> dict[int, int]:
        check_renderable(camera)
        centre, directions, _ = self._world_rays(camera, cam_from_world, canvas_margin_px(camera, margin))
        out = {}
        for element in elements:
            if element not in self.ranges:
                out[element] = 0
                continue
            prim, _ = _cast(self._element_scene(element), centre, directions)
            out[element] = int((prim >= 0).sum())
        return out
