"""Headless OpenGL renderer (moderngl on EGL / Mesa llvmpipe) for RGB + instance id + metric depth.

Conventions (the project's, see docs/architecture.md#conventions): OpenCV camera (x right, y down, z forward), poses are
4x4 model->camera in mm, intrinsics K are full 3x3, pixel centres at integer coordinates. The
projection maps image pixel (u, v) to GL window pixel (u, v): window x = u + 0.5 and window y =
v + 0.5, so GL row 0 is image row 0 and read-backs need no flip (triangle winding is mirrored, so
face culling stays off; the depth test resolves visibility).

One pass writes three things: shaded RGB (float), camera-space z of the visible surface (mm, from a
perspective-correct varying, so it is exact for planar triangles) and the instance id (float, exact
for small integers). With ``ssaa`` = a (odd) the pass runs at a*W x a*H with K scaled so that
sub-pixel ``a*u + a//2`` is centred exactly on image pixel u: RGB is the a x a box average (anti-
aliased), depth and ids are that centre sample (exact per pixel, no blending of ids).

``render_masks`` renders each instance alone (full silhouette, BOP ``mask``), on an enlarged canvas
when its projection leaves the image so that ``px_count_all`` and ``bbox_obj`` count the truncated
part as BOP's ``calc_gt_info`` does.

Lighting: ambient + up to 4 directional lights (Lambert + Blinn-Phong specular), per-draw albedo
gain/bias, optional texture (planes) multiplied into the vertex colour. Vertex colours, textures and
the background are 8-bit sRGB: they are linearised (x^2.2) before shading, so the RGB output is
linear light; ``synth_sensor.apply_sensor`` applies the display encoding (gamma ~2.2).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

from crt6d.model.data.mesh import Mesh

__all__ = ["DrawItem", "Lighting", "RenderOutput", "Renderer", "projection_matrix", "vertex_normals"]

MAX_LIGHTS = 4

_VS = """
#version 330
uniform mat4 u_mv;     // model -> camera (mm)
uniform mat4 u_proj;   // camera -> clip
uniform float u_vjitter;   // per-vertex albedo jitter amplitude
uniform float u_vseed;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec4 p = u_mv * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(u_mv) * in_normal;   // rotation only (rigid poses)
    float h = fract(sin(float(gl_VertexID) * 12.9898 + u_vseed * 78.233) * 43758.5453);
    // 8-bit colours are sRGB-encoded: shade in linear light (the sensor model encodes again)
    v_color = pow(in_color, vec3(2.2)) * (1.0 + u_vjitter * (h - 0.5));
    v_uv = in_uv;
    gl_Position = u_proj * p;
}
"""

_FS = """
#version 330
uniform float u_id;
uniform vec3 u_gain;
uniform vec3 u_bias;
uniform float u_spec;
uniform float u_shininess;
uniform bool u_use_tex;
uniform bool u_two_sided;
uniform sampler2D u_tex;
uniform vec3 u_ambient;
uniform int u_n_lights;
uniform vec3 u_light_dir[4];   // towards the light, camera frame, unit
uniform vec3 u_light_col[4];
uniform bool u_shadow;          // light 0 casts shadows from the shadow map
uniform sampler2DShadow u_shadow_map;  // hardware compare + bilinear PCF
uniform mat4 u_light_vp;        // camera -> light clip (orthographic)
uniform float u_shadow_texel;
uniform float u_shadow_strength;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_zid;
float shadowed(vec3 N) {
    vec3 p = (u_light_vp * vec4(v_pos, 1.0)).xyz * 0.5 + 0.5;
    if (p.x <= 0.0 || p.x >= 1.0 || p.y <= 0.0 || p.y >= 1.0 || p.z >= 1.0) return 0.0;
    float ndl = max(dot(N, u_light_dir[0]), 0.0);
    float bias = u_shadow_texel * (1.5 + 3.0 * sqrt(1.0 - ndl * ndl) / max(ndl, 0.2));
    return 1.0 - texture(u_shadow_map, vec3(p.xy, p.z - bias));
}
void main() {
    vec3 albedo = v_color;
    if (u_use_tex) albedo *= pow(texture(u_tex, v_uv).rgb, vec3(2.2));
    albedo = clamp(albedo * u_gain + u_bias, 0.0, 1.0);
    vec3 V = normalize(-v_pos);
    vec3 N = normalize(v_normal);
    if (u_two_sided && dot(N, V) < 0.0) N = -N;
    vec3 c = albedo * u_ambient;
    for (int i = 0; i < u_n_lights; ++i) {
        vec3 L = u_light_dir[i];
        float ndl = max(dot(N, L), 0.0);
        vec3 H = normalize(L + V);
        float s = ndl > 0.0 ? pow(max(dot(N, H), 0.0), u_shininess) : 0.0;
        float lit = (i == 0 && u_shadow && ndl > 0.0) ? 1.0 - u_shadow_strength * shadowed(N) : 1.0;
        c += lit * u_light_col[i] * (albedo * ndl + u_spec * s);
    }
    f_color = vec4(c, 1.0);
    f_zid = vec2(v_pos.z, u_id);
}
"""

_MASK_VS = """
#version 330
uniform mat4 u_mv;
uniform mat4 u_proj;
in vec3 in_pos;
void main() { gl_Position = u_proj * (u_mv * vec4(in_pos, 1.0)); }
"""

_MASK_FS = """
#version 330
layout(location = 0) out float f_mask;
void main() { f_mask = 1.0; }
"""

_BG_VS = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.0, 1.0); }
"""

