"""GLSL of the batched backend (GL 3.3 core + ARB_shader_viewport_layer_array).

Every instance of a draw is one view: its index into the per-view block is a per-instance
attribute (one multi-draw command per chunk and level of detail, whose base instance points
at the list of views that see that chunk at that level), and the vertex shader sends it to
that view's layer of a texture-array render target (gl_Layer), so that every view is drawn
with the same viewport, whatever else is in its batch. The projection maps OpenCV pixel rows
to framebuffer rows (row v of the image is row v of the layer, counted from the bottom), so a
readback is already top-down and front faces wind clockwise.

Shading follows pyrender's, so that both backends agree: "flat" is colour factor x texture x
vertex colour, unlit, with no sRGB conversion; "lit" is pyrender's metallic-roughness BRDF
(Schlick Fresnel, Smith-Schlick visibility, GGX distribution) for grey 0.75, metallic 0,
roughness 1, two directional lights of intensity 2 along and against the view direction,
ambient 0.1 and gamma 1/2.2, with the mesh's own (winding) face normal; "baked" is the grey
of the fixed light rig of base.baked_grey, rounded to 8 bits as the face colours would be.
"""
from __future__ import annotations

__all__ = ["vertex_shader", "fragment_shader", "id_vertex_shader", "id_fragment_shader"]

_VIEWS = """
layout(std140) uniform Views {
    mat4 clip_from_world[MAX_VIEWS];
    vec4 eye[MAX_VIEWS];    // camera centre, world
    vec4 fwd[MAX_VIEWS];    // optical axis (camera +z), world
};
"""


def vertex_shader(kind: str, max_views: int) -> str:
    """kind: "colour" (in_colour), "texture" (in_uv), "colour_texture" (both: a vertex-coloured
    group with baked levels of detail) or "plain" (positions only)."""
    colour, uv = "in vec4 in_colour;\nout vec4 v_colour;\n", "in vec2 in_uv;\nout vec2 v_uv;\n"
    attrs = {"colour": colour, "texture": uv, "colour_texture": colour + uv, "plain": ""}[kind]
    copy = {"colour": "v_colour = in_colour;", "texture": "v_uv = in_uv;",
            "colour_texture": "v_colour = in_colour; v_uv = in_uv;", "plain": ""}[kind]
    return f"""#version 330 core
#extension GL_ARB_shader_viewport_layer_array : require
#define MAX_VIEWS {max_views}
{_VIEWS}
in vec3 in_pos;
in int in_view;  // per instance: the view this instance draws (base instance + instance id)
{attrs}
out vec3 v_world;
flat out int v_view;
void main() {{
    int view = in_view;
    v_view = view;
    v_world = in_pos;
    {copy}
    gl_Layer = view;
    gl_Position = clip_from_world[view] * vec4(in_pos, 1.0);
}}
"""


_LIT = """
const float PI = 3.141592653589793;
const vec3 BASE = vec3(0.75);
const float AMBIENT = 0.1;
const float INTENSITY = 2.0;

vec3 brdf(vec3 n, vec3 v, vec3 l) {
    // metallic 0, roughness 1: f0 = 0.04, diffuse colour = 0.96 * base, alpha = 1.
    vec3 h = normalize(l + v);
    float nl = clamp(dot(n, l), 0.001, 1.0);
    float nv = clamp(abs(dot(n, v)), 0.001, 1.0);
    float vh = clamp(dot(v, h), 0.0, 1.0);
    vec3 f0 = vec3(0.04);
    vec3 F = f0 + (1.0 - f0) * pow(clamp(1.0 - vh, 0.0, 1.0), 5.0);
    float k = 0.5;  // (roughness + 1)^2 / 8
    float G = (nv / (nv * (1.0 - k) + k)) * (nl / (nl * (1.0 - k) + k));
    float D = 1.0 / PI;  // GGX with alpha = roughness^2 = 1 does not depend on n.h
    vec3 diffuse = (1.0 - F) * (BASE * 0.96) / PI;
    vec3 spec = F * G * D / (4.0 * nl * nv + 0.001);
    return nl * INTENSITY * (diffuse + spec);
}
"""

