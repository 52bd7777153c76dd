"""Offscreen rendering of object models at given poses: RGB, depth, per-object masks.

Headless on EGL (Mesa llvmpipe without a GPU, no display needed). One
:class:`Renderer` owns one GL context and draws any image size into it; the
tracker renders straight into a crop window at network resolution by passing
the crop's intrinsics (every object of a frame in one :meth:`Renderer.render_crops`
call), the scene synthesizer renders whole frames.

Conventions (the project's, docs/design.md):

* Poses are ``T_co`` (object -> OpenCV camera: x right, y down, z forward),
  4x4 float64, metres. pyrender's camera is OpenGL (y up, z backward); the only
  conversion is :func:`_to_pyrender` (poses and intrinsics).
* ``K`` is the 3x3 OpenCV intrinsic matrix with pixel centres at integer
  coordinates: a point projecting to ``(u, v)`` is drawn at column ``round(u)``,
  row ``round(v)``. OpenGL puts pixel centres at +0.5, so pyrender's
  IntrinsicsCamera taken verbatim draws everything half a pixel up and left of
  where OpenCV projects it; ``_to_pyrender``
  shifts the principal point by +0.5 px to undo it.

Threads: a GL context can be current in one thread at a time. A Renderer makes
its context current for each call and releases it afterwards, and a lock
serialises calls, so it may be created in one thread and used in another; for
parallel rendering use one Renderer per thread (GPU buffers are per context, so
each renderer uploads its own copy of each mesh).

Implementation notes (pyrender 0.1.45; costs in docs/performance.md, "Rendering"):

* pyrender's offscreen framebuffer is 4x multisampled, which about halves the
  speed on llvmpipe. ``_GLRenderer`` draws into single-sample framebuffers (no
  anti-aliasing: mask edges are exact) with a 32-bit float depth buffer, and
  reads back only what a pass needs, straight from the framebuffer drawn into.
* One framebuffer per image size is kept (LRU, ``size_cache``), so alternating
  frames and crops does not reallocate (cheap on llvmpipe, a stall on some drivers).
* Meshes are uploaded once per ``render_key`` and stay in the persistent scene,
  hidden when unused (pyrender frees the buffers of any mesh that leaves the
  scene); visible ones are drawn nearest first so the depth test culls early.
* Shading: pyrender's ``mesh.frag`` loops over up to four lights of each kind
  with shadow and texture variants. Every shaded pass here has one directional
  light and matte, untextured-but-for-colour materials, so ``_GLRenderer`` hands
  its program cache ``shaders/one_light.frag`` instead: the same terms for that
  one case, the same images bit for bit on llvmpipe, about half the fragment
  cost; its programs also look each uniform's location up once instead of on
  every call (``Renderer(lean_shader=False)`` gives pyrender's own of both).
* Masks: with one object the mask is where depth was written (no extra pass);
  with several, one flat-colour (SEG) pass labels the front-most object per
  pixel. Unoccluded masks for ``visibility`` come from one more flat pass with
  depth testing off and the colour logic op OR, each object writing its own
  bit, so all objects' silhouettes (24 per pass) arrive at once.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import contextlib  # noqa: E402
import threading  # noqa: E402
import types  # noqa: E402
from collections import OrderedDict  # noqa: E402
from collections.abc import Iterator, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import numpy as np  # noqa: E402
import pyrender  # noqa: E402
from OpenGL import EGL, GL  # noqa: E402
from pyrender.constants import ProgramFlags, RenderFlags  # noqa: E402
from pyrender.shader_program import ShaderProgram, ShaderProgramCache  # noqa: E402

from .meshes import ObjectModel, render_arrays  # noqa: E402

__all__ = ["Light", "RenderResult", "Renderer", "RenderError", "rasterize_inline"]


def rasterize_inline() -> None:
    """Ask Mesa's llvmpipe to rasterize on the rendering thread (``LP_NUM_THREADS=0``)
    unless the user chose otherwise; call before the process's first GL context.

    For the tracker's crop-size renders (160x120) llvmpipe's rasterizer threads
    cost more than they share (docs/performance.md, "Rendering"). Full-frame
    renders (``vipose-synth``) keep llvmpipe's threads: they are big enough to split.
    """
    os.environ.setdefault("LP_NUM_THREADS", "0")

# Up to 255 objects per scene: labels are read back as one byte per pixel.
MAX_OBJECTS = 255
# Objects per union (unoccluded-mask) pass: one bit each in 8-bit R, G and B.
_UNION_BITS = 24


class RenderError(RuntimeError):
    """Rendering failed or was asked for something it cannot do."""


@dataclass(frozen=True)
class Light:
    """Scene lighting: one directional light plus uniform ambient light.

    Attributes:
        intensity: directional light intensity (pyrender units; the default with
            ``ambient`` renders a surface facing the camera close to its albedo).
        direction: direction the light travels, in the camera frame (OpenCV axes);
            (0, 0, 1) shines from the camera along its optical axis.
        colour: RGB of the directional light, each in [0, 1].
        ambient: ambient light intensity, the same for R, G and B.
    """

    intensity: float = 2.0
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.3


@dataclass
class RenderResult:
    """What :meth:`Renderer.render` draws. Images are row-major, (height, width).

    Attributes:
        rgb: uint8 (H, W, 3) RGB, black background; None from ``render_masks``.
        depth: float32 (H, W) z in the camera frame, metres; 0 where nothing is.
        labels: uint8 (H, W): 0 background, i + 1 where object i is front-most.
        masks: per object, bool (H, W): its visible (not occluded) pixels.
        full_masks: with ``visibility``: per object, bool (H, W), the object alone.
        visible_fraction: with ``visibility``: per object, visible pixels over
            unoccluded pixels; 0.0 for an object that covers no pixel.
    """

    rgb: np.ndarray | None
    depth: np.ndarray
    labels: np.ndarray
    masks: list[np.ndarray]
    full_masks: list[np.ndarray] | None = None
    visible_fraction: list[float] | None = None


# --------------------------------------------------------------------------- conventions

# OpenCV camera axes -> OpenGL camera axes: flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _to_pyrender(
    K: np.ndarray, poses: Sequence[np.ndarray]
) -> tuple[tuple[float, float, float, float], list[np.ndarray]]:
    """The one place where OpenCV conventions become pyrender's.

    The pyrender camera sits at the world origin with identity pose, so a pose in
    its world is a pose in the OpenGL camera frame: ``T_gl = diag(1,-1,-1,1) T_cv``.
    The principal point moves by +0.5 px because OpenGL samples pixel (i, j) at
    window coordinate (i + 0.5, j + 0.5) where OpenCV puts it at (i, j).

    Returns:
        (fx, fy, cx, cy) for pyrender's IntrinsicsCamera, and the converted poses.
    """
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return (fx, fy, cx + 0.5, cy + 0.5), [_CV_TO_GL @ pose for pose in poses]


def _light_pose(direction: Sequence[float]) -> np.ndarray:
    """Pose (camera frame, OpenCV) of a pyrender directional light travelling along
    ``direction``. pyrender lights shine along their local -z axis."""
    d = np.asarray(direction, dtype=np.float64)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0:
        raise RenderError(f"light direction must be a non-zero finite vector, got {direction}")
    z = -d / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, np.cross(z, x), z
    return pose


# --------------------------------------------------------------------------- GL back end


SHADER_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "shaders")

# Defines of pyrender's mesh.frag that one_light.frag does not implement.
_NOT_IN_ONE_LIGHT = (
    "HAS_NORMAL_TEX", "HAS_OCCLUSION_TEX", "HAS_EMISSIVE_TEX", "HAS_METALLIC_ROUGHNESS_TEX",
    "HAS_DIFFUSE_TEX", "HAS_SPECULAR_GLOSSINESS_TEX", "USE_GLOSSY_MATERIAL",
    "DIRECTIONAL_LIGHT_SHADOWS", "SPOT_LIGHT_SHADOWS", "POINT_LIGHT_SHADOWS",
)


def one_light_applies(defines: dict, n_directional: int, n_spot: int, n_point: int) -> bool:
    """Whether ``one_light.frag`` shades a primitive exactly as pyrender's ``mesh.frag``
    would: a metallic-roughness material with at most a base-colour texture, one
    directional light, no other lights, no shadows."""
    return (
        "USE_METALLIC_MATERIAL" in defines
        and not any(name in defines for name in _NOT_IN_ONE_LIGHT)
        and (n_directional, n_spot, n_point) == (1, 0, 0)
    )


def _set_uniform(program: ShaderProgram, name: str, value, unsigned: bool = False) -> None:
    """pyrender's ``ShaderProgram.set_uniform`` with each location looked up once per
    program (pyrender asks GL for it on every call, about 16 per object per render)
    and names the program lacks skipped without raising; the same GL calls else."""
    locations = program.__dict__.setdefault("_locations", {})
    key = (program._program_id, name)
    loc = locations.get(key)
    if loc is None:
        loc = locations[key] = GL.glGetUniformLocation(program._program_id, name)
    if loc == -1:
        return
    try:
        if isinstance(value, np.ndarray):
            if value.ndim == 1:
                if unsigned or np.issubdtype(value.dtype, np.unsignedinteger):
                    kind, value = "u", value.astype(np.uint32)
                elif np.issubdtype(value.dtype, np.integer):
                    kind, value = "i", value.astype(np.int32)
                else:
                    kind, value = "f", value.astype(np.float32)
                ShaderProgram._FUNC_MAP[(value.shape[0], kind)](loc, 1, value)
            else:
                ShaderProgram._FUNC_MAP[value.shape[:2]](loc, 1, GL.GL_TRUE, value)
        elif isinstance(value, float):
            GL.glUniform1f(loc, value)
        elif isinstance(value, int):  # bool too, as pyrender
            (GL.glUniform1ui if unsigned else GL.glUniform1i)(loc, value)
    except Exception:  # noqa: BLE001 - pyrender ignores a uniform it cannot set
        pass


class _ShaderCache(ShaderProgramCache):
    """pyrender's program cache, handing out ``one_light.frag`` for ``mesh.frag``
    while ``lights`` (directional, spot, point counts of the pass's scene, set by
    ``_GLRenderer``) and a primitive's defines fit it, and programs whose
    ``set_uniform`` caches locations (:func:`_set_uniform`)."""

    def __init__(self, lean: bool) -> None:
        super().__init__()
        self.lean = lean
        self.lights = (0, 0, 0)

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        if (self.lean and fragment_shader == "mesh.frag"
                and one_light_applies(defines or {}, *self.lights)):
            fragment_shader = os.path.join(SHADER_DIR, "one_light.frag")
        program = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
        if self.lean and "set_uniform" not in program.__dict__:
            program.set_uniform = types.MethodType(_set_uniform, program)
        return program


class _GLRenderer(pyrender.Renderer):
    """pyrender's Renderer with single-sample framebuffers (one per size) and lean reads.

    ``read`` selects what the next forward pass returns (see ``_read_main_framebuffer``).
    Overrides pyrender 0.1.45's private framebuffer methods; pyrender calls them only
    for OFFSCREEN renders, which is all this module does.
    """

    def __init__(self, width: int, height: int, max_sizes: int = 4, lean_shader: bool = True
                 ) -> None:
        super().__init__(width, height)
        self._program_cache = _ShaderCache(lean_shader)
        self._fbos: OrderedDict[tuple[int, int], tuple[int, int, int]] = OrderedDict()
        self._max_sizes = max_sizes
        self.read: tuple[str, ...] = ("rgb", "depth")
        # Union pass: no depth test and colour logic op OR, so that with SEG colours
        # 1 << k every pixel collects the bits of all objects that cover it.
        self.union = False
        # Crops pass (``Renderer.render_crops``): (node, P) per image, each drawn
        # alone; None for a normal pass.
        self.crops: list[tuple[pyrender.Node, np.ndarray]] | None = None

    def _configure_forward_pass_viewport(self, flags) -> None:
        super()._configure_forward_pass_viewport(flags)
        if self.union:
            GL.glDisable(GL.GL_DEPTH_TEST)
            GL.glEnable(GL.GL_COLOR_LOGIC_OP)
            GL.glLogicOp(GL.GL_OR)

    def _forward_pass(self, scene, flags, seg_node_map=None):
        self._program_cache.lights = (
            len(scene.directional_light_nodes), len(scene.spot_light_nodes),
            len(scene.point_light_nodes),
        )
        if self.crops is None:
            return super()._forward_pass(scene, flags, seg_node_map)
        return self._crops_forward_pass(scene, flags)

    def _crops_forward_pass(self, scene, flags):
        """pyrender 0.1.45's shaded forward pass, once per (node, P), each alone.

        Returns (N, H, W, 3) uint8 RGB, top row first. Every object is drawn at the
        framebuffer's origin, cleared in between, and read straight into its slot:
        drawn at other offsets of one big framebuffer (one read for all), llvmpipe
        rounds a few pixels per image differently from a lone render, and the
        renders must stay the ones the network was trained and evaluated on
        (docs/performance.md, "Several objects on one rig").
        """
        self._configure_forward_pass_viewport(flags)
        GL.glClearColor(*scene.bg_color)
        GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        width, height = self.viewport_width, self.viewport_height
        out = np.empty((len(self.crops), height, width, 3), np.uint8)
        cam_pose = scene.get_pose(scene.main_camera_node)
        V, cam_pos = np.linalg.inv(cam_pose), cam_pose[:3, 3]
        program = None
        try:
            for i, (node, P) in enumerate(self.crops):
                GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
                for primitive in node.mesh.primitives:
                    program = self._get_primitive_program(
                        primitive, flags, ProgramFlags.USE_MATERIAL
                    )
                    program._bind()
                    program.set_uniform("V", V)
                    program.set_uniform("P", P)
                    program.set_uniform("cam_pos", cam_pos)
                    self._bind_lighting(scene, program, node, flags)
                    self._bind_and_draw_primitive(
                        primitive=primitive, pose=scene.get_pose(node), program=program,
                        flags=flags,
                    )
                    self._reset_active_textures()
                GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, out[i])
        finally:
            if program is not None:
                program._unbind()
        return np.ascontiguousarray(out[:, ::-1])  # GL rows are bottom first

    def _sorted_mesh_nodes(self, scene):
        """Visible mesh nodes, nearest first.

        Cached but unused meshes stay in the scene, hidden, so that their GPU
        buffers live on; skip them here rather than sort them every pass. All
        materials are opaque, so front-to-back order (which lets the depth test
        drop hidden fragments before shading) is correct, unlike pyrender's
        back-to-front order for blending.
        """
        nodes = [node for node in scene.mesh_nodes if node.mesh.is_visible]
        return sorted(nodes, key=lambda node: float(np.linalg.norm(node.matrix[:3, 3])))

    def _configure_main_framebuffer(self) -> None:
        size = (self.viewport_width, self.viewport_height)
        fbo = self._fbos.get(size)
        if fbo is None:
            while len(self._fbos) >= self._max_sizes:
                _delete_fbo(self._fbos.popitem(last=False)[1])
            fbo = self._fbos[size] = _create_fbo(*size)
        self._fbos.move_to_end(size)
        # pyrender draws into *_ms and reads *_main: with no multisampling they are one.
        self._main_fb = self._main_fb_ms = fbo[0]
        self._main_cb = self._main_cb_ms = fbo[1]
        self._main_db = self._main_db_ms = fbo[2]
        self._main_fb_dims = size

    def _delete_main_framebuffer(self) -> None:
        for fbo in self._fbos.values():
            _delete_fbo(fbo)
        self._fbos.clear()
        self._main_fb = self._main_fb_ms = None
        self._main_cb = self._main_cb_ms = None
        self._main_db = self._main_db_ms = None
        self._main_fb_dims = (None, None)

    def _read_main_framebuffer(self, scene, flags) -> dict[str, np.ndarray]:
        """Read back only what ``self.read`` names: "rgb" (H, W, 3 uint8), "red"
        (H, W uint8, the SEG label channel), "depth" (H, W raw window depth in
        [0, 1], float32). Rows come top-first (GL's are bottom-first)."""
        if self.union:
            GL.glDisable(GL.GL_COLOR_LOGIC_OP)
        width, height = self._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        out: dict[str, np.ndarray] = {}
        formats = {
            "rgb": (GL.GL_RGB, GL.GL_UNSIGNED_BYTE, np.uint8, (height, width, 3)),
            "red": (GL.GL_RED, GL.GL_UNSIGNED_BYTE, np.uint8, (height, width)),
            "depth": (GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, np.float32, (height, width)),
        }
        for name in self.read:
            gl_format, gl_type, dtype, shape = formats[name]
            buffer = GL.glReadPixels(0, 0, width, height, gl_format, gl_type)
            out[name] = np.frombuffer(buffer, dtype=dtype).reshape(shape)[::-1]
        return out


def _create_fbo(width: int, height: int) -> tuple[int, int, int]:
    colour, depth = GL.glGenRenderbuffers(2)
    GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, colour)
    GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA8, width, height)
    GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
    GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT32F, width, height)
    fb = GL.glGenFramebuffers(1)
    GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
    GL.glFramebufferRenderbuffer(
        GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, colour
    )
    GL.glFramebufferRenderbuffer(
        GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, depth
    )
    status = GL.glCheckFramebufferStatus(GL.GL_DRAW_FRAMEBUFFER)
    if status != GL.GL_FRAMEBUFFER_COMPLETE:
        raise RenderError(f"could not create a {width}x{height} framebuffer (status {status})")
    return int(fb), int(colour), int(depth)


