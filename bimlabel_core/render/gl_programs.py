"""The OpenGL side of the `opengl` backend: the shared EGL context, the shader programs, the projection.

Vertices are uploaded once per scene relative to the scene's bounding-box centre (float32 keeps
sub-millimetre steps there even in georeferenced coordinates); the pose comes as cam_from_local
(rotation) and cam_t (translation), the tile as view_from_cam and clip_from_view (gl_layout frames).
Attachments are cleared with -1.0f (integer ones with its bits), so a negative face id means none.

Pass A (nearest): the depth test keeps the nearest fragment along every texel's ray; the depth is the
view-frame z, linear (gl_FragDepth = z * depth_scale), so its resolution (2^-24 of the scene's extent)
is the same near and far, unlike a perspective depth with a 0.1 mm near plane. It writes (RGBA32F, one
attachment: cheaper than two on llvmpipe) the face (gl_PrimitiveID; integers below 2^24 are exact as
floats) and what passes B and C need of it: its camera-frame z, z / h (h the distance of the face's plane
from the camera centre, from the face's unit normal, an attribute; at most ratio_cap, so that every
window below reaches cap_m) and its element's copy group.
Pass B (ties): the tie rule of depth_ties. Only fragments within their window (camera z) of pass A's
nearest survive: min(cap_m, distance * z / h) of pass A's face (depth_ties.window_along_ray_m), the
distance being tie_m when the fragment's element is in the copy group of pass A's element (the same
element included), else the coordinate noise; widened by `slack`, the float32 error of the two depths,
so that a true tie is never dropped (a surface taken in error shows as a second element, and the exact
pass decides). The depth test then keeps the best priority rank, and within a rank the
nearest, through depth = (rank + 0.5 * (z - nearest) / window) / n_ranks. It writes the winning face
(R32I), and into the near-tie image (R32I, atomic max of key_top - key) the best-priority element with
a surface between a third of its window and three windows behind the nearest: there the tie can turn
between texels (surfaces about a window apart, or rays so oblique that camera z changes fast).
Pass C (thin edges): the edges of faces whose smallest altitude is under thin_texels, as lines, where
they lie in front of pass A's surface by more than half their window (as in pass B) and the slack: a face
thinner than a texel (a box's side seen edge-on, a thin mullion, the rim of a plate on a wall) then shows
in the texels along it even when it covers no texel centre (R32I).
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
in vec3 in_normal;    // unit normal of the face, world frame (0: degenerate face)
in int in_rank;       // priority rank of the face's element
in int in_key;        // the element's place in (priority, element index) order
in int in_group;      // the element's copy group
uniform mat3 cam_from_local;
uniform vec3 cam_t;
uniform mat3 view_from_cam;
uniform mat4 clip_from_view;
out float z_cam;
flat out float plane_m;  // distance of the face's plane from the camera centre
flat out int rank;
flat out int key;
flat out int group;
void main() {
    vec3 p_cam = cam_from_local * in_position + cam_t;
    z_cam = p_cam.z;
    plane_m = abs(dot(cam_from_local * in_normal, p_cam));
    rank = in_rank;
    key = in_key;
    group = in_group;
    gl_Position = clip_from_view * vec4(view_from_cam * p_cam, 1.0);
}
"""

_NEAREST = """
#version 430
in float z_cam;
flat in float plane_m;
flat in int group;
uniform float depth_scale;  // 1 / (a distance beyond the farthest scene point), 1/m
uniform float ratio_cap;  // the largest z / h kept: every window is capped before it
layout(location = 0) out vec4 out_nearest;  // face, z, z / h, copy group
void main() {
    float ratio = z_cam < ratio_cap * plane_m ? z_cam / plane_m : ratio_cap;  // a normal distance to camera z
    out_nearest = vec4(float(gl_PrimitiveID), z_cam, ratio, float(group));
    gl_FragDepth = depth_scale / gl_FragCoord.w;  // 1 / w_clip is the view-frame z
}
"""

_TIES = """
#version 430
in float z_cam;
flat in int rank;
flat in int key;
flat in int group;
uniform sampler2D pass_a;  // face, z, z / h, copy group of the nearest surface
uniform float tie_m;
uniform float noise_m;
uniform float cap_m;
uniform float z_noise_m;  // float32 error of a vertex's camera z: 4 ulp of the scene's reach from the camera
uniform float n_ranks;
uniform int key_top;
layout(binding = 2, r32i) uniform coherent iimage2D near_tie;
layout(location = 0) out int out_face;
void main() {
    ivec2 texel = ivec2(gl_FragCoord.xy);
    vec4 a = texelFetch(pass_a, texel, 0);
    float slack = 1e-6 * abs(a.y) + z_noise_m;  // float32: the nearest fragment itself passes
    float window = min(cap_m, (float(group) == a.w ? tie_m : noise_m) * a.z);  // a copy (itself too) or not
    float behind = z_cam - a.y;
    if (behind > window / 3.0 && behind < 3.0 * window + slack) {
        imageAtomicMax(near_tie, texel, key_top - key);  // the best such element: the tie may turn to it
    }
    window += slack;
    if (behind > window) discard;
    out_face = gl_PrimitiveID;
    gl_FragDepth = (float(rank) + 0.5 * clamp(behind / window, 0.0, 1.0)) / n_ranks;
}
"""

_THIN_EDGES = """
#version 430
layout(triangles) in;
layout(line_strip, max_vertices = 4) out;
in float z_cam[];
flat in int group[];
out float z_edge;
flat out int edge_group;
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
        edge_group = group[k % 3];
        gl_PrimitiveID = gl_PrimitiveIDIn;
        EmitVertex();
    }
    EndPrimitive();
}
"""

_EDGES = """
#version 430
in float z_edge;
flat in int edge_group;
uniform sampler2D pass_a;
uniform float tie_m;
uniform float noise_m;
uniform float cap_m;
uniform float z_noise_m;
layout(location = 0) out int out_face;
void main() {
    vec4 a = texelFetch(pass_a, ivec2(gl_FragCoord.xy), 0);
    if (a.x >= 0.0) {
        float window = min(cap_m, (float(edge_group) == a.w ? tie_m : noise_m) * a.z);
        if (z_edge >= a.y - 0.5 * window - 1e-6 * a.y - z_noise_m) discard;  // on or behind the visible surface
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
