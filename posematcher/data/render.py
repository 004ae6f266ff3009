"""Offscreen OpenGL renderer (moderngl over EGL; headless Mesa works) in the OpenCV camera convention.

``Renderer.render(obj, K, R, t, light)`` returns RGB uint8 [H, W, 3], depth float32 [H, W] (camera z in mm, 0 where
empty) and mask bool [H, W]. One GL context per process, created lazily and reused across frames (a DataLoader
worker creates its own on first use; EGL does not survive ``fork`` after the parent made a context, which is
refused with a clear error: use ``spawn`` workers then); object meshes and textures stay on the GPU in a small LRU cache.
The projection maps pixel centres exactly: the pixel at column u, row v samples the ray of (u, v) through ``K``.
No anti-aliasing, so mask, depth and colour agree pixel by pixel.

Random lighting (``random_light``) and random backgrounds (``BackgroundSampler``: material images, noise, stripes,
checkers, other renders) are composited outside the mask.

Example:
    >>> import trimesh
    >>> from posematcher.data.objects import ObjectModel
    >>> obj = ObjectModel.from_trimesh(trimesh.creation.box((0.1, 0.1, 0.1)), "box", unit_scale=1000.0)
    >>> K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    >>> out = Renderer(320, 240).render(obj, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
    >>> out.rgb.shape, float(out.depth[120, 160])                       # the near face is at z = 950 mm
    ((240, 320, 3), 950.0)
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .geometry import check_K, check_pose
from .objects import ObjectModel
from .textures import load_material_images, material_image_paths, procedural_texture, value_noise

__all__ = ["Renderer", "RenderOutput", "Light", "random_light", "BackgroundSampler", "projection_matrix",
           "gl_context", "EGL_HINT"]

EGL_HINT = ("headless OpenGL (EGL) is unavailable: install Mesa's EGL and DRI drivers "
            "(apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) and the moderngl pip package")

_VERT = """
#version 330
uniform mat4 P;
uniform mat3 R;
uniform vec3 t;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_color;
out vec3 v_cam;
out vec3 v_ncam;
out vec3 v_obj;
out vec3 v_nobj;
out vec2 v_uv;
out vec3 v_color;
void main() {
    vec3 pc = R * in_pos + t;
    v_cam = pc;
    v_ncam = R * in_normal;
    v_obj = in_pos;
    v_nobj = in_normal;
    v_uv = in_uv;
    v_color = in_color;
    gl_Position = P * vec4(pc, 1.0);
}
"""

_FRAG = """
#version 330
uniform int mode;            // 0: uv texture, 1: triplanar texture, 2: vertex colours
uniform sampler2D tex;
uniform float tri_scale;     // mm per texture tile (triplanar)
uniform vec3 light_dir;      // camera frame, from the surface towards the light
uniform vec3 light_color;
uniform float ambient;
uniform float diffuse;
uniform float specular;
uniform float shininess;
in vec3 v_cam;
in vec3 v_ncam;
in vec3 v_obj;
in vec3 v_nobj;
in vec2 v_uv;
in vec3 v_color;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
void main() {
    vec3 albedo;
    if (mode == 0) {
        albedo = texture(tex, v_uv).rgb;
    } else if (mode == 1) {
        vec3 w = pow(abs(normalize(v_nobj)), vec3(4.0));
        w /= (w.x + w.y + w.z + 1e-6);
        vec3 p = v_obj / tri_scale;
        albedo = w.x * texture(tex, p.yz).rgb + w.y * texture(tex, p.xz).rgb + w.z * texture(tex, p.xy).rgb;
    } else {
        albedo = v_color;
    }
    vec3 n = normalize(v_ncam);
    vec3 view = normalize(-v_cam);
    if (dot(n, view) < 0.0) n = -n;
    vec3 L = normalize(light_dir);
    float nl = max(dot(n, L), 0.0);
    vec3 h = normalize(L + view);
    float sp = nl > 0.0 ? pow(max(dot(n, h), 0.0), shininess) : 0.0;
    vec3 c = albedo * (ambient + diffuse * nl) * light_color + specular * sp * light_color;
    f_color = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_depth = v_cam.z;
}
"""


@dataclass(frozen=True)
class Light:
    """A directional light in the camera frame plus ambient (Phong shading)."""
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)   # towards the light; default: from the camera
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.4
    diffuse: float = 0.6
    specular: float = 0.1
    shininess: float = 30.0


def random_light(rng: np.random.Generator) -> Light:
    """A random light from the camera's hemisphere, random intensities and a slightly tinted colour."""
    d = rng.normal(size=3)
    d[2] = -abs(d[2]) - 0.3
    d /= np.linalg.norm(d)
    tint = np.clip(1.0 + rng.normal(scale=0.08, size=3), 0.7, 1.2)
    return Light(direction=tuple(float(x) for x in d), color=tuple(float(x) for x in tint),
                 ambient=float(rng.uniform(0.15, 0.6)), diffuse=float(rng.uniform(0.4, 1.0)),
                 specular=float(rng.uniform(0.0, 0.4)), shininess=float(rng.uniform(5.0, 80.0)))


