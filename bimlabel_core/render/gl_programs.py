"""The OpenGL side of the `opengl` backend: the shared EGL context, the shader programs, the projection.

Vertices are uploaded once per scene relative to the scene's bounding-box centre (float32 keeps
sub-millimetre steps there even in georeferenced coordinates); the pose comes as cam_from_local
(rotation) and cam_t (translation), the tile as view_from_cam and clip_from_view (gl_layout frames).
Integer attachments are cleared with the bits of -1.0f, so a negative face id means none.

Pass A (nearest): the depth test keeps the nearest fragment along every texel's ray; the depth is the
view-frame z, linear (gl_FragDepth = z * depth_scale), so its resolution (2^-24 of the scene's extent)
is the same near and far, unlike a perspective depth with a 0.1 mm near plane. It writes the
camera-frame z (R32F) and the face (gl_PrimitiveID, R32I).
Pass B (ties): only fragments within tie_m (camera z) of pass A's nearest survive; the depth test then
keeps the best priority rank, and within a rank the nearest, through
depth = (rank + 0.5 * (z - nearest) / window) / n_ranks. It writes the winning face (R32I), and into the
near-tie image (R32I, atomic max of key_top - key) the best-priority element with a surface between
tie_m / 3 and 3 tie_m behind the nearest: there the tie can turn between texels (surfaces about tie_m
apart, or rays so oblique that camera z changes fast).
Pass C (thin edges): the edges of faces whose smallest altitude is under thin_texels, as lines, where
they lie more than tie_m / 2 in front of pass A's surface: a face thinner than a texel (a box's side
seen edge-on, a thin mullion) then shows in the texels along it even when it covers no texel centre
(R32I).
Silhouette: one draw per element, no depth test; every fragment swaps the draw's mark into a per-texel
stamp image and counts the texel for the element the first time the draw touches it, so faces of one
element that overlap count once (a memory barrier separates the draws).
"""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager

import moderngl
import numpy as np

_VERTEX = """
#version 430
in vec3 in_position;  // world minus the scene centre, metres
in int in_rank;       // priority rank of the face's element
in int in_key;        // the element's place in (priority, element index) order
uniform mat3 cam_from_local;
uniform vec3 cam_t;
uniform mat3 view_from_cam;
uniform mat4 clip_from_view;
out float z_cam;
flat out int rank;
flat out int key;
void main() {
    vec3 p_cam = cam_from_local * in_position + cam_t;
    z_cam = p_cam.z;
    rank = in_rank;
    key = in_key;
    gl_Position = clip_from_view * vec4(view_from_cam * p_cam, 1.0);
}
"""

_NEAREST = """
#version 430
in float z_cam;
uniform float depth_scale;  // 1 / (a distance beyond the farthest scene point), 1/m
layout(location = 0) out float out_z_cam;
layout(location = 1) out int out_face;
void main() {
    out_z_cam = z_cam;
    out_face = gl_PrimitiveID;
    gl_FragDepth = depth_scale / gl_FragCoord.w;  // 1 / w_clip is the view-frame z
}
"""

_TIES = """
#version 430
in float z_cam;
flat in int rank;
flat in int key;
uniform sampler2D nearest_z_cam;
uniform float tie_m;
uniform float n_ranks;
uniform int key_top;
layout(binding = 2, r32i) uniform coherent iimage2D near_tie;
layout(location = 0) out int out_face;
void main() {
    ivec2 texel = ivec2(gl_FragCoord.xy);
    float nearest = texelFetch(nearest_z_cam, texel, 0).r;
    float slack = 1e-6 * abs(nearest);  // float32: the nearest fragment itself passes
    float behind = z_cam - nearest;
    if (behind > tie_m / 3.0 + slack && behind < 3.0 * tie_m + slack) {
        imageAtomicMax(near_tie, texel, key_top - key);  // the best such element: the tie may turn to it
    }
    float window = tie_m + slack;
    if (behind > window) discard;
    out_face = gl_PrimitiveID;
    gl_FragDepth = (float(rank) + 0.5 * clamp((z_cam - nearest) / window, 0.0, 1.0)) / n_ranks;
}
"""

_THIN_EDGES = """
#version 430
layout(triangles) in;
layout(line_strip, max_vertices = 4) out;
in float z_cam[];
out float z_edge;
uniform vec2 tile_size;
uniform float thin_texels;
void main() {
    vec2 p[3];
    bool crossing = false;
    for (int k = 0; k < 3; k++) {
        vec4 c = gl_in[k].gl_Position;
        crossing = crossing || c.w <= 0.0;
        p[k] = (c.xy / c.w * 0.5 + 0.5) * tile_size;
    }
    if (!crossing) {
        float twice_area = abs((p[1].x - p[0].x) * (p[2].y - p[0].y) - (p[1].y - p[0].y) * (p[2].x - p[0].x));
        float longest = max(max(distance(p[0], p[1]), distance(p[1], p[2])), distance(p[2], p[0]));
        if (twice_area >= thin_texels * longest) return;  // its smallest altitude spans texel centres
    }
    for (int k = 0; k < 4; k++) {
        gl_Position = gl_in[k % 3].gl_Position;
        z_edge = z_cam[k % 3];
        gl_PrimitiveID = gl_PrimitiveIDIn;
        EmitVertex();
    }
    EndPrimitive();
}
"""