_BG_FS = """
#version 330
uniform sampler2D u_tex;
uniform vec2 u_size;
uniform vec3 u_gain;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_zid;
void main() {
    f_color = vec4(pow(texture(u_tex, gl_FragCoord.xy / u_size).rgb, vec3(2.2)) * u_gain, 1.0);
    f_zid = vec2(0.0, 0.0);
}
"""


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenCV K -> GL clip matrix with window pixel (u + 0.5, v + 0.5) for image pixel (u, v)."""
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0], P[0, 1], P[0, 2] = 2 * fx / width, 2 * s / width, 2 * (cx + 0.5) / width - 1
    P[1, 1], P[1, 2] = 2 * fy / height, 2 * (cy + 0.5) / height - 1
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V,3] (unit; zero-area vertices get +z)."""
    v = vertices.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    vn = np.where(norm > 0, vn / np.maximum(norm, 1e-30), np.array([0.0, 0.0, 1.0]))
    return vn.astype(np.float32)



def _preload_triton() -> None:
    """Import triton (when installed) before the first EGL context: loading triton's CUDA libraries
    *after* Mesa's EGL is initialised segfaults the process (seen with torch 2.15 CUDA wheels), which
    would hit any later ``import torchvision`` / torch._dynamo in the same process."""
    import importlib.util
    import sys

    if "triton" in sys.modules or importlib.util.find_spec("triton") is None:
        return
    try:
        import triton  # noqa: F401
    except Exception:  # pragma: no cover - a broken triton is not our concern here
        pass

def _current(method):
    """Run a Renderer method with the renderer's own GL context current.

    moderngl issues GL calls on whatever context the thread has current; it does not switch to the
    context that owns the objects. Creating any other standalone context (another Renderer, an EGL
    probe) makes that one current, and releasing it leaves a destroyed context current, so a cached
    Renderer would then draw into and read from a context that does not hold its buffers: garbage
    masks and depth, different on every processor. Making ``self.ctx`` current before each
    operation removes that dependence on what ran before. Only the entering half of moderngl's
    ``with ctx`` is used: its exit does not restore the previous context (nested exits leave no
    context current), and the renderer's context is current after construction anyway.
    """

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        self.ctx.__enter__()  # make current (idempotent; no matching exit, see above)
        return method(self, *args, **kwargs)

    return wrapper


@dataclasses.dataclass
class DrawItem:
    """One object to draw: mesh key, model->camera pose [4,4] (mm), instance id (0 = not labelled)."""

    key: str
    pose: np.ndarray
    inst_id: int = 0
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    specular: float = 0.2
    shininess: float = 16.0
    texture: str | None = None
    two_sided: bool = False
    casts_shadow: bool = True
    vertex_jitter: float = 0.0   # relative per-vertex albedo noise (pseudo-random per vertex index)
    jitter_seed: float = 0.0


@dataclasses.dataclass
class Lighting:
    """Ambient colour + directional lights (directions towards the light, camera frame)."""

    ambient: tuple[float, float, float] = (0.3, 0.3, 0.3)
    directions: Sequence[Sequence[float]] = ((0.0, -0.5, -1.0),)
    colors: Sequence[Sequence[float]] = ((0.8, 0.8, 0.8),)
    # light 0 casts shadows of the items with ``casts_shadow`` inside the sphere (camera frame, mm)
    shadow_centre: Sequence[float] | None = None
    shadow_radius: float = 500.0
    shadow_strength: float = 1.0