_BAKED = """
const vec3 W = vec3(0.5, 0.75, 1.0);
"""


def fragment_shader(kind: str, shading: str, max_views: int) -> str:
    """Fragment shader for a draw-group kind under a shading ("flat", "lit", "baked")."""
    head = f"""#version 330 core
#define MAX_VIEWS {max_views}
layout(std140) uniform Views {{
    mat4 clip_from_world[MAX_VIEWS];
    vec4 eye[MAX_VIEWS];
    vec4 fwd[MAX_VIEWS];
}};
in vec3 v_world;
flat in int v_view;
out vec4 frag;
"""
    if shading == "flat" and kind == "colour":
        return head + """in vec4 v_colour;
uniform vec4 factor;
void main() { frag = vec4(clamp((factor * v_colour).rgb, 0.0, 1.0), 1.0); }
"""
    if shading == "flat" and kind == "colour_texture":
        return head + """in vec4 v_colour;
in vec2 v_uv;
uniform vec4 factor;
uniform sampler2D tex;
void main() { frag = vec4(clamp((factor * v_colour * texture(tex, v_uv)).rgb, 0.0, 1.0), 1.0); }
"""
    if shading == "flat" and kind == "texture":
        return head + """in vec2 v_uv;
uniform vec4 factor;
uniform sampler2D tex;
void main() { frag = vec4(clamp((factor * texture(tex, v_uv)).rgb, 0.0, 1.0), 1.0); }
"""
    normal = """
    vec3 p = v_world;
    vec3 ng = normalize(cross(dFdx(p), dFdy(p)));  // the face's plane normal, either sign
    vec3 v = normalize(eye[v_view].xyz - p);
    if (dot(ng, eye[v_view].xyz - p) < 0.0) ng = -ng;  // towards the viewer
"""
    if shading == "lit":
        return head + _LIT + """void main() {""" + normal + """
    vec3 n = gl_FrontFacing ? ng : -ng;  // the winding normal, as pyrender's face normals
    vec3 f = fwd[v_view].xyz;
    vec3 c = brdf(n, v, -f) + brdf(n, v, f) + BASE * AMBIENT;
    frag = vec4(clamp(pow(c, vec3(1.0 / 2.2)), 0.0, 1.0), 1.0);
}
"""
    if shading == "baked":
        return head + _BAKED + """void main() {""" + normal + """
    float shade = 0.3 + 0.7 * clamp(dot(abs(ng), W) / length(W) * 1.2, 0.0, 1.0);
    float grey = floor(clamp(0.8 * shade * 255.0 + 0.5, 0.0, 255.0)) / 255.0;
    frag = vec4(vec3(grey), 1.0);
}
"""
    raise ValueError(f"no fragment shader for kind {kind!r} with shading {shading!r}")


def id_vertex_shader(max_views: int) -> str:
    """The chunk-id pass (BatchedRenderer.chunk_ids): positions only, and per instance the view
    and the chunk its command draws."""
    return f"""#version 330 core
#extension GL_ARB_shader_viewport_layer_array : require
#define MAX_VIEWS {max_views}
{_VIEWS}
in vec3 in_pos;
in int in_view;
in int in_chunk;
flat out int v_chunk;
void main() {{
    v_chunk = in_chunk;
    gl_Layer = in_view;
    gl_Position = clip_from_world[in_view] * vec4(in_pos, 1.0);
}}
"""


def id_fragment_shader() -> str:
    """Chunk index + 1 in the RGB bytes (little end first), alpha 1: exact in an RGBA8 target."""
    return """#version 330 core
flat in int v_chunk;
out vec4 frag;
void main() {
    int v = v_chunk + 1;
    frag = vec4(float(v & 255), float((v >> 8) & 255), float((v >> 16) & 255), 255.0) / 255.0;
}
"""
