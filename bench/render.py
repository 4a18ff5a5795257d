"""Render and label benchmarks: the default backend beside the opengl backend, the paper's painter and
per-pixel Embree."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

from bench.common import median_time, peak_rss_mb, write_result
from bench.painter import painter_numpy, painter_render
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.labels.element_labels import extract_labels
from bimlabel_core.render.base import Scene, get_renderer
from bimlabel_core.synth.trajectory import look_at


def _box(lo, hi, divisions: int):
    """Triangles of an axis-aligned box, each face split into divisions x divisions quads."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    verts, faces = [], []
    for axis in range(3):
        for side in (0, 1):
            u_axis, v_axis = [a for a in range(3) if a != axis]
            g = np.linspace(0, 1, divisions + 1)
            uu, vv = np.meshgrid(g, g, indexing="ij")
            p = np.empty(uu.shape + (3,))
            p[..., axis] = hi[axis] if side else lo[axis]
            p[..., u_axis] = lo[u_axis] + uu * (hi[u_axis] - lo[u_axis])
            p[..., v_axis] = lo[v_axis] + vv * (hi[v_axis] - lo[v_axis])
            base = sum(len(v) for v in verts)
            verts.append(p.reshape(-1, 3))
            idx = np.arange((divisions + 1) ** 2).reshape(divisions + 1, divisions + 1) + base
            a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            faces.append(np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3))
    return np.concatenate(verts), np.concatenate(faces)


def frame_scene(target_triangles: int) -> Scene:
    """A 6-storey concrete frame (columns, slabs, walls) of about target_triangles triangles."""
    boxes = []
    for level in range(6):
        z = level * 3.2
        boxes.append(((0, 0, z - 0.25), (30, 20, z)))
        for i in range(7):
            for j in range(5):
                boxes.append(((i * 5 - 0.2, j * 5 - 0.2, z), (i * 5 + 0.2, j * 5 + 0.2, z + 2.95)))
        boxes.append(((0, 19.8, z), (30, 20.0, z + 2.95)))
        boxes.append(((0, 0, z), (0.2, 20, z + 2.95)))
    per_box = target_triangles / len(boxes) / 12
    divisions = max(1, int(round(np.sqrt(per_box))))
    verts, faces, owner = [], [], []
    offset = 0
    for k, (lo, hi) in enumerate(boxes):
        v, f = _box(lo, hi, divisions)
        verts.append(v)
        faces.append(f + offset)
        owner.append(np.full(len(f), k, np.int32))
        offset += len(v)
    return Scene(np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32),
                 np.concatenate(owner))


def camera(width: int, height: int, distorted: bool = True) -> Camera:
    f = 0.73 * width
    if distorted:
        return Camera("OPENCV", width, height, np.array([f, f, width / 2, height / 2, -0.1, 0.02, 0.0, 0.0]))
    return Camera("PINHOLE", width, height, np.array([f, f, width / 2, height / 2]))


POSE = look_at([-14.0, -22.0, 12.0], [15.0, 10.0, 8.0])


def bench_render(quick: bool = False) -> dict:
    repeat = 2 if quick else 3
    scene = frame_scene(61_000)
    numba = get_renderer("numba", scene)
    opengl, opengl_missing = _opengl(scene)
    rows = {}
    for width, height in ((1920, 1080), (5472, 3648)):
        cam = camera(width, height)
        numba.render(cam, POSE)
        t_numba = median_time(lambda cam=cam: numba.render(cam, POSE), repeat=repeat, warmup=0)
        gl_columns = _opengl_columns(opengl, opengl_missing, numba, width, height, repeat)
        pinhole = camera(width, height, distorted=False)
        k_matrix = pinhole.calibration_matrix()
        start = time.perf_counter()
        painter_render(scene.vertices_m, scene.faces, scene.face_element, k_matrix, POSE, width, height)
        t_painter = time.perf_counter() - start
        start = time.perf_counter()
        painter_numpy(scene.vertices_m, scene.faces, scene.face_element, k_matrix, POSE, width, height)
        t_numpy = time.perf_counter() - start
        reference = get_renderer("reference", scene)
        start = time.perf_counter()
        reference.render(cam, POSE)
        t_embree = time.perf_counter() - start
        rendering = numba.render(cam, POSE)
        visible = sorted(rendering.visible_px)
        t_labels = median_time(lambda r=rendering: extract_labels(r.element_index), repeat=repeat)
        t_full = median_time(lambda c=cam, v=visible: numba.full_silhouette_px(c, POSE, v), repeat=repeat)
        rows[f"{width}x{height}"] = {
            "triangles": len(scene.faces), "numba_s": t_numba, "painter_cv2_s": t_painter,
            "painter_numpy_s": t_numpy, "embree_s": t_embree, "speedup_vs_painter_numpy": t_numpy / t_numba,
            "speedup_vs_painter_cv2": t_painter / t_numba, "speedup_vs_embree": t_embree / t_numba,
            "visible_elements": len(visible), "labels_s": t_labels, "px_count_all_s": t_full, **gl_columns,
        }
    big = frame_scene(1_000_000)
    big_renderer = get_renderer("numba", big)
    cam = camera(5472, 3648)
    big_renderer.render(cam, POSE)
    rows["1M_triangles_5472x3648"] = {"triangles": len(big.faces),
                                      "numba_s": median_time(lambda: big_renderer.render(cam, POSE),
                                                             repeat=repeat, warmup=0)}
    rows["peak_memory_20MP_mb"] = _peak_memory_20mp()
    return write_result("render", {"render": rows})


def _opengl(scene: Scene):
    """(the opengl backend for scene, None) or (None, why it cannot run here)."""
    try:
        return get_renderer("opengl", scene), None
    except ValueError as exc:
        return None, str(exc)


def _opengl_columns(opengl, missing: str | None, numba, width: int, height: int, repeat: int) -> dict:
    """The opengl backend beside numba in the same run: seconds per photo, distorted (the bench camera)
    and undistorted, after a first call per camera (which lays the camera out once), and how many pixels
    it gives the same element as numba."""
    if opengl is None:
        return {"opengl_s": None, "opengl_unavailable": missing}
    columns = {}
    for suffix, cam in (("", camera(width, height)), ("_pinhole", camera(width, height, distorted=False))):
        ours = opengl.render(cam, POSE)
        t_gl = median_time(lambda c=cam: opengl.render(c, POSE), repeat=repeat, warmup=0)
        theirs = numba.render(cam, POSE)
        columns[f"opengl{suffix}_s"] = t_gl
        columns[f"opengl{suffix}_agrees_with_numba"] = float((ours.element_index == theirs.element_index).mean())
        if suffix:
            columns[f"numba{suffix}_s"] = median_time(lambda c=cam: numba.render(c, POSE), repeat=repeat, warmup=0)
    columns["opengl_device"] = opengl.ctx.info["GL_RENDERER"]
    return columns


def _peak_memory_20mp() -> float:
    code = ("from bench.render import frame_scene, camera, POSE; from bimlabel_core.render.base import get_renderer;"
            "from bimlabel_core.labels.element_labels import extract_labels; from bench.common import peak_rss_mb;"
            "import json;"
            "r = get_renderer('numba', frame_scene(61000)); c = camera(5472, 3648);"
            "x = r.render(c, POSE); extract_labels(x.element_index); r.full_silhouette_px(c, POSE, list(x.visible_px));"
            "print(json.dumps(peak_rss_mb()))")
    for _ in range(2):  # the first run may compile kernels (LLVM's memory); the second is the figure
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    print(json.dumps(json.loads(bench_render().read_text()), indent=1))
    print(peak_rss_mb())