def _delete_fbo(fbo: tuple[int, int, int]) -> None:
    GL.glDeleteFramebuffers(1, [fbo[0]])
    GL.glDeleteRenderbuffers(2, [fbo[1], fbo[2]])


class _Context:
    """An EGL context with its renderer (what pyrender's OffscreenRenderer wraps).

    pyrender's EGLPlatform is used to pick the device and create the context, but
    not to release or delete it: its ``make_uncurrent`` does nothing (the context
    would stay bound to the thread that last rendered, and another thread's
    ``eglMakeCurrent`` then fails with EGL_BAD_ACCESS), and its ``delete_context``
    calls ``eglTerminate`` on the display, which is shared by every context of
    the process, so closing one renderer would break all others (EGL_BAD_DISPLAY).
    """

    def __init__(self, width: int, height: int, size_cache: int = 4,
                 lean_shader: bool = True) -> None:
        from pyrender.platforms import egl

        device = egl.get_device_by_index(int(os.environ.get("EGL_DEVICE_ID", "0")))
        platform = egl.EGLPlatform(width, height, device=device)
        platform.init_context()
        self._display, self._context = platform._egl_display, platform._egl_context
        # Disarm it: its __del__ would call delete_context, i.e. eglTerminate.
        platform._egl_display = platform._egl_context = None
        self.acquire()
        try:
            self.gl = _GLRenderer(width, height, max_sizes=size_cache, lean_shader=lean_shader)
        finally:
            self.release()

    def acquire(self) -> None:
        if not EGL.eglMakeCurrent(self._display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                                  self._context):
            raise RenderError("eglMakeCurrent failed: is this renderer in use in another thread?")

    def release(self) -> None:
        EGL.eglMakeCurrent(self._display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                           EGL.EGL_NO_CONTEXT)

    def delete(self) -> None:
        self.acquire()
        try:
            self.gl.delete()
        finally:
            self.release()
            EGL.eglDestroyContext(self._display, self._context)


