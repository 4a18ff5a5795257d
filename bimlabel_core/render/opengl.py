"""The `opengl` backend: rasterise undistorted pinhole tiles with OpenGL, then resolve every pixel on its ray.

Per scene (constructor): the shader programs and the vertex buffers (one per attribute) in the process's
shared standalone EGL context (moderngl; Mesa llvmpipe on a CPU, the vendor driver on a GPU), owned by
the renderer. Per camera (kept by the renderer): the pixel rays of its lens model, the pinhole tiles
that cover them (gl_layout: texel for pixel for an undistorted camera, else `supersample` texels per
spacing of the densest pixels, cube faces for wide fisheye lenses) and which pixel each tile resolves.
Per photo and tile: pass A (nearest face), pass B (the tie rule), for a distorted camera pass C (the
edges of faces thinner than a few texels), read back; then every pixel is resolved on its true ray from
the texels around it, exactly where they are mixed (gl_remap). Passes B and C follow depth_ties' rule:
copies tie within tie_tolerance_m, other surfaces only within the coordinate noise, both distances along
pass A's face's normal taken along the ray (z / h, from the distance of its plane from the camera
centre: a unit normal per face in the vertex buffer), in float32 with a slack that keeps every true tie
(what else the slack lets in shows as a second element, and the exact pass decides). Lens distortion,
triangles crossing the camera plane (GL clips them at NEAR_M, the exact test rejects hits nearer) and
ties so follow the reference backend up to features that fall between texels.

full_silhouette_px: for an undistorted camera every element is drawn into the canvas tiles and counts the
texels it covers once (gl_programs); for a distorted camera, whose canvas pixels are not a texel grid,
the counts are the numba backend's exact ones (its ray-cone kernel, over the same canvas rays).
"""

from __future__ import annotations

import weakref

import moderngl  # imported with the module, so that get_renderer reports it missing as a ValueError
import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.camera_models import Camera, pixel_grid_rays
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
from bimlabel_core.render.camera_cache import CameraCache
from bimlabel_core.render.depth_ties import window_cap_m
from bimlabel_core.render.gl_layout import VIEW_FROM_CAM, RenderLayout, Tile, canvas_tiles, render_layout
from bimlabel_core.render.gl_programs import (
    clip_from_view,
    compile_programs,
    current_context,
    release_later,
    shared_context,
)
from bimlabel_core.render.gl_remap import (
    ElementTies,
    RayFaces,
    TileBuffers,
    TileGrid,
    block_boxes,
    faces_of_keys,
    resolve_tile,
)
from bimlabel_core.render.numba_zbuffer import CameraTables, NumbaRenderer, _setup_triangles

GUARD_TEXELS = 2
"""Texels around a tile's core, so that the texels about any of its pixels lie inside it."""
THIN_TEXELS = 3.0
"""Faces whose smallest altitude is below this many texels also draw their edges in pass C."""
VIEW_COST_TEXELS_PER_FACE = 8.0
"""Drawing the scene into one more view costs about as much as this many texels per face (vertex work
and triangle set-up against fragments, on llvmpipe): a wide lens takes a cube only when that
saves more."""
_MAX_RANKS = 1 << 22  # pass B encodes rank / n_ranks in a float depth
_MAX_EXACT_FLOAT = 1 << 24  # pass A stores face and copy group as float32, exact below this
KEY_TOP = (1 << 30) - 1  # near-tie image: KEY_TOP - key, so an atomic max keeps the best key above the clear value


class _GLObjects:
    """GL objects of one renderer, used inside current_context; released at the latest when the renderer
    is collected (queued: a finaliser may run in any thread, with any context current)."""

    def __init__(self):
        self.objects = []

    def add(self, *objects):
        self.objects.extend(objects)
        return objects[0] if len(objects) == 1 else objects

    def drop(self, objects):
        for obj in objects:
            obj.release()
            self.objects.remove(obj)