_EDGES = """
#version 430
in float z_edge;
uniform sampler2D nearest_z_cam;
uniform isampler2D nearest_face;
uniform float tie_m;
layout(location = 0) out int out_face;
void main() {
    ivec2 texel = ivec2(gl_FragCoord.xy);
    if (texelFetch(nearest_face, texel, 0).r >= 0) {
        float nearest = texelFetch(nearest_z_cam, texel, 0).r;
        if (z_edge >= nearest - 0.5 * tie_m - 1e-6 * nearest) discard;  // on or behind the visible surface
    }
    out_face = gl_PrimitiveID;
}
"""

_SILHOUETTE = """
#version 430
layout(binding = 0, r32ui) uniform coherent uimage2D stamp;
layout(std430, binding = 1) buffer Counts { uint counts[]; };
uniform uint mark;
uniform int slot;
void main() {
    if (imageAtomicExchange(stamp, ivec2(gl_FragCoord.xy), mark) != mark) atomicAdd(counts[slot], 1u);
}
"""

_LOCK = threading.RLock()
_STATE = {"pid": None, "ctx": None, "depth": 0, "pending": []}
"""The process's one EGL context (made again in a child after a fork), how deeply current_context blocks
nest in the thread holding it, and the GL objects queued for release (release_later)."""


def shared_context():
    """The process's standalone EGL context (created on first use, again after a fork); ValueError
    with the reason when there is none."""
    with _LOCK:
        if _STATE["pid"] != os.getpid():
            try:
                ctx = moderngl.create_standalone_context(backend="egl", require=430)
            except Exception as exc:  # noqa: BLE001 - any EGL/driver failure means no backend
                reason = " ".join(str(exc).split()) or type(exc).__name__
                raise ValueError(f"renderer backend 'opengl' has no OpenGL 4.3 EGL context: {reason}") from None
            _STATE.update(pid=os.getpid(), ctx=ctx, depth=0, pending=[])
        return _STATE["ctx"]


@contextmanager
def current_context():
    """The shared context, current in this thread and locked against the others for the block.

    Re-entrant: only the outermost block makes it current (leaving a nested one would un-current it).
    GL objects handed to release_later are released here, where the context is current.
    """
    ctx = shared_context()
    with _LOCK:
        outer = _STATE["depth"] == 0
        if outer:
            ctx.__enter__()
        _STATE["depth"] += 1
        try:
            if outer:
                pending, _STATE["pending"] = _STATE["pending"], []
                for obj in pending:
                    obj.release()
            yield ctx
        finally:
            _STATE["depth"] -= 1
            if outer:
                ctx.__exit__(None, None, None)


def release_later(objects: list) -> None:
    """Queue GL objects for release at the next current_context (safe from a finaliser in any thread)."""
    _STATE["pending"].extend(objects)
    objects.clear()


def compile_programs(ctx) -> dict:
    """The programs (nearest, ties, edges, silhouette), compiled in ctx (current): each renderer compiles
    its own, and releases them with its other GL objects."""
    made = {name: ctx.program(vertex_shader=_VERTEX, fragment_shader=source)
            for name, source in (("nearest", _NEAREST), ("ties", _TIES), ("silhouette", _SILHOUETTE))}
    made["edges"] = ctx.program(vertex_shader=_VERTEX, geometry_shader=_THIN_EDGES, fragment_shader=_EDGES)
    return made


def clip_from_view(fx: float, fy: float, cx: float, cy: float, width: int, height: int, near_m: float,
                   far_m: float) -> np.ndarray:
    """The tile's pinhole projection, transposed (4, 4) float32: GLSL reads matrices column by column.

    COLMAP-style view frame (z forward) to GL clip space: window x = fx X/Z + cx, window y = fy Y/Z + cy
    (GL's window y is the view's y, see gl_layout); z = near_m maps to NDC -1 (nearer is clipped), far_m
    to +1.
    """
    a, b = (far_m + near_m) / (far_m - near_m), -2.0 * far_m * near_m / (far_m - near_m)
    matrix = np.array([[2 * fx / width, 0.0, 2 * cx / width - 1.0, 0.0],
                       [0.0, 2 * fy / height, 2 * cy / height - 1.0, 0.0],
                       [0.0, 0.0, a, b],
                       [0.0, 0.0, 1.0, 0.0]])
    return np.ascontiguousarray(matrix.T, np.float32)
