"""The paper's renderer, for comparison: project each element, paint far to near (painter's algorithm).

Numpy + cv2.fillPoly, pinhole only, one depth per triangle (its mean): what Braun & Borrmann's
Algorithm 1 does. Not exact (painter's order fails for interpenetrating or long elements).
"""

from __future__ import annotations

import cv2
import numpy as np


def _projected(vertices_m, faces, face_element, k_matrix, cam_from_world):
    """Triangles wholly in front of the camera: pixels (m, 3, 2), elements, far-to-near order."""
    rotation, t = cam_from_world[:, :3], cam_from_world[:, 3]
    tri = (vertices_m.astype(np.float64) @ rotation.T + t)[faces]
    in_front = (tri[:, :, 2] > 0.05).all(axis=1)
    tri, elements = tri[in_front], face_element[in_front]
    pix = tri @ k_matrix.T
    pix = pix[:, :, :2] / pix[:, :, 2:3]
    return pix, elements, np.argsort(-tri[:, :, 2].mean(axis=1), kind="stable")


def painter_render(vertices_m, faces, face_element, k_matrix, cam_from_world, width, height):
    pix, elements, order = _projected(vertices_m, faces, face_element, k_matrix, cam_from_world)
    index = np.full((height, width), -1, np.int32)
    shift = 4
    scaled = np.round((pix - 0.5) * (1 << shift)).astype(np.int32)
    for f in order:
        cv2.fillPoly(index, [scaled[f]], int(elements[f]), lineType=cv2.LINE_8, shift=shift)
    return index


def painter_numpy(vertices_m, faces, face_element, k_matrix, cam_from_world, width, height):
    """The same painter's order, each triangle filled with numpy (pixel-centre inside test over its
    box): the plain-numpy reference of the issue."""
    pix, elements, order = _projected(vertices_m, faces, face_element, k_matrix, cam_from_world)
    index = np.full((height, width), -1, np.int32)
    for f in order:
        p = pix[f]
        x0, y0 = np.maximum(np.floor(p.min(axis=0) - 0.5).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(p.max(axis=0) + 0.5).astype(int), [width, height])
        if x0 >= x1 or y0 >= y1:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
        (ax, ay), (bx, by), (cx, cy) = p
        d = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if d == 0:
            continue
        l1 = ((by - cy) * (xs - cx) + (cx - bx) * (ys - cy)) / d
        l2 = ((cy - ay) * (xs - cx) + (ax - cx) * (ys - cy)) / d
        inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        index[y0:y1, x0:x1][inside] = elements[f]
    return index