@dataclasses.dataclass
class RenderOutput:
    """rgb [H,W,3] float32 linear light (may exceed 1); depth [H,W] float32 mm (0 = nothing); inst [H,W] int32."""

    rgb: np.ndarray
    depth: np.ndarray
    inst: np.ndarray


@dataclasses.dataclass
class MaskOutput:
    """Full silhouette of one instance: in-image mask [H,W] bool, pixel count incl. the truncated
    part, bbox [x, y, w, h] of the whole silhouette (may leave the image; [-1]*4 when empty)."""

    mask: np.ndarray
    px_count_all: int
    bbox_obj: list[int]


class Renderer:
    """Owns one standalone EGL context. Not thread-safe; create one per process.

    ``width``/``height``: output size; ``ssaa``: odd supersampling factor for RGB (1 = off);
    ``near``/``far``: clip planes in mm.
    """

    def __init__(self, width: int, height: int, ssaa: int = 1, near: float = 10.0, far: float = 20000.0,
                 backend: str = "egl") -> None:
        import moderngl

        if ssaa < 1 or ssaa % 2 == 0:
            raise ValueError(f"ssaa must be an odd integer >= 1, got {ssaa}")
        self.width, self.height, self.ssaa = int(width), int(height), int(ssaa)
        self.near, self.far = float(near), float(far)
        _preload_triton()
        self.ctx = moderngl.create_standalone_context(backend=backend)
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.mask_prog = ctx.program(vertex_shader=_MASK_VS, fragment_shader=_MASK_FS)
        self.bg_prog = ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS)
        W, H = self.width * self.ssaa, self.height * self.ssaa
        self._color = ctx.texture((W, H), 4, dtype="f4")
        self._zid = ctx.texture((W, H), 2, dtype="f4")
        self._depth = ctx.depth_renderbuffer((W, H))
        self.fbo = ctx.framebuffer([self._color, self._zid], self._depth)
        # mask canvas: up to 3x the image in each direction (truncated objects)
        self._mask_size = (3 * self.width, 3 * self.height)
        self._mask_tex = ctx.renderbuffer(self._mask_size, 1, dtype="f1")
        self._mask_depth = ctx.depth_renderbuffer(self._mask_size)
        self.mask_fbo = ctx.framebuffer([self._mask_tex], self._mask_depth)
        self._shadow_size = 1024
        self._shadow_tex = ctx.depth_texture((self._shadow_size, self._shadow_size))
        self._shadow_tex.compare_func = "<="
        self._shadow_tex.repeat_x = self._shadow_tex.repeat_y = False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self._shadow_tex)
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32)
        self._bg_vbo = ctx.buffer(quad.tobytes())
        self._bg_vao = ctx.vertex_array(self.bg_prog, [(self._bg_vbo, "2f", "in_xy")])
        self._meshes: dict[str, tuple] = {}
        self._vertices: dict[str, np.ndarray] = {}
        self._textures: dict[str, object] = {}

    # -- resources -------------------------------------------------------------------------------

    @_current
    def add_mesh(self, key: str, mesh: Mesh, uv: np.ndarray | None = None) -> None:
        """Upload ``mesh`` (colours default to mid grey; missing normals are computed)."""
        self.remove_mesh(key)
        v = mesh.vertices.astype(np.float32)
        n = mesh.normals if mesh.normals is not None else vertex_normals(mesh.vertices, mesh.faces)
        c = (mesh.colors.astype(np.float32) / 255.0 if mesh.colors is not None
             else np.full((len(v), 3), 0.6, np.float32))
        t = np.zeros((len(v), 2), np.float32) if uv is None else np.asarray(uv, np.float32)
        data = np.concatenate([v, n.astype(np.float32), c, t], axis=1)
        vbo = self.ctx.buffer(np.ascontiguousarray(data).tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(mesh.faces.astype(np.int32)).tobytes())
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")],
                                    index_buffer=ibo, index_element_size=4)
        mvao = self.ctx.vertex_array(self.mask_prog, [(vbo, "3f 32x", "in_pos")], index_buffer=ibo,
                                     index_element_size=4)
        self._meshes[key] = (vbo, ibo, vao, mvao)
        self._vertices[key] = v

    @_current
    def remove_mesh(self, key: str) -> None:
        res = self._meshes.pop(key, None)
        self._vertices.pop(key, None)
        if res is not None:
            for r in reversed(res):
                r.release()

    @_current
    def add_texture(self, key: str, image: np.ndarray) -> None:
        """Upload an HxWx3 uint8 texture (row 0 = v 0); repeat wrap, mipmapped."""
        self.remove_texture(key)
        img = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
        tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
        tex.build_mipmaps()
        tex.repeat_x = tex.repeat_y = True
        self._textures[key] = tex

    @_current
    def remove_texture(self, key: str) -> None:
        tex = self._textures.pop(key, None)
        if tex is not None:
            tex.release()

    def clear_resources(self, prefix: str) -> None:
        """Release every mesh and texture whose key starts with ``prefix``."""
        for k in [k for k in self._meshes if k.startswith(prefix)]:
            self.remove_mesh(k)
        for k in [k for k in self._textures if k.startswith(prefix)]:
            self.remove_texture(k)

    def release(self) -> None:
        self.ctx.release()

    # -- rendering -------------------------------------------------------------------------------

    def _set(self, prog, name: str, value) -> None:
        if name in prog:
            prog[name].value = value

    @staticmethod
    def _gl_matrix(m: np.ndarray) -> bytes:
        return np.ascontiguousarray(np.asarray(m, np.float32).T).tobytes()  # column-major

    @_current
    def render(self, items: Sequence[DrawItem], K: np.ndarray, lighting: Lighting,
               background: str | None = None, background_gain=(1.0, 1.0, 1.0)) -> RenderOutput:
        """Render ``items`` with intrinsics ``K`` (image size of the renderer) over a background
        texture (stretched to the image, depth 0, id 0) or black."""
        a = self.ssaa
        W, H = self.width * a, self.height * a
        light_vp = self._shadow_pass(items, lighting) if lighting.shadow_centre is not None else None
        Ks = np.asarray(K, np.float64).copy()
        Ks[:2] *= a
        Ks[0, 2] += (a - 1) / 2
        Ks[1, 2] += (a - 1) / 2
        ctx = self.ctx
        self.fbo.use()
        ctx.viewport = (0, 0, W, H)
        ctx.disable(ctx.CULL_FACE | ctx.BLEND)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        if background is not None:
            ctx.disable(ctx.DEPTH_TEST)
            self._textures[background].use(0)
            self.bg_prog["u_tex"].value = 0
            self.bg_prog["u_size"].value = (float(W), float(H))
            self.bg_prog["u_gain"].value = tuple(float(x) for x in background_gain)
            self._bg_vao.render(ctx.TRIANGLE_STRIP)
        ctx.enable(ctx.DEPTH_TEST)
        p = self.prog
        p["u_proj"].write(self._gl_matrix(projection_matrix(Ks, W, H, self.near, self.far)))
        n_l = min(len(lighting.directions), MAX_LIGHTS)
        dirs = np.zeros((MAX_LIGHTS, 3), np.float32)
        cols = np.zeros((MAX_LIGHTS, 3), np.float32)
        for i in range(n_l):
            d = np.asarray(lighting.directions[i], np.float64)
            dirs[i] = d / max(np.linalg.norm(d), 1e-12)
            cols[i] = lighting.colors[i]
        p["u_light_dir"].write(dirs.tobytes())
        p["u_light_col"].write(cols.tobytes())
        p["u_n_lights"].value = n_l
        p["u_ambient"].value = tuple(float(x) for x in lighting.ambient)
        self._set(p, "u_tex", 0)
        p["u_shadow"].value = light_vp is not None
        if light_vp is not None:
            self._shadow_tex.use(1)
            p["u_shadow_map"].value = 1
            p["u_light_vp"].write(self._gl_matrix(light_vp))
            p["u_shadow_texel"].value = 1.0 / self._shadow_size
            p["u_shadow_strength"].value = float(lighting.shadow_strength)
        for it in items:
            vao = self._meshes[it.key][2]
            p["u_mv"].write(self._gl_matrix(it.pose))
            p["u_id"].value = float(it.inst_id)
            p["u_gain"].value = tuple(float(x) for x in it.gain)
            p["u_bias"].value = tuple(float(x) for x in it.bias)
            p["u_spec"].value = float(it.specular)
            p["u_shininess"].value = float(it.shininess)
            p["u_two_sided"].value = bool(it.two_sided)
            p["u_vjitter"].value = float(it.vertex_jitter)
            p["u_vseed"].value = float(it.jitter_seed)
            use_tex = it.texture is not None
            p["u_use_tex"].value = use_tex
            if use_tex:
                self._textures[it.texture].use(0)
            vao.render()
        rgb = np.frombuffer(self.fbo.read(components=4, attachment=0, dtype="f4"), np.float32)
        zid = np.frombuffer(self.fbo.read(components=2, attachment=1, dtype="f4"), np.float32)
        rgb = rgb.reshape(H, W, 4)[..., :3]
        zid = zid.reshape(H, W, 2)
        if a > 1:
            rgb = rgb.reshape(self.height, a, self.width, a, 3).mean(axis=(1, 3))
            zid = zid[a // 2::a, a // 2::a]
        depth = np.ascontiguousarray(zid[..., 0])
        inst = np.rint(zid[..., 1]).astype(np.int32)
        return RenderOutput(np.ascontiguousarray(rgb, dtype=np.float32), depth, inst)

    def _shadow_pass(self, items: Sequence[DrawItem], lighting: Lighting) -> np.ndarray:
        """Depth map of the shadow casters seen from light 0 (orthographic); -> camera->light clip."""
        L = np.asarray(lighting.directions[0], np.float64)
        f = -L / np.linalg.norm(L)  # the light travels along f
        helper = np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(helper, f)
        x /= np.linalg.norm(x)
        y = np.cross(f, x)
        c = np.asarray(lighting.shadow_centre, np.float64)
        r = float(lighting.shadow_radius)
        V = np.eye(4)
        V[:3, :3] = np.stack([x, y, f]) / r
        V[:3, 3] = -V[:3, :3] @ c
        ctx = self.ctx
        self.shadow_fbo.use()
        ctx.viewport = (0, 0, self._shadow_size, self._shadow_size)
        self.shadow_fbo.clear(depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        self.mask_prog["u_proj"].write(self._gl_matrix(V))
        for it in items:
            if it.casts_shadow:
                self.mask_prog["u_mv"].write(self._gl_matrix(it.pose))
                self._meshes[it.key][3].render()
        return V

    @_current
    def render_masks(self, items: Sequence[DrawItem], K: np.ndarray) -> list[MaskOutput]:
        """Full silhouette of every item rendered alone at the output resolution (exact, no AA)."""
        ctx = self.ctx
        W, H = self.width, self.height
        out = []
        self.mask_fbo.use()
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE | ctx.BLEND)
        for it in items:
            v = self._vertices[it.key]
            pc = v @ it.pose[:3, :3].T + it.pose[:3, 3]
            front = pc[:, 2] > self.near
            if not np.any(front):
                out.append(MaskOutput(np.zeros((H, W), bool), 0, [-1, -1, -1, -1]))
                continue
            uv = pc[front, :2] / pc[front, 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
            lo, hi = np.floor(uv.min(0)) - 2, np.ceil(uv.max(0)) + 2
            pad_l = int(np.clip(-lo[0], 0, W))
            pad_t = int(np.clip(-lo[1], 0, H))
            pad_r = int(np.clip(hi[0] - (W - 1), 0, W))
            pad_b = int(np.clip(hi[1] - (H - 1), 0, H))
            cw, ch = W + pad_l + pad_r, H + pad_t + pad_b
            Kc = np.asarray(K, np.float64).copy()
            Kc[0, 2] += pad_l
            Kc[1, 2] += pad_t
            ctx.viewport = (0, 0, cw, ch)
            ctx.scissor = (0, 0, cw, ch)
            self.mask_fbo.clear(0.0, depth=1.0, viewport=(0, 0, cw, ch))
            self.mask_prog["u_proj"].write(self._gl_matrix(projection_matrix(Kc, cw, ch, self.near, self.far)))
            self.mask_prog["u_mv"].write(self._gl_matrix(it.pose))
            self._meshes[it.key][3].render()
            m = np.frombuffer(self.mask_fbo.read(viewport=(0, 0, cw, ch), components=1, dtype="f1"), np.uint8)
            m = m.reshape(ch, cw) > 0
            ctx.scissor = None
            ys, xs = np.nonzero(m)
            if len(xs) == 0:
                out.append(MaskOutput(np.zeros((H, W), bool), 0, [-1, -1, -1, -1]))
                continue
            x0, y0 = int(xs.min()) - pad_l, int(ys.min()) - pad_t
            bbox = [x0, y0, int(xs.max()) - pad_l - x0 + 1, int(ys.max()) - pad_t - y0 + 1]
            inside = np.ascontiguousarray(m[pad_t:pad_t + H, pad_l:pad_l + W])
            out.append(MaskOutput(inside, int(len(xs)), bbox))
        return out