class OpenGLRenderer:
    """Pinhole rasterisation with OpenGL plus an exact per-pixel pass; prepare once per scene.

    supersample: texels per spacing of the densest pixels of a distorted camera (1.5 meets the
    reference-agreement criteria of the render tests with a margin; 1 does not); max_tile_px: the largest
    framebuffer side (also bounded by the driver's limits); camera_tables: the numba backend's per-camera
    ray tables to share with other renderers (None: its own).
    """

    def __init__(self, scene: Scene, supersample: float = 1.5, max_tile_px: int = 4096,
                 camera_tables: CameraTables | None = None):
        if not supersample > 0:
            raise ValueError(f"opengl renderer: supersample must be > 0, got {supersample}")
        self.scene, self.supersample, self._moderngl = scene, float(supersample), moderngl
        self.camera_tables = CameraTables() if camera_tables is None else camera_tables
        """The numba backend's ray tables, for the full silhouettes of distorted cameras; shared with
        other renderers when given (render.base.camera_tables_for)."""
        self.vertices = np.ascontiguousarray(scene.vertices_m, np.float64)
        self.faces = np.ascontiguousarray(scene.faces, np.int64)
        self.face_element = np.ascontiguousarray(scene.face_element, np.int32)
        self.priority = np.ascontiguousarray(scene.priorities(), np.int32)
        self.ranges = scene.element_ranges()
        first_face, end_face = _element_spans(self.ranges, len(self.priority))
        group = scene.groups()
        self.element_ties = ElementTies(first_face, end_face, self.face_element, self.priority, group,
                                        float(scene.tie_tolerance_m), float(scene.coordinate_noise_m), NEAR_M)
        rank_of_face, key_of_element, self.key_face = _tie_tables(self.priority, self.face_element, self.ranges)
        self.n_ranks = int(rank_of_face.max()) + 1 if len(rank_of_face) else 1
        if self.n_ranks > _MAX_RANKS:
            raise ValueError(f"opengl renderer: {self.n_ranks} distinct priorities, at most {_MAX_RANKS}")
        if max(len(self.faces), len(group)) > _MAX_EXACT_FLOAT:
            raise ValueError(f"opengl renderer: {len(self.faces)} faces of {len(group)} elements, at most "
                             f"{_MAX_EXACT_FLOAT} of each (pass A stores face and copy group as float32)")
        lo, hi = (self.vertices.min(axis=0), self.vertices.max(axis=0)) if len(self.vertices) else (np.zeros(3),) * 2
        self.centre_m = (lo + hi) / 2
        self.reach_m = float(np.linalg.norm(self.vertices - self.centre_m, axis=1).max()) if len(self.vertices) else 0.0
        """Distance of the farthest vertex from centre_m [m] (the float32 rounding of the uploaded vertices)."""
        self._z_noise_m = 0.0
        self.corners_m = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self.ctx = shared_context()
        self._gl = _GLObjects()
        weakref.finalize(self, release_later, self._gl.objects)
        with current_context():
            limits = self.ctx.info
            self.max_tile = int(min(max_tile_px, limits["GL_MAX_TEXTURE_SIZE"], limits["GL_MAX_RENDERBUFFER_SIZE"],
                                    *limits["GL_MAX_VIEWPORT_DIMS"]))
            # de-indexed: three corners per face, so gl_PrimitiveID is the face and the rank is per face;
            # one buffer per attribute, so that each pass fetches only the attributes it reads
            attributes = {"in_position": (self.vertices[self.faces.reshape(-1)] - self.centre_m, "3f4"),
                          "in_normal": (np.repeat(_unit_normals(self.vertices, self.faces), 3, axis=0), "3f4"),
                          "in_rank": (np.repeat(rank_of_face, 3), "1i4"),
                          "in_key": (np.repeat(key_of_element[self.face_element], 3), "1i4"),
                          "in_group": (np.repeat(group[self.face_element], 3), "1i4")}
            self.programs = compile_programs(self.ctx)
            self._gl.add(*self.programs.values())
            self._set_tie_rule(float(scene.tie_tolerance_m), float(scene.coordinate_noise_m))
            self._vbos = {name: (self._gl.add(self.ctx.buffer(_attribute_bytes(values, fmt))), fmt)
                          for name, (values, fmt) in attributes.items()}
            self._vaos = {name: self._gl.add(self.ctx.vertex_array(program, _attributes(program, self._vbos)))
                          for name, program in self.programs.items()}
        self._layouts = CameraCache()
        self._canvases = CameraCache()
        self._targets = None
        self._stamp = None
        self._mark = 0
        self._numba = None

    def _set_tie_rule(self, tie_m: float, noise_m: float) -> None:
        """The uniforms of depth_ties' rule that stay for the scene (in ctx, current)."""
        cap_m = window_cap_m(tie_m, noise_m)
        self.programs["nearest"]["ratio_cap"].value = cap_m / min(d for d in (tie_m, noise_m, cap_m) if d > 0)
        for name in ("ties", "edges"):
            program = self.programs[name]
            program["tie_m"].value, program["noise_m"].value, program["cap_m"].value = tie_m, noise_m, cap_m
        self.programs["ties"]["n_ranks"].value, self.programs["ties"]["key_top"].value = float(self.n_ranks), KEY_TOP

    def close(self) -> None:
        """Release the GL objects now (else when the renderer is collected); unusable afterwards."""
        with current_context():
            self._gl.drop(list(self._gl.objects))

    def _context(self):
        if shared_context() is not self.ctx:
            raise ValueError("opengl renderer was prepared in another process (after a fork): prepare it again")
        return current_context()

    # ---- per camera -------------------------------------------------------------------------------

    def _render_layout(self, camera: Camera) -> tuple[np.ndarray, RenderLayout]:
        """(rays (n, 2) float32 of every pixel, the tiles that resolve them), cached per camera."""
        def build():
            rays = pixel_grid_rays(camera, (0, 0), np.float32)
            focal = tuple(np.diag(camera.calibration_matrix())[:2]) if camera.is_pinhole else None
            layout = render_layout(rays, self.supersample, self.max_tile, GUARD_TEXELS, focal,
                                   VIEW_COST_TEXELS_PER_FACE * len(self.faces))
            return rays.reshape(-1, 2), layout

        return self._layouts.get(camera, build)

    # ---- per photo --------------------------------------------------------------------------------

    def _set_pose(self, cam_from_world) -> tuple[np.ndarray, float]:
        """Set the pose in every program; returns the camera-frame vertices (float64) and a far plane [m]."""
        matrix = pose_matrix(cam_from_world)
        rotation, translation = matrix[:, :3], matrix[:, 3]
        centre = -rotation.T @ translation
        far_m = float(np.linalg.norm(self.corners_m - centre, axis=1).max()) if len(self.vertices) else 1.0
        for program in self.programs.values():
            program["cam_from_local"].write(rotation.T.astype(np.float32).tobytes())  # GLSL reads column-major
            program["cam_t"].write((rotation @ self.centre_m + translation).astype(np.float32).tobytes())
        self.programs["nearest"]["depth_scale"].value = 1.0 / (1.01 * far_m + 1.0)
        # float32 camera z of a vertex: rounding of the rotated position and of cam_t, a few ulps of each
        reach_m = self.reach_m + float(np.linalg.norm(rotation @ self.centre_m + translation))
        self._z_noise_m = 4.0 * 2.0**-24 * reach_m
        return self.vertices @ rotation.T + translation, 2.0 * far_m + 2.0

    def _set_tile(self, names, tile: Tile, far_m: float) -> None:
        projection = clip_from_view(tile.fx, tile.fy, tile.cx, tile.cy, tile.width, tile.height, NEAR_M, far_m)
        for name in names:
            self.programs[name]["view_from_cam"].write(VIEW_FROM_CAM[tile.view].T.astype(np.float32).tobytes())
            self.programs[name]["clip_from_view"].write(projection.tobytes())

    def _render_targets(self, width: int, height: int):
        """Framebuffers of passes A (face, z, window, group; depth), B (face; depth), C (face) and of the
        near-tie image, at least width x height; pass A's texture and the near-tie image."""
        if self._targets is None or self._targets[0] < width or self._targets[1] < height:
            old = self._targets
            if old is not None:
                self._gl.drop(list(old[2]))
            size = (max(width, old[0] if old else 0), max(height, old[1] if old else 0))
            ctx, nearest = self.ctx, self._moderngl.NEAREST
            pass_a, face_b, face_c, near_tie = (ctx.texture(size, c, dtype=d)
                                                for c, d in ((4, "f4"), (1, "i4"), (1, "i4"), (1, "i4")))
            for texture in (pass_a, face_b, face_c, near_tie):
                texture.filter = (nearest, nearest)  # an integer texture is incomplete with linear filtering
            depth_a, depth_b = ctx.depth_texture(size), ctx.depth_texture(size)
            fbo_a, fbo_b, fbo_c, fbo_d = (ctx.framebuffer([pass_a], depth_a), ctx.framebuffer([face_b], depth_b),
                                          ctx.framebuffer([face_c]), ctx.framebuffer([near_tie]))
            objects = self._gl.add(pass_a, face_b, face_c, near_tie, depth_a, depth_b, fbo_a, fbo_b, fbo_c, fbo_d)
            self._targets = (size[0], size[1], objects, fbo_a, fbo_b, fbo_c, fbo_d, pass_a, near_tie)
        return self._targets[3:]

    def _draw_tile(self, tile: Tile, far_m: float, edges: bool) -> TileBuffers:
        """The tile's face buffers: pass A, pass B, pass C and pass B's near ties; without edges (texel
        centres on the pixel rays) B stands in for the last two."""
        mgl, ctx = self._moderngl, self.ctx
        fbo_a, fbo_b, fbo_c, fbo_d, pass_a, near_tie = self._render_targets(tile.width, tile.height)
        viewport = (0, 0, tile.width, tile.height)
        self._set_tile(("nearest", "ties", "edges"), tile, far_m)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.depth_func = "<"
        fbo_a.use()
        fbo_a.viewport = viewport
        fbo_a.clear(-1.0, -1.0, -1.0, -1.0, depth=1.0, viewport=viewport)
        self._vaos["nearest"].render(mgl.TRIANGLES)
        fbo_d.use()
        fbo_d.clear(-1.0, -1.0, -1.0, -1.0, viewport=viewport)
        near_tie.bind_to_image(2, read=True, write=True)
        fbo_b.use()
        fbo_b.viewport = viewport
        fbo_b.clear(-1.0, -1.0, -1.0, -1.0, depth=1.0, viewport=viewport)
        pass_a.use(0)
        ties = self.programs["ties"]
        ties["pass_a"].value = 0
        ties["z_noise_m"].value = self._z_noise_m
        self._vaos["ties"].render(mgl.TRIANGLES)
        if edges:
            fbo_c.use()
            fbo_c.viewport = viewport
            fbo_c.clear(-1.0, -1.0, -1.0, -1.0, viewport=viewport)
            ctx.disable(mgl.DEPTH_TEST)
            program = self.programs["edges"]
            program["pass_a"].value = 0
            program["z_noise_m"].value = self._z_noise_m
            program["tile_size"].value = (float(tile.width), float(tile.height))
            program["thin_texels"].value = THIN_TEXELS
            self._vaos["edges"].render(mgl.TRIANGLES)
        face_a, face_b = np.empty((tile.height, tile.width), np.float32), np.empty((tile.height, tile.width), np.int32)
        fbo_a.read_into(face_a, viewport=viewport, components=1, attachment=0, dtype="f4")
        face_a = face_a.astype(np.int32)  # exact: faces are fewer than 2^24 (the constructor checks)
        fbo_b.read_into(face_b, viewport=viewport, components=1, attachment=0, dtype="i4")
        if not edges:  # texel centres are the pixel rays: pass B decided the tie on them already
            return TileBuffers(face_a, face_b, face_b, face_b)
        face_c, face_d = (np.empty((tile.height, tile.width), np.int32) for _ in range(2))
        fbo_c.read_into(face_c, viewport=viewport, components=1, attachment=0, dtype="i4")
        ctx.memory_barrier()  # pass B's near-tie image stores are complete before the image is read
        fbo_d.read_into(face_d, viewport=viewport, components=1, attachment=0, dtype="i4")
        faces_of_keys(face_d, self.key_face, KEY_TOP)
        return TileBuffers(face_a, face_b, face_c, face_d)

    def render(self, camera: Camera, cam_from_world: npt.ArrayLike, scratch=None,
               with_depth: bool = True) -> Rendering:
        """scratch and with_depth are not used: this backend allocates its own buffers."""
        check_renderable(camera)
        rays, layout = self._render_layout(camera)
        index = np.full(camera.height * camera.width, -1, np.int32)
        depth = np.full(camera.height * camera.width, np.inf, np.float32)
        with self._context():
            v_cam, far_m = self._set_pose(cam_from_world)
            if len(self.faces):
                tri, bbox = _setup_triangles(v_cam, self.faces, NEAR_M)  # the numba backend's ray-face test
                faces = RayFaces(tri, bbox, block_boxes(bbox))
                for tile, pixels in zip(layout.tiles, layout.pixels, strict=True):
                    buffers = self._draw_tile(tile, far_m, edges=not camera.is_pinhole)
                    grid = TileGrid(VIEW_FROM_CAM[tile.view], tile.fx, tile.fy, tile.cx, tile.cy, camera.is_pinhole)
                    resolve_tile(pixels, rays, grid, buffers, faces, self.element_ties, index, depth)
        index = index.reshape(camera.height, camera.width)
        return Rendering(index, depth.reshape(camera.height, camera.width), visible_counts(index))

    def full_silhouette_px(self, camera: Camera, cam_from_world: npt.ArrayLike, elements: list[int],
                           margin: float = DEFAULT_AMODAL_MARGIN) -> dict[int, int]:
        check_renderable(camera)
        if not camera.is_pinhole:
            if self._numba is None:
                self._numba = NumbaRenderer(self.scene, self.camera_tables)
            return self._numba.full_silhouette_px(camera, cam_from_world, elements, margin)
        mx, my = canvas_margin_px(camera, margin)
        wanted = [e for e in sorted(set(int(e) for e in elements)) if e in self.ranges]
        out = {int(e): 0 for e in elements}
        if not wanted:
            return out
        fx, fy, cx, cy = (float(v) for v in camera.calibration_matrix()[[0, 1, 0, 1], [0, 1, 2, 2]])
        tiles = self._canvases.get((camera, mx, my), lambda: canvas_tiles(
            fx, fy, cx, cy, camera.width + 2 * mx, camera.height + 2 * my, mx, my, self.max_tile))
        mgl, ctx, program = self._moderngl, self.ctx, self.programs["silhouette"]
        with self._context():
            v_cam, far_m = self._set_pose(cam_from_world)
            boxes = self._canvas_boxes(v_cam, wanted, (fx, fy, cx + mx, cy + my))
            counts = self._gl.add(ctx.buffer(reserve=4 * len(wanted)))
            counts.clear()
            counts.bind_to_storage_buffer(1)
            stamp, fbo = self._stamp_image(max(t.width for t in tiles), max(t.height for t in tiles))
            stamp.bind_to_image(0, read=True, write=True)
            fbo.use()
            ctx.disable(mgl.DEPTH_TEST)
            for tile in tiles:
                fbo.viewport = (0, 0, tile.width, tile.height)
                self._set_tile(("silhouette",), tile, far_m)
                x0, y0 = cx + mx - tile.cx, cy + my - tile.cy  # the tile's corner on the canvas, px
                for slot in np.flatnonzero((boxes[:, 0] < x0 + tile.width) & (boxes[:, 1] > x0)
                                           & (boxes[:, 2] < y0 + tile.height) & (boxes[:, 3] > y0)):
                    first, end = self.ranges[wanted[slot]]
                    program["mark"].value = self._next_mark(stamp)
                    program["slot"].value = int(slot)
                    self._vaos["silhouette"].render(mgl.TRIANGLES, vertices=3 * (end - first), first=3 * first)
                    ctx.memory_barrier()  # the next draw's stamps come after this one's
            values = np.frombuffer(counts.read(), np.uint32)
            self._gl.drop([counts])
        out.update({e: int(c) for e, c in zip(wanted, values, strict=True)})
        return out

    def _canvas_boxes(self, v_cam: np.ndarray, elements: list[int], canvas_k: tuple) -> np.ndarray:
        """(n, 4) canvas-pixel box (xmin, xmax, ymin, ymax) of the part of each element in front of NEAR_M
        (empty when none is), so that a tile draws only the elements that can reach it. canvas_k: (fx, fy,
        cx, cy) of the canvas, px."""
        _, bbox = _setup_triangles(v_cam, self.faces, NEAR_M)
        bbox = np.vstack([bbox, [[np.inf, -np.inf, np.inf, -np.inf]]])  # so that an end may be the last face
        cuts = np.array([self.ranges[e] for e in elements], np.int64).reshape(-1)  # start, end, start, end, ...
        plane = np.empty((len(elements), 4))
        for k, reduce in enumerate((np.minimum, np.maximum, np.minimum, np.maximum)):
            plane[:, k] = reduce.reduceat(bbox[:, k], cuts)[::2]  # [start, end) of each element
        fx, fy, cx, cy = canvas_k
        with np.errstate(invalid="ignore", over="ignore"):
            return np.stack([fx * plane[:, 0] + cx - 1, fx * plane[:, 1] + cx + 1,
                             fy * plane[:, 2] + cy - 1, fy * plane[:, 3] + cy + 1], axis=1)

    def _stamp_image(self, width: int, height: int):
        """The R32UI stamp image and an attachment-less framebuffer, at least width x height."""
        if self._stamp is None or self._stamp[0] < width or self._stamp[1] < height:
            old = self._stamp
            if old is not None:
                self._gl.drop(list(old[2:]))
            size = (max(width, old[0] if old else 0), max(height, old[1] if old else 0))
            stamp = self._gl.add(self.ctx.texture(size, 1, dtype="u4"))
            stamp.write(bytes(4 * size[0] * size[1]))
            fbo = self._gl.add(self.ctx.empty_framebuffer(size))
            self._stamp, self._mark = (size[0], size[1], stamp, fbo), 0
        return self._stamp[2], self._stamp[3]

    def _next_mark(self, stamp) -> int:
        """A stamp value no texel holds yet (the image is cleared when 32 bits run out)."""
        if self._mark >= 0xFFFFFFFE:
            stamp.write(bytes(4 * stamp.width * stamp.height))
            self._mark = 0
        self._mark += 1
        return self._mark