# --------------------------------------------------------------------------- renderer


@dataclass
class _CachedMesh:
    mesh: pyrender.Mesh
    nodes: list[pyrender.Node]  # nodes[0] stays in the scene while cached


class Renderer:
    """Renders object models into images of any size with OpenCV intrinsics.

    Args:
        znear, zfar: clipping distances, metres (depth resolution is best near
            ``znear``; 0.01 m gives sub-millimetre depth steps out to several m).
        mesh_cache_size: most object meshes kept uploaded (LRU by render key).
        size_cache: most image sizes whose framebuffers are kept.
        lean_shader: shade with ``shaders/one_light.frag`` where it gives pyrender's
            images (always, for this class's scenes) and look each uniform's
            location up once; False: pyrender's own ``mesh.frag`` and uniform
            calls, for comparison (``vipose-bench-render``, ``vipose-bench --shader``).

    The GL context is created on first use. Use as a context manager, or call
    :meth:`close`, to free it deterministically.
    """

    def __init__(
        self,
        *,
        znear: float = 0.01,
        zfar: float = 20.0,
        mesh_cache_size: int = 64,
        size_cache: int = 4,
        lean_shader: bool = True,
    ) -> None:
        if not 0 < znear < zfar:
            raise RenderError(f"need 0 < znear < zfar, got znear={znear}, zfar={zfar}")
        self.znear, self.zfar = float(znear), float(zfar)
        if mesh_cache_size < 1 or size_cache < 1:
            raise RenderError("mesh_cache_size and size_cache must be >= 1")
        self._cache_size = int(mesh_cache_size)
        self._size_cache = int(size_cache)
        self.lean_shader = bool(lean_shader)
        self._ctx: _Context | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._meshes: OrderedDict[str, _CachedMesh] = OrderedDict()
        self.uploads = 0  # meshes uploaded so far (cache misses), for tests and stats
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0] * 3)
        self._camera = pyrender.IntrinsicsCamera(
            fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=self.znear, zfar=self.zfar
        )
        self._scene.add(self._camera, pose=np.eye(4))
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4))
        self._applied_light: Light | None = None  # what the scene's light is set to

    # ------------------------------------------------------------------ public API

    def render(
        self,
        objects: Sequence[tuple[ObjectModel, np.ndarray]],
        K: np.ndarray,
        width: int,
        height: int,
        *,
        light: Light | None = None,
        visibility: bool = False,
        tints: Sequence[tuple[float, float, float] | None] | None = None,
    ) -> RenderResult:
        """Render the objects (model, ``T_co``) with shading: RGB, depth, masks.

        Args:
            objects: (model, T_co) pairs; the same model may appear several times.
            K: (3, 3) OpenCV intrinsics of the output image, pixels.
            width, height: output size, pixels.
            light: lighting; default ``Light()`` (light from the camera + ambient).
            visibility: also render each object alone for ``full_masks`` and
                ``visible_fraction`` (one extra flat pass per object).
            tints: per object, an sRGB (r, g, b) in [0, 1] multiplying its colours
                for this render only, or None. A white model (:func:`~.meshes.recoloured`)
                so shows any uniform colour without another upload; it draws as a
                model loaded with ``colour=`` does (within 8-bit rounding). Copies
                of one model in a scene take one tint.
        """
        return self._run(objects, K, width, height, light or Light(), True, visibility, tints)

    def render_masks(
        self,
        objects: Sequence[tuple[ObjectModel, np.ndarray]],
        K: np.ndarray,
        width: int,
        height: int,
        *,
        visibility: bool = False,
    ) -> RenderResult:
        """Like :meth:`render` without shading (``rgb`` is None): depth, labels, masks,
        and with ``visibility`` the unoccluded masks and visible fractions."""
        return self._run(objects, K, width, height, None, False, visibility)

    def render_crops(
        self,
        views: Sequence[tuple[ObjectModel, np.ndarray, np.ndarray]],
        width: int,
        height: int,
        *,
        light: Light | None = None,
    ) -> np.ndarray:
        """Render each (model, ``T_co``, ``K``) alone into its own ``width`` x ``height``
        image, shaded, black background: (N, height, width, 3) uint8 RGB.

        The same images, bit for bit, as one ``render([(model, T_co)], K, width,
        height).rgb`` per view, for one call: the tracker's per-object crops (one
        intrinsics matrix each) share one context switch, scene update, light and
        program set-up, and read only RGB (no depth, no masks).
        """
        checked = [_check_inputs([(model, T)], K, width, height) for model, T, K in views]
        width, height = int(width), int(height)
        if not checked:
            return np.zeros((0, height, width, 3), np.uint8)
        with self._current(width, height) as ctx:
            self._set_light(light or Light())
            gl = ctx.gl
            projections, gl_poses = [], []
            cam = self._camera
            for K, (T,), _, _ in checked:
                intrinsics, (gl_pose,) = _to_pyrender(K, [T])
                cam.fx, cam.fy, cam.cx, cam.cy = intrinsics
                projections.append(cam.get_projection_matrix(width=width, height=height))
                gl_poses.append(gl_pose)
            nodes = self._place_nodes([v[0] for v in views], gl_poses)
            gl.viewport_width, gl.viewport_height = width, height
            gl.crops = list(zip(nodes, projections, strict=True))
            try:
                return gl.render(self._scene, RenderFlags.OFFSCREEN)
            finally:
                gl.crops = None

    def close(self) -> None:
        """Free the GL context and every uploaded mesh. Idempotent."""
        with self._lock:
            self._closed = True
            if self._ctx is not None:
                ctx, self._ctx = self._ctx, None
                ctx.delete()
            self._meshes.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def gl_info(self) -> dict[str, str]:
        """GL vendor, renderer and version strings (e.g. Mesa llvmpipe without a GPU)."""
        with self._current(1, 1):
            return {
                key: GL.glGetString(name).decode(errors="replace")
                for key, name in (("vendor", GL.GL_VENDOR), ("renderer", GL.GL_RENDERER),
                                  ("version", GL.GL_VERSION))
            }

    @property
    def cached_meshes(self) -> int:
        """Number of meshes currently uploaded."""
        return len(self._meshes)

    # ------------------------------------------------------------------ passes

    def _run(
        self,
        objects: Sequence[tuple[ObjectModel, np.ndarray]],
        K: np.ndarray,
        width: int,
        height: int,
        light: Light | None,
        shaded: bool,
        visibility: bool,
        tints: Sequence[tuple[float, float, float] | None] | None = None,
    ) -> RenderResult:
        K, poses, width, height = _check_inputs(objects, K, width, height)
        factors = _tint_factors(objects, tints)
        with self._current(width, height) as ctx:
            nodes = self._prepare_scene([m for m, _ in objects], K, poses, width, height)
            if light is not None:
                self._set_light(light)
            with _tinted(nodes, factors):
                return self._passes(ctx.gl, nodes, shaded, visibility)

    @contextlib.contextmanager
    def _current(self, width: int, height: int) -> Iterator[_Context]:
        """The lock held and the GL context current (made on first use, at this
        size); the scene nodes one call added for repeated models removed after."""
        with self._lock:
            if self._closed:
                raise RenderError("renderer is closed")
            if self._ctx is None:
                self._ctx = _Context(width, height, self._size_cache, self.lean_shader)
            ctx = self._ctx
            ctx.acquire()
            try:
                yield ctx
            finally:
                self._release_extra_nodes()
                ctx.release()

    def _passes(
        self, gl: _GLRenderer, nodes: list[pyrender.Node], shaded: bool, visibility: bool
    ) -> RenderResult:
        rgb = None
        if shaded:
            gl.read = ("rgb", "depth")
            out = gl.render(self._scene, RenderFlags.OFFSCREEN)
            rgb, raw_depth = out["rgb"], out["depth"]
        if len(nodes) <= 1 and shaded:
            # One object: its mask is where anything was drawn; no extra pass.
            labels = (raw_depth < 1.0).astype(np.uint8)
        else:
            gl.read = ("red", "depth") if not shaded else ("red",)
            seg = {node: (i + 1, 0, 0) for i, node in enumerate(nodes)}
            out = gl.render(self._scene, RenderFlags.OFFSCREEN | RenderFlags.SEG, seg)
            labels = out["red"]
            if not shaded:
                raw_depth = out["depth"]
        masks = [labels == i + 1 for i in range(len(nodes))]
        result = RenderResult(
            rgb=np.ascontiguousarray(rgb) if rgb is not None else None,
            depth=self._linear_depth(raw_depth),
            labels=np.ascontiguousarray(labels),
            masks=masks,
        )
        if visibility:
            result.full_masks = self._full_masks(gl, nodes, masks)
            result.visible_fraction = [
                _fraction(np.count_nonzero(m), np.count_nonzero(f))
                for m, f in zip(masks, result.full_masks, strict=True)
            ]
        return result

    def _full_masks(
        self,
        gl: _GLRenderer,
        nodes: list[pyrender.Node],
        masks: list[np.ndarray],
    ) -> list[np.ndarray]:
        """Each object's unoccluded silhouette, 24 objects per pass (8 bits x RGB).

        One pass per object would cost ~1.5 ms each at 640x480; OR-ing one bit per
        object into the colour buffer with depth testing off gives them all at once.
        """
        if len(nodes) == 1:
            return [masks[0].copy()]  # nothing can occlude a lone object
        full: list[np.ndarray] = []
        gl.union = True
        try:
            for start in range(0, len(nodes), _UNION_BITS):
                group = nodes[start : start + _UNION_BITS]
                seg = {}
                for k, node in enumerate(group):
                    colour = [0, 0, 0]
                    colour[k // 8] = 1 << (k % 8)
                    seg[node] = colour
                # Up to 8 objects fit in the red channel: read one byte per pixel.
                gl.read = ("red",) if len(group) <= 8 else ("rgb",)
                out = gl.render(self._scene, RenderFlags.OFFSCREEN | RenderFlags.SEG, seg)
                channels = [out["red"]] if "red" in out else [
                    np.ascontiguousarray(out["rgb"][..., c]) for c in range(3)
                ]
                full.extend(
                    (channels[k // 8] & np.uint8(1 << (k % 8))) != 0 for k in range(len(group))
                )
        finally:
            gl.union = False
        return full

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        """Window depth in [0, 1] -> camera z in metres (0 where nothing was drawn)."""
        n, f = self.znear, self.zfar
        # Inverse of OpenGL's perspective depth, z = 2nf / (f + n - (2d - 1)(f - n)),
        # simplified; float32 throughout (float64 would double the cost).
        z = np.float32(n * f) / (np.float32(f) - raw * np.float32(f - n))
        z[raw >= 1.0] = 0.0
        return z

    # ------------------------------------------------------------------ scene state

    def _prepare_scene(
        self,
        models: list[ObjectModel],
        K: np.ndarray,
        poses: list[np.ndarray],
        width: int,
        height: int,
    ) -> list[pyrender.Node]:
        intrinsics, gl_poses = _to_pyrender(K, poses)
        cam = self._camera
        cam.fx, cam.fy, cam.cx, cam.cy = intrinsics
        gl = self._ctx.gl
        gl.viewport_width, gl.viewport_height = width, height
        return self._place_nodes(models, gl_poses)

    def _place_nodes(
        self, models: list[ObjectModel], gl_poses: list[np.ndarray]
    ) -> list[pyrender.Node]:
        """One scene node per model at its (OpenGL camera frame) pose; the others hidden."""
        used: dict[str, int] = {}
        nodes = []
        for model, gl_pose in zip(models, gl_poses, strict=True):
            entry = self._entry(model)
            k = used.get(model.render_key, 0)
            used[model.render_key] = k + 1
            if k == len(entry.nodes):
                # The same model twice in one scene: another node, same GPU buffers.
                entry.nodes.append(self._scene.add(entry.mesh, pose=gl_pose))
            node = entry.nodes[k]
            self._scene.set_pose(node, gl_pose)
            nodes.append(node)
        for key, entry in self._meshes.items():
            entry.mesh.is_visible = key in used
        return nodes

    def _entry(self, model: ObjectModel) -> _CachedMesh:
        entry = self._meshes.get(model.render_key)
        if entry is not None:
            self._meshes.move_to_end(model.render_key)
            return entry
        mesh = _pyrender_mesh(model)
        entry = _CachedMesh(mesh, [self._scene.add(mesh)])
        self._meshes[model.render_key] = entry
        self.uploads += 1
        while len(self._meshes) > self._cache_size:
            # A mesh no node refers to is freed on the GPU at the next render.
            _, old = self._meshes.popitem(last=False)
            for node in old.nodes:
                self._scene.remove_node(node)
        return entry

    def _release_extra_nodes(self) -> None:
        for entry in self._meshes.values():
            while len(entry.nodes) > 1:
                self._scene.remove_node(entry.nodes.pop())

    def _set_light(self, light: Light) -> None:
        if light == self._applied_light:
            return  # the tracker renders every crop with the same light: ~0.2 ms saved
        self._applied_light = light
        _, (pose,) = _to_pyrender(np.eye(3), [_light_pose(light.direction)])
        self._scene.set_pose(self._light_node, pose)
        self._light.intensity = float(light.intensity)
        self._light.color = np.asarray(light.colour, dtype=np.float64)
        self._scene.ambient_light = np.full(3, float(light.ambient))


# --------------------------------------------------------------------------- helpers


def _pyrender_mesh(model: ObjectModel) -> pyrender.Mesh:
    """GPU-side mesh of the model's render mesh: opaque, matte, sharp creases kept."""
    arrays = render_arrays(model.render_mesh)
    colours, factor = None, arrays.colour_factor
    if model.colouring == "uniform" and arrays.colours is not None:
        # One colour: drawn as the material's factor, which is what a tint scales,
        # so a tinted white model and one loaded with colour= shade alike (vertex
        # colours would also tint the specular highlight, the factor does not).
        c = arrays.colours[0] / 255.0
        factor = factor * np.append(_srgb_to_linear(c[:3]), c[3])
    elif arrays.colours is not None:
        # pyrender decodes texels from sRGB but multiplies vertex colours in as if
        # linear; decode them here so that both kinds of colour look alike.
        colours = np.ones((len(arrays.colours), 4), dtype=np.float32)
        colours[:, :3] = _srgb_to_linear(arrays.colours[:, :3] / 255.0)
    material = pyrender.MetallicRoughnessMaterial(
        # pyrender marks trimesh materials BLEND (transparent), which turns on
        # blending and back-to-front sorting for nothing: these objects are opaque.
        alphaMode="OPAQUE",
        baseColorFactor=factor,
        baseColorTexture=arrays.texture,
        metallicFactor=0.0,
        roughnessFactor=0.9,
    )
    primitive = pyrender.Primitive(
        positions=arrays.positions,
        normals=arrays.normals,
        texcoord_0=arrays.uv,
        color_0=colours,
        material=material,
    )
    return pyrender.Mesh(primitives=[primitive])


def _tint_factors(
    objects: Sequence[tuple[ObjectModel, np.ndarray]],
    tints: Sequence[tuple[float, float, float] | None] | None,
) -> list[np.ndarray | None]:
    """Per object, the linear RGBA factor of its tint (None: untinted); RenderError
    for a bad tint or two tints on copies of one model."""
    if tints is None:
        return [None] * len(objects)
    if len(tints) != len(objects):
        raise RenderError(f"tints: expected {len(objects)} entries, got {len(tints)}")
    out: list[np.ndarray | None] = []
    seen: dict[str, tuple[float, ...] | None] = {}
    for (model, _), tint in zip(objects, tints, strict=True):
        key = None if tint is None else tuple(float(c) for c in tint)
        if seen.setdefault(model.render_key, key) != key:
            raise RenderError(f"tints: copies of {model.name!r} in one scene need one tint")
        if key is None:
            out.append(None)
            continue
        c = np.asarray(key, np.float64)
        if c.shape != (3,) or not np.all((c >= 0) & (c <= 1)):
            raise RenderError(f"tints: expected sRGB (r, g, b) in [0, 1], got {tint!r}")
        out.append(np.append(_srgb_to_linear(c), 1.0))
    return out


@contextlib.contextmanager
def _tinted(nodes: list[pyrender.Node], factors: list[np.ndarray | None]) -> Iterator[None]:
    """Multiply the nodes' material colour factors for one render, then restore them
    (pyrender sends the factor as a uniform every draw: no re-upload)."""
    saved = []
    for node, factor in zip(nodes, factors, strict=True):
        if factor is None or any(node.mesh is m for m, _ in saved):
            continue
        saved.append((node.mesh, [p.material.baseColorFactor for p in node.mesh.primitives]))
        for p in node.mesh.primitives:
            p.material.baseColorFactor = p.material.baseColorFactor * factor
    try:
        yield
    finally:
        for mesh, old in saved:
            for p, f in zip(mesh.primitives, old, strict=True):
                p.material.baseColorFactor = f


def _fraction(visible: int, unoccluded: int) -> float:
    return float(visible) / float(unoccluded) if unoccluded else 0.0


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _check_inputs(
    objects: Sequence[tuple[ObjectModel, np.ndarray]],
    K: np.ndarray,
    width: int,
    height: int,
) -> tuple[np.ndarray, list[np.ndarray], int, int]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RenderError(f"K must be a finite 3x3 matrix with fx, fy > 0, got {K!r}")
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise RenderError(f"width and height must be positive integers, got {width}x{height}")
    if len(objects) > MAX_OBJECTS:
        raise RenderError(f"at most {MAX_OBJECTS} objects per render, got {len(objects)}")
    poses = []
    for i, item in enumerate(objects):
        model, pose = item
        if not isinstance(model, ObjectModel):
            raise RenderError(f"objects[{i}][0] is not an ObjectModel: {type(model).__name__}")
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise RenderError(f"objects[{i}] pose must be a finite 4x4 matrix")
        poses.append(pose)
    return K, poses, int(width), int(height)