@dataclass
class RenderOutput:
    """``rgb`` uint8 [H, W, 3], ``depth`` float32 [H, W] (mm; 0 = no object), ``mask`` bool [H, W]."""
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL clip matrix [4, 4] for OpenCV intrinsics, such that framebuffer row v is image row v and the centre
    of pixel (u, v) samples exactly the ray K^-1 [u, v, 1] (GL pixel centres are at +0.5)."""
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0], P[0, 1], P[0, 2] = 2 * fx / width, 2 * s / width, (2 * cx + 1) / width - 1
    P[1, 1], P[1, 2] = 2 * fy / height, (2 * cy + 1) / height - 1
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


_CTX: dict = {}


def gl_context():
    """The process's moderngl EGL context (created on first use, then reused).
    Raises RuntimeError with the apt hint when EGL is unavailable, and in a child forked after its parent
    created a context (EGL is not fork-safe: use spawn)."""
    pid = os.getpid()
    if _CTX.get("pid") is not None and _CTX["pid"] != pid:
        # Mesa/EGL is not fork-safe: a child of a process that created a context hangs creating its own.
        raise RuntimeError("posematcher.data.render: this process was forked after its parent created a GL "
                           "context; EGL contexts do not survive fork. Render in the child only (create no "
                           "Renderer before forking), or start workers with the 'spawn' or 'forkserver' method "
                           "(DataLoader(multiprocessing_context='spawn'))")
    if _CTX.get("pid") != pid:
        try:
            import moderngl
        except ImportError as exc:
            raise RuntimeError(EGL_HINT + f" ({exc})") from exc
        try:
            ctx = moderngl.create_standalone_context(backend="egl", require=330)
        except Exception as exc:
            raise RuntimeError(EGL_HINT + f" ({type(exc).__name__}: {exc})") from exc
        _CTX.clear()
        _CTX.update(pid=pid, ctx=ctx, prog=None)
    return _CTX["ctx"]


def _program():
    ctx = gl_context()
    if _CTX.get("prog") is None:
        _CTX["prog"] = ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
    return _CTX["prog"]


class _GpuMesh:
    def __init__(self, ctx, prog, obj: ObjectModel):
        V = len(obj.vertices)
        uv = obj.uv if obj.uv is not None else np.zeros((V, 2), np.float32)
        col = (obj.vertex_colors.astype(np.float32) / 255.0 if obj.vertex_colors is not None
               else np.ones((V, 3), np.float32))
        data = np.concatenate([obj.vertices, obj.normals, uv, col], 1).astype("f4")
        self.vbo = ctx.buffer(data.tobytes())
        self.ibo = ctx.buffer(obj.faces.astype("i4").tobytes())
        self.vao = ctx.vertex_array(prog, [(self.vbo, "3f 3f 2f 3f", "in_pos", "in_normal", "in_uv", "in_color")],
                                    index_buffer=self.ibo, index_element_size=4)
        img = obj.texture if obj.texture is not None else np.full((4, 4, 3), 255, np.uint8)
        img = np.ascontiguousarray(np.flipud(img))   # GL texture row 0 = v 0 = the bottom of the image
        self.tex = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes(), alignment=1)
        self.tex.build_mipmaps()
        import moderngl

        self.tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self.tex.repeat_x = self.tex.repeat_y = True
        self.mode = {"uv": 0, "triplanar": 1, "vertex": 2}[obj.texture_mode]
        self.scale = float(obj.triplanar_scale)

    def release(self):
        for r in (self.vao, self.vbo, self.ibo, self.tex):
            r.release()


class Renderer:
    """Renders one object per frame at ``width`` x ``height`` (see the module doc). ``cache_size`` objects stay
    on the GPU (least recently used evicted)."""

    def __init__(self, width: int = 640, height: int = 480, cache_size: int = 32):
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
                and width > 0 and height > 0):
            raise ValueError(f"width, height: expected positive integers, got {width!r}, {height!r}")
        self.width, self.height = int(width), int(height)
        self.cache_size = int(cache_size)
        self._meshes: OrderedDict[int, tuple[ObjectModel, _GpuMesh]] = OrderedDict()
        self._fbo = None
        self._pid = None

    def _setup(self):
        ctx = gl_context()
        if self._pid != os.getpid():   # new process (fork): the GL objects of the parent are not ours
            self._meshes.clear()
            self._fbo = None
            self._pid = os.getpid()
        if self._fbo is None:
            size = (self.width, self.height)
            self._color = ctx.renderbuffer(size, 4)
            self._zbuf = ctx.renderbuffer(size, 1, dtype="f4")
            self._depth = ctx.depth_renderbuffer(size)
            self._fbo = ctx.framebuffer(color_attachments=[self._color, self._zbuf], depth_attachment=self._depth)
        return ctx

    def _mesh(self, obj: ObjectModel) -> _GpuMesh:
        key = id(obj)
        hit = self._meshes.get(key)
        if hit is not None and hit[0] is obj:
            self._meshes.move_to_end(key)
            return hit[1]
        if hit is not None:
            hit[1].release()
        gm = _GpuMesh(gl_context(), _program(), obj)
        self._meshes[key] = (obj, gm)
        while len(self._meshes) > self.cache_size:
            _, (_, old) = self._meshes.popitem(last=False)
            old.release()
        return gm

    def render(self, obj: ObjectModel, K: np.ndarray, R: np.ndarray, t: np.ndarray, light: Light | None = None,
               background: np.ndarray | Sequence[int] | None = None) -> RenderOutput:
        """Renders ``obj`` at the object-to-camera pose (R [3, 3], t [3] mm) with intrinsics K [3, 3].

        ``background``: uint8 image [H, W, 3], an RGB triple, or None (black)."""
        import moderngl

        if not isinstance(obj, ObjectModel):
            raise TypeError(f"obj: expected an ObjectModel, got {type(obj).__name__}")
        K = check_K(K)
        R, t = check_pose(R, t)
        light = light or Light()
        ctx = self._setup()
        gm = self._mesh(obj)
        prog = _program()
        zc = float(t[2])
        near = max(1.0, zc - 1.5 * obj.diameter)
        far = max(near + 1.0, zc + 1.5 * obj.diameter)
        prog["P"].write(projection_matrix(K, self.width, self.height, near, far).T.astype("f4").tobytes())
        prog["R"].write(R.T.astype("f4").tobytes())
        prog["t"].value = tuple(float(x) for x in t)
        prog["mode"].value = gm.mode
        prog["tri_scale"].value = gm.scale
        prog["light_dir"].value = tuple(float(x) for x in light.direction)
        prog["light_color"].value = tuple(float(x) for x in light.color)
        for k in ("ambient", "diffuse", "specular", "shininess"):
            prog[k].value = float(getattr(light, k))
        prog["tex"].value = 0
        gm.tex.use(0)
        self._fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        gm.vao.render(moderngl.TRIANGLES)
        H, W = self.height, self.width
        rgb = np.frombuffer(self._fbo.read(components=3, attachment=0, alignment=1), np.uint8).reshape(H, W, 3)
        depth = np.frombuffer(self._fbo.read(components=1, attachment=1, dtype="f4", alignment=1),
                              np.float32).reshape(H, W).copy()
        mask = depth > 0
        depth[~mask] = 0.0
        rgb = rgb.copy()
        if background is not None:
            bg = np.asarray(background, dtype=np.uint8)
            if bg.ndim == 1:
                rgb[~mask] = bg[:3]
            elif bg.shape[:2] == (H, W):
                rgb[~mask] = bg[..., :3][~mask]
            else:
                raise ValueError(f"background: expected an RGB triple or an image [{H}, {W}, 3], got "
                                 f"{list(bg.shape)}")
        return RenderOutput(rgb=rgb, depth=depth, mask=mask)

    def release(self):
        for _, gm in self._meshes.values():
            gm.release()
        self._meshes.clear()
        if self._fbo is not None:
            for r in (self._fbo, self._color, self._zbuf, self._depth):
                r.release()
            self._fbo = None


class BackgroundSampler:
    """Random backgrounds: material images (by default the training materials of
    :func:`~posematcher.data.textures.material_image_paths`: robosuite's, never the LIBERO evaluation textures),
    fractal noise, procedural patterns, solid colours and, once some are added with :meth:`add`, crops of other
    renders.

    ``materials`` (RGB uint8 images or image paths) defaults to the installed material images; pass ``()`` for
    procedural only (then the result depends on nothing installed)."""

    KINDS = ("material", "noise", "pattern", "solid", "render")

    def __init__(self, materials: Sequence[np.ndarray | str] | None = None, pool_size: int = 32,
                 material_size: int = 512):
        # images or paths (decoded on first use, so creating a sampler in each DataLoader worker is cheap)
        self.materials = tuple(material_image_paths() if materials is None else materials)
        self.material_size = int(material_size)
        self._decoded: dict[int, np.ndarray | None] = {}
        self.pool: list[np.ndarray] = []
        self.pool_size = int(pool_size)

    def material(self, i: int) -> np.ndarray | None:
        """Material image ``i`` as RGB uint8 [S, S, 3] (None if its file does not decode)."""
        m = self.materials[i]
        if isinstance(m, np.ndarray):
            return m
        if i not in self._decoded:
            imgs = load_material_images((m,), self.material_size)
            self._decoded[i] = imgs[0] if imgs else None
        return self._decoded[i]

    def add(self, rgb: np.ndarray) -> None:
        """Adds a render to the pool of 'other renders' backgrounds (a ring buffer of ``pool_size``)."""
        if len(self.pool) >= self.pool_size:
            self.pool.pop(0)
        self.pool.append(np.asarray(rgb, np.uint8).copy())

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        import cv2

        kinds = [k for k in self.KINDS if (k != "material" or self.materials) and (k != "render" or self.pool)]
        p = np.array([{"material": 3, "noise": 2, "pattern": 2, "solid": 0.5, "render": 1.5}[k] for k in kinds])
        kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
        img = self.material(int(rng.integers(0, len(self.materials)))) if kind == "material" else None
        if kind == "material" and img is None:
            kind = "noise"
        if kind == "material":
            reps = int(rng.integers(1, 4))
            img = np.tile(img, (reps, reps, 1))
            out = cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)
            hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV).astype(np.int16)
            hsv[..., 0] = (hsv[..., 0] + int(rng.integers(0, 180))) % 180
            out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
        elif kind == "noise":
            h2, w2 = (height + 1) // 2, (width + 1) // 2    # at half resolution (smooth anyway), then upsampled
            t = value_noise(rng, h2, w2, octaves=int(rng.integers(3, 8)), base=int(rng.integers(2, 12)))
            cols = rng.uniform(0, 1, size=(int(rng.integers(2, 5)), 3))
            xs = np.linspace(0, 1, len(cols))
            out = (np.stack([np.interp(t, xs, cols[:, c]) for c in range(3)], -1) * 255).astype(np.uint8)
            out = cv2.resize(out, (width, height), interpolation=cv2.INTER_LINEAR)
        elif kind == "pattern":
            mats = [x for x in (self.material(int(rng.integers(0, len(self.materials)))),) if x is not None] \
                if self.materials else []
            tile = procedural_texture(rng, 256, kind=("stripes", "checker", "dots", "mix")[int(rng.integers(0, 4))],
                                      materials=mats)
            out = cv2.resize(tile, (width, height), interpolation=cv2.INTER_LINEAR)
        elif kind == "solid":
            out = np.empty((height, width, 3), np.uint8)
            out[:] = rng.integers(0, 256, size=3, dtype=np.uint8)
        else:
            src = self.pool[int(rng.integers(0, len(self.pool)))]
            out = cv2.resize(np.rot90(src, int(rng.integers(0, 4))), (width, height), interpolation=cv2.INTER_LINEAR)
        if rng.random() < 0.3:
            k = int(rng.integers(1, 4)) * 2 + 1
            out = cv2.GaussianBlur(out, (k, k), 0)
        return np.ascontiguousarray(out)