def _element_spans(ranges: dict[int, tuple[int, int]], n_elements: int) -> tuple[np.ndarray, np.ndarray]:
    """(first face, end face) (n_elements,) int64 of every element index (0, 0 where it has none)."""
    first, end = np.zeros(n_elements, np.int64), np.zeros(n_elements, np.int64)
    for element, (a, b) in ranges.items():
        first[element], end[element] = a, b
    return first, end


def _tie_tables(priority: np.ndarray, face_element: np.ndarray, ranges: dict) -> tuple[np.ndarray, ...]:
    """Per face the dense rank of its element's priority (pass B's depth); per element its place in
    (priority, element index) order (the near-tie key); per key a face of that element."""
    rank_of_face = np.unique(priority[face_element], return_inverse=True)[1].astype(np.int32).reshape(-1)
    present = np.array(sorted(ranges), np.int64)
    order = present[np.lexsort((present, priority[present]))]
    key_of_element = np.zeros(len(priority), np.int32)
    key_of_element[order] = np.arange(len(order), dtype=np.int32)
    first = np.array([ranges[int(e)][0] for e in order], np.int64)
    return rank_of_face, key_of_element, first


def _attributes(program, vbos: dict) -> list[tuple]:
    """The vertex buffers `program` reads (vertex_array content): (buffer, format, attribute name)."""
    return [(buffer, fmt, name) for name, (buffer, fmt) in vbos.items() if name in program]


def _attribute_bytes(values: np.ndarray, fmt: str) -> bytes:
    """One attribute of every vertex, as its buffer holds it (fmt "3f4" or "1i4"); 16 bytes for none."""
    dtype = np.float32 if fmt.endswith("f4") else np.int32
    return np.ascontiguousarray(values, dtype).tobytes() if len(values) else bytes(16)


def _unit_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) float32 unit normal of every face, world frame; 0 for a degenerate face (its tie windows
    are then the cap, as for a plane through the camera centre)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, normal / length, 0.0).astype(np.float32)
