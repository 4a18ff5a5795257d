"""The pipeline benchmark's site, made on the fly: a ~100k-triangle frame IFC, one 20 MP JPEG copied
under every photo name on a real Samba share (127.0.0.1 only), a COLMAP text model with known poses.

The model is `frame_building` closed by solid south and east walls, then written again with every
element's triangles (as ifcopenshell triangulates them, openings cut) split into n x n smaller ones and
stored as an IfcPolygonalFaceSet, so `bimlabel label` reads ~100k triangles through the normal
ingestion path while the element table (classes, names, categories) stays `frame_building`'s.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.synth.demo_site import write_reconstruction  # noqa: F401  (used by pipeline.py)
from bimlabel_core.synth.trajectory import look_at

OBSERVATION_DATE = "2026-06-15"
SMB_USER_PREFIX = "bimlabel-bench-"
"""Each benchmark adds (and removes) its own user, so neither a test session nor another benchmark running
beside it loses its user when one of them ends."""
SMB_FIRST_PORT = 14550
"""Above the tests' ports (14450..), so the two never race for one."""


@dataclass(frozen=True)
class SiteSpec:
    """Size of the generated site."""

    photos: int
    width: int = 5472
    height: int = 3648
    camera_params: tuple[float, ...] = (3650.0, 3650.0, 2736.0, 1824.0, -0.02, 0.01, 0.0002, -0.0001)
    """OPENCV fx, fy, cx, cy, k1, k2, p1, p2: a 20 MP drone camera (8.8 mm lens on a 13.2 mm sensor)."""
    bays: tuple[int, int] = (8, 5)
    storeys: int = 5
    target_triangles: int = 100_000
    facade_distance_m: float = 8.0
    """Cameras stand this far in front of the nearest facade, looking at it (about 25-30 labels a photo)."""
    ring_heights_m: tuple[float, ...] = (1.6, 6.0, 12.0, 20.0)
    jpeg_noise: int = 24
    """Noise amplitude of the JPEG (grey levels): 24 gives ~7.8 MB at 20 MP, quality 90, as a drone's."""


def camera_of(spec: SiteSpec) -> Camera:
    return Camera("OPENCV", spec.width, spec.height, np.array(spec.camera_params))


def write_dense_model(path: Path, spec: SiteSpec) -> dict:
    """The frame IFC of ~spec.target_triangles triangles; returns what was written (counts, bbox_m)."""
    import ifcopenshell.api

    from bimlabel_core.bim.ifc_model import read_models
    from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building

    boxes = ModelBuilder.new()
    frame_building(boxes, bays=spec.bays, storeys=spec.storeys)
    _close_facades(boxes, spec.bays, spec.storeys)
    base_path = boxes.write(path.with_name(f"{path.stem}-boxes.ifc"))
    base = read_models([base_path])
    per_element = np.bincount(base.face_element, minlength=base.num_elements)
    n = max(1, int(np.sqrt(spec.target_triangles / len(base.faces))))
    splits = np.full(base.num_elements, n)
    total = int((per_element * n * n).sum())
    for e in range(base.num_elements):  # some elements one step finer, up to the target
        extra = int(per_element[e]) * ((n + 1) ** 2 - n * n)
        if total + extra <= spec.target_triangles:
            splits[e], total = n + 1, total + extra
    dense = ModelBuilder.new()
    run = ifcopenshell.api.run
    for e, (ifc_class, name, predefined) in enumerate(zip(base.column("ifc_class"), base.column("name"),
                                                         base.column("predefined_type"), strict=True)):
        faces = base.faces[base.face_element == e]
        used, local = np.unique(faces, return_inverse=True)
        vertices, sub_faces = subdivide(base.vertices_m[used].astype(np.float64), local.reshape(-1, 3),
                                        int(splits[e]))
        kwargs = {"predefined_type": predefined} if predefined and predefined != "NOTDEFINED" else {}
        element = run("root.create_entity", dense.file, ifc_class=ifc_class, name=name, **kwargs)
        run("geometry.edit_object_placement", dense.file, product=element, matrix=np.eye(4), is_si=True)
        representation = run("geometry.add_mesh_representation", dense.file, context=dense.body,
                             vertices=[vertices.tolist()], faces=[sub_faces.tolist()])
        run("geometry.assign_representation", dense.file, product=element, representation=representation)
        run("spatial.assign_container", dense.file, products=[element], relating_structure=dense.storey)
    dense.write(path)
    base_path.unlink()
    return {"base_triangles": int(len(base.faces)), "triangles_written": total, "elements": base.num_elements,
            "split": n, "bbox_m": base.bbox_m().tolist()}


