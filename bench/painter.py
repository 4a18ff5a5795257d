"""The paper's renderer, for comparison: project each element, paint far to near (painter's algorithm).

Numpy + cv2.fillPoly, pinhole only, one depth per triangle (its mean): what Braun & Borrmann's
Algorithm 1 does. Not exact (painter's order fails for interpenetrating or long elements).
"""

from __future__ import annotations

import cv2
import numpy as np


def painter_render(vertices_m, faces, face_element, k_matrix, cam_from_world, width, height):
    rotation, t = cam_from_world[:, :3], cam_from_world[:, 3]
    cam = vertices_m.astype(np.float64) @ rotation.T + t
    tri = cam[faces]
    in_front = (tri[:, :, 2] > 0.05).all(axis=1)
    tri, elements = tri[in_front], face_element[in_front]
    pix = tri @ k_matrix.T
    pix = pix[:, :, :2] / pix[:, :, 2:3]
    depth = tri[:, :, 2].mean(axis=1)
    order = np.argsort(-depth, kind="stable")
    index = np.full((height, width), -1, np.int32)
    shift = 4
    scaled = np.round((pix - 0.5) * (1 << shift)).astype(np.int32)
    for f in order:
        cv2.fillPoly(index, [scaled[f]], int(elements[f]), lineType=cv2.LINE_8, shift=shift)
    return index