def _close_facades(builder, bays: tuple[int, int], storeys: int, bay_m: float = 5.0, storey_m: float = 3.0,
                   thickness_m: float = 0.2) -> None:
    """Solid walls on the south and east sides, outside the columns (frame_building walls the others)."""
    nx, ny = bays
    width, depth, height = nx * bay_m, ny * bay_m, storey_m - 0.25
    for level in range(storeys):
        z0 = level * storey_m
        builder.box("IfcWall", f"W{level}-south", (0.2, -0.2 - thickness_m, z0), (width - 0.4, thickness_m, height))
        builder.box("IfcWall", f"W{level}-east", (width + 0.2, 0.2, z0), (thickness_m, depth - 0.4, height))


def subdivide(vertices: np.ndarray, faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle split into n x n by a barycentric grid (same surface, n^2 times the triangles).

    vertices : (v, 3) float, m; faces : (f, 3) int -> ((f * (n+1)(n+2)/2, 3) float, (f * n^2, 3) int).
    """
    grid = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    slot = {p: k for k, p in enumerate(grid)}
    weights = np.array([[1 - (i + j) / n, i / n, j / n] for i, j in grid])
    small = []
    for i in range(n):
        for j in range(n - i):
            small.append((slot[(i, j)], slot[(i + 1, j)], slot[(i, j + 1)]))
            if i + j < n - 1:
                small.append((slot[(i + 1, j)], slot[(i + 1, j + 1)], slot[(i, j + 1)]))
    small = np.array(small, np.int64)
    points = np.einsum("pk,tkc->tpc", weights, vertices[faces])
    offsets = np.arange(len(faces), dtype=np.int64)[:, None, None] * len(grid)
    return points.reshape(-1, 3), (small[None] + offsets).reshape(-1, 3)


def facade_orbit(bbox_m: np.ndarray, spec: SiteSpec) -> list[np.ndarray]:
    """spec.photos cam_from_world poses on rings around the model, each spec.facade_distance_m in front
    of the facade point it looks at (the nearest one along the ray from the model's centre)."""
    (x0, y0, _), (x1, y1, z1) = bbox_m
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    half = np.array([(x1 - x0) / 2, (y1 - y0) / 2])
    rings = len(spec.ring_heights_m)
    per_ring = -(-spec.photos // rings)
    poses = []
    for k in range(spec.photos):
        ring, step = k % rings, k // rings
        angle = 2 * np.pi * (step + ring / rings) / per_ring
        direction = np.array([np.cos(angle), np.sin(angle)])
        reach = min(half[a] / abs(direction[a]) if abs(direction[a]) > 1e-9 else np.inf for a in range(2))
        facade = centre[:2] + direction * reach
        height = spec.ring_heights_m[ring]
        eye = [*(facade + direction * spec.facade_distance_m), height]
        target = [*facade, min(z1, 0.5 * height + 2.0)]
        poses.append(look_at(eye, target))
    return poses


def write_jpeg(path: Path, spec: SiteSpec, seed: int = 0) -> int:
    """One JPEG of spec's size (a gradient with noise), bytes."""
    import cv2

    rows, cols = np.mgrid[0:spec.height, 0:spec.width]
    base = np.stack([cols * 255 // spec.width, rows * 255 // spec.height,
                     (cols + rows) * 255 // (spec.width + spec.height)], -1).astype(np.int16)
    noise = np.random.default_rng(seed).integers(-spec.jpeg_noise, spec.jpeg_noise + 1, base.shape, np.int16)
    ok, buffer = cv2.imencode(".jpg", np.clip(base + noise, 0, 255).astype(np.uint8),
                              [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise RuntimeError(f"{path}: cv2 could not encode the JPEG")
    path.write_bytes(buffer.tobytes())
    return len(buffer)


def copy_photos(jpeg: Path, folder: Path, names: list[str]) -> None:
    """Every name in folder as its own copy of one JPEG (distinct files, as on a real share; the page
    cache then holds them all, as a NAS's RAM would not, so fetch times are the SMB software path)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copyfile(jpeg, folder / name)


def write_site_file(folder: Path, name: str, model: Path, images_url: str, reconstruction: Path,
                    username: str, password_env: str) -> Path:
    """site.toml: one observation, photos on SMB, identity registration, no schedule (all due)."""
    text = (f'name = "{name}"\nifc = ["{model.relative_to(folder)}"]\n\n'
            f'[storage.smb]\nusername = "{username}"\npassword_env = "{password_env}"\n\n'
            "[labels]\nmin_visible_px = 100\n\n"
            f'[[observations]]\ndate = {OBSERVATION_DATE}\nimages = "{images_url}"\n'
            f'reconstruction = "{reconstruction.relative_to(folder)}"\nregistration = "identity"\n')
    path = folder / "site.toml"
    path.write_text(text)
    return path


def samba_server_cpu_s(server) -> float:
    """CPU seconds of smbd so far: its process group now, and its children already reaped."""
    tick = os.sysconf("SC_CLK_TCK")
    group = server._process.pid
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group:  # fields[2] is the process group; utime, stime at 11, 12
            total += int(fields[11]) + int(fields[12])
            if int(entry) == group:  # cutime, cstime: the connection children it reaped
                total += int(fields[13]) + int(fields[14])
    return total / tick


@contextmanager
def samba_share() -> Iterator:
    """A real smbd on 127.0.0.1 (tests/smb_server.py's SambaServer and config), its own user and port.

    RuntimeError when smbd cannot run here (it needs root, smbd and smbpasswd)."""
    from tests import smb_server as smb

    smbd, smbpasswd = smb._find("smbd"), smb._find("smbpasswd")
    if smbd is None or smbpasswd is None or os.geteuid() != 0:
        raise RuntimeError("the pipeline benchmark needs smbd and smbpasswd (Debian's samba) and root")
    base = Path(tempfile.mkdtemp(prefix="bimlabel-bench-smb-"))
    base.chmod(0o755)  # smbd reads the share as the benchmark user
    for folder in ("private", "lock", "state", "cache", "pid", "ncalrpc", "binddns", "log", smb.SHARE):
        (base / folder).mkdir(mode=0o700 if folder in ("private", "binddns") else 0o755)
    username = SMB_USER_PREFIX + secrets.token_hex(4)
    server = smb.SambaServer(smbd, base, smb._free_port(SMB_FIRST_PORT), password="Pw-" + secrets.token_urlsafe(12),
                             username=username)
    if server.host != "127.0.0.1":
        raise RuntimeError(f"refusing to serve on {server.host}: loopback only")
    server.conf.write_text(smb.SMB_CONF.format(host=server.host, port=server.port, base=base, share=smb.SHARE,
                                               root=server.root, username=username))
    added = smb._add_user(username)
    try:
        result = subprocess.run([smbpasswd, "-c", str(server.conf), "-a", "-s", username],
                                input=f"{server.password}\n{server.password}\n", capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"smbpasswd failed: {result.stderr.strip() or result.stdout.strip()}")
        server.start()
        yield server
    finally:
        server.kill()
        if added:
            smb._remove_user(username)
        shutil.rmtree(base, ignore_errors=True)
