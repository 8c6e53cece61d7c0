"""Headless rasterization of triangle meshes with moderngl on an EGL context.

One OpenGL context serves the whole process: it is created lazily on first use and reused by every call
(creating contexts is slow and leaks driver memory). On CPU machines the context is Mesa's llvmpipe, whose 4x
MSAA costs about 2-3x the time of `samples=0`; where a GPU's EGL driver is installed, EGL runs on it.
Driver state does not survive fork(): worker processes may render if the parent has not (each then creates its
own context), otherwise start them with 'spawn' / 'forkserver'; a forked child of a rendering parent gets a
RuntimeError rather than a hang.

Image formation (camera conventions in `render/camera.py`):
- Shading is Lambert plus ambient: `color * (ambient + diffuse * max(n . l, 0))`, clamped to [0, 1], two-sided
  (a back face is lit as seen from the camera). The default light is a directional headlight: it travels along
  the camera's viewing axis, so `l` is the eye-space +z axis and every visible surface is lit whatever the
  viewpoint. `light_dir` instead fixes a world-space direction pointing from the surface towards the light.
- Normals: `shading="smooth"` interpolates area-weighted vertex normals computed per frame in numpy
  (`geometry.vertex_normal_sums`, normalized per fragment); `shading="flat"` takes each fragment's normal from the
  screen-space derivatives of its eye-space position, i.e. the true facet normal, with no per-frame CPU work.
- Color comes from `texture` sampled at `uv` when both are given, else from `vertex_colors`, else from the
  uniform `color`. Colors are used as stored (no gamma conversion), so `ambient=1, diffuse=0` returns them
  exactly. `uv` follows the glTF convention (as `io/gltf.py` reads it): (0, 0) is the top-left corner of the
  texture image, v grows downwards (row = v * height). Textures repeat outside [0, 1] and are mipmapped.
- Anti-aliasing: a multisampled framebuffer (`samples`, 4 by default) resolved into a plain one. The RGB is the
  object composited over `background`; the mask is the resolved alpha, i.e. the fraction of samples covered
  (quantized to 1/255), 0 where nothing is drawn.
- Depth (optional) is linear eye depth `-z_eye` in world units, averaged over the covered samples of a pixel,
  and 0 where nothing is drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import os
import threading

import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.geometry import vertex_normal_sums
from blarm_jax.render.camera import Camera

EGL_HINT = "headless EGL not available: install libegl1 libegl-mesa0 libgl1-mesa-dri"
_MAX_SIZE = 8192


class EGLUnavailableError(UserError, RuntimeError):
  """No headless OpenGL context could be created (missing EGL/Mesa libraries or driver)."""


_CONTEXT_LOCK = threading.RLock()
_CONTEXT = None
_CONTEXT_PID = None
_DEFAULT_RENDERER = None


def get_context():
  """The process-wide moderngl EGL context, created on first use."""
  global _CONTEXT, _CONTEXT_PID
  with _CONTEXT_LOCK:
    if _CONTEXT is not None and _CONTEXT_PID != os.getpid():
      # Mesa's driver state does not survive fork(): a new context in the child hangs. Fail loudly instead.
      raise RuntimeError("the OpenGL context was created before this process was forked: render only in "
                         "worker processes, or start them with the 'spawn' or 'forkserver' method")
    if _CONTEXT is None:
      _CONTEXT = _create_context()
      _CONTEXT_PID = os.getpid()
    return _CONTEXT


def _create_context():
  try:
    import moderngl  # noqa: PLC0415  (imported here so that a broken GL stack only fails when rendering)
    return moderngl.create_standalone_context(backend="egl")
  except Exception as e:  # noqa: BLE001  (any failure here means the same thing to the user)
    detail = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise EGLUnavailableError(f"{EGL_HINT} ({detail})") from None


def default_renderer() -> "Renderer":
  """The process-wide `Renderer` on the shared context."""
  global _DEFAULT_RENDERER
  with _CONTEXT_LOCK:
    ctx = get_context()
    if _DEFAULT_RENDERER is None or _DEFAULT_RENDERER.ctx is not ctx:
      _DEFAULT_RENDERER = Renderer(ctx=ctx)
    return _DEFAULT_RENDERER


_VERTEX_SHADER = """
#version 330
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
#ifdef SMOOTH
in vec3 in_normal;
out vec3 v_normal;
#endif
#ifdef TEXTURED
in vec2 in_uv;
out vec2 v_uv;
#else
in vec3 in_color;
out vec3 v_color;
#endif
out vec3 v_eye;
void main() {
  vec4 eye = u_view * vec4(in_pos, 1.0);
  v_eye = eye.xyz;
#ifdef SMOOTH
  v_normal = mat3(u_view) * in_normal;
#endif
#ifdef TEXTURED
  v_uv = in_uv;
#else
  v_color = in_color;
#endif
  gl_Position = u_proj * eye;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 u_light_eye;
uniform float u_ambient;
uniform float u_diffuse;
#ifdef TEXTURED
uniform sampler2D u_texture;
in vec2 v_uv;
#else
in vec3 v_color;
#endif
#ifdef SMOOTH
in vec3 v_normal;
#endif
in vec3 v_eye;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec2 out_depth;
void main() {
#ifdef SMOOTH
  float len = length(v_normal);
  vec3 n = len > 1e-20 ? v_normal / len : vec3(0.0, 0.0, 1.0);
  if (!gl_FrontFacing) n = -n;
#else
  // Window x and y run right and up, so this cross product faces the camera: flat shading is two-sided.
  vec3 n = normalize(cross(dFdx(v_eye), dFdy(v_eye)));
#endif
#ifdef TEXTURED
  // Texture rows are uploaded top row first, so t = 0 is the image top, as v = 0 is in glTF.
  vec3 base = texture(u_texture, v_uv).rgb;
#else
  vec3 base = v_color;
#endif
  float shade = u_ambient + u_diffuse * max(dot(n, u_light_eye), 0.0);
  out_color = vec4(clamp(base * shade, 0.0, 1.0), 1.0);
  out_depth = vec2(-v_eye.z, 1.0);
}
"""


@dataclasses.dataclass
class _Targets:
  multisampled: object  # framebuffer drawn into (None without MSAA)
  resolved: object  # framebuffer read back
  color_buffer: np.ndarray  # (H, W, 4) uint8 read target
  depth_buffer: np.ndarray | None  # (H, W, 2) float32 read target


class Renderer:
  """Programs and framebuffers on one moderngl context, reused across calls.

  `width`, `height` (defaults to `width`) and `samples` are the defaults of its calls, which may override
  them. Framebuffers are cached per (width, height, samples, depth); everything else is created per call and
  released at its end. Calls are serialized by a lock, and the context is made current for each call, so a
  Renderer may be used from several threads (one at a time).
  """

  def __init__(self, width: int = 256, height: int | None = None, samples: int = 4, ctx=None):
    self.ctx = ctx if ctx is not None else get_context()
    self.width = int(width)
    self.height = int(width if height is None else height)
    self.samples = int(samples)
    self._programs: dict[tuple[bool, bool], object] = {}
    self._targets: dict[tuple[int, int, int, bool], _Targets] = {}
    self._lock = threading.Lock()

  @property
  def max_samples(self) -> int:
    return int(self.ctx.max_samples)

  def _program(self, smooth: bool, textured: bool):
    key = (smooth, textured)
    if key not in self._programs:
      defines = "".join(f"#define {name}\n" for name, on in (("SMOOTH", smooth), ("TEXTURED", textured)) if on)
      vs = _VERTEX_SHADER.replace("#version 330\n", "#version 330\n" + defines, 1)
      fs = _FRAGMENT_SHADER.replace("#version 330\n", "#version 330\n" + defines, 1)
      self._programs[key] = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
    return self._programs[key]

  def _get_targets(self, width: int, height: int, samples: int, with_depth: bool) -> _Targets:
    key = (width, height, samples, with_depth)
    if key not in self._targets:
      ctx = self.ctx

      def make_fbo(num_samples: int, depth_attachment: bool):
        attachments = [ctx.renderbuffer((width, height), 4, samples=num_samples)]
        if with_depth:
          attachments.append(ctx.renderbuffer((width, height), 2, samples=num_samples, dtype="f4"))
        depth = ctx.depth_renderbuffer((width, height), samples=num_samples) if depth_attachment else None
        return ctx.framebuffer(attachments, depth)

      multisampled = make_fbo(samples, True) if samples > 1 else None
      resolved = make_fbo(0, multisampled is None)
      self._targets[key] = _Targets(
          multisampled=multisampled,
          resolved=resolved,
          color_buffer=np.empty((height, width, 4), dtype=np.uint8),
          depth_buffer=np.empty((height, width, 2), dtype=np.float32) if with_depth else None)
    return self._targets[key]

  def render_sequence(self, verts_TxVx3, faces_Fx3, cameras, **kwargs):
    """See the module-level `render_sequence`."""
    return _render_sequence(self, verts_TxVx3, faces_Fx3, cameras, **kwargs)

  def render(self, verts_Vx3, faces_Fx3, camera: Camera, **kwargs):
    """See the module-level `render`."""
    out = _render_sequence(self, np.asarray(verts_Vx3)[None], faces_Fx3, camera, **kwargs)
    return tuple(x[0] for x in out)

  def release(self) -> None:
    """Frees the cached programs and framebuffers (the shared context stays)."""
    with self._lock:
      for targets in self._targets.values():
        for fbo in (targets.multisampled, targets.resolved):
          if fbo is not None:
            for attachment in (*fbo.color_attachments, fbo.depth_attachment):
              if attachment is not None:
                attachment.release()
            fbo.release()
      for program in self._programs.values():
        program.release()
      self._targets.clear()
      self._programs.clear()


def _as_color_array(values, name: str, num_verts: int) -> np.ndarray:
  """(V, 3|4) uint8, or floats in [0, 1] -> (V, 3) uint8."""
  arr = np.asarray(values)
  if arr.ndim != 2 or arr.shape[0] != num_verts or arr.shape[1] not in (3, 4):
    raise UserError(f"{name} must have shape ({num_verts}, 3|4), got {arr.shape}")
  return _to_uint8(arr[:, :3], name)


def _to_uint8(arr: np.ndarray, name: str) -> np.ndarray:
  if arr.dtype == np.uint8:
    return np.ascontiguousarray(arr)
  if not np.issubdtype(arr.dtype, np.floating):
    raise UserError(f"{name} must be uint8 or floats in [0, 1], got {arr.dtype}")
  return np.ascontiguousarray(np.round(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8))


def _broadcast_cameras(cameras, num_frames: int) -> tuple[list[Camera], int]:
  cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
  if not cams or not all(isinstance(c, Camera) for c in cams):
    raise UserError("cameras must be a Camera or a non-empty sequence of Cameras")
  total = max(len(cams), num_frames)
  if len(cams) not in (1, total) or num_frames not in (1, total):
    raise UserError(f"got {num_frames} vertex frames and {len(cams)} cameras: each must be 1 or the same T")
  return cams, total


def _render_sequence(renderer: Renderer, verts_TxVx3, faces_Fx3, cameras, *, width: int | None = None,
                     height: int | None = None, vertex_colors=None, uv=None, texture=None,
                     color=(0.7, 0.7, 0.7), background=(1.0, 1.0, 1.0), ambient: float = 0.35,
                     diffuse: float = 0.65, light_dir=None, shading: str = "smooth", samples: int | None = None,
                     return_depth: bool = False):
  if width is None:  # the renderer's size; a lone height overrides its height
    width, height = renderer.width, (renderer.height if height is None else height)
  elif height is None:
    height = width
  samples = renderer.samples if samples is None else samples
  verts_TxVx3 = np.asarray(verts_TxVx3, dtype=np.float32)
  if verts_TxVx3.ndim != 3 or verts_TxVx3.shape[-1] != 3 or verts_TxVx3.shape[1] < 1:
    raise UserError(f"vertices must have shape (T, V, 3), got {verts_TxVx3.shape}")
  if not np.all(np.isfinite(verts_TxVx3)):
    raise UserError("vertices contain NaN or infinite values")
  num_verts = verts_TxVx3.shape[1]
  faces_Fx3 = np.asarray(faces_Fx3)
  if faces_Fx3.ndim != 2 or faces_Fx3.shape[-1] != 3 or faces_Fx3.shape[0] < 1:
    raise UserError(f"faces must have shape (F>=1, 3), got {faces_Fx3.shape}")
  if not np.issubdtype(faces_Fx3.dtype, np.integer) or faces_Fx3.min() < 0 or faces_Fx3.max() >= num_verts:
    raise UserError(f"faces must be integer indices in [0, {num_verts})")
  faces_Fx3 = np.ascontiguousarray(faces_Fx3, dtype=np.int32)
  cams, num_frames = _broadcast_cameras(cameras, verts_TxVx3.shape[0])
  if not (0 < width <= _MAX_SIZE and 0 < height <= _MAX_SIZE):
    raise UserError(f"image size must lie in [1, {_MAX_SIZE}], got {width}x{height}")
  if shading not in ("smooth", "flat"):
    raise UserError(f"shading must be 'smooth' or 'flat', got {shading!r}")
  if samples < 0 or samples > renderer.max_samples:
    raise UserError(f"samples must lie in [0, {renderer.max_samples}] on this OpenGL driver, got {samples}")
  background_3 = np.asarray(background, dtype=np.float64)
  if background_3.shape != (3,):
    raise UserError(f"background must be an RGB triple in [0, 1], got {background}")
  textured = texture is not None and uv is not None
  if textured:
    uv_Vx2 = np.asarray(uv, dtype=np.float32)
    if uv_Vx2.shape != (num_verts, 2):
      raise UserError(f"uv must have shape ({num_verts}, 2), got {uv_Vx2.shape}")
    texture = np.asarray(texture)
    if texture.ndim != 3 or texture.shape[-1] not in (3, 4) or min(texture.shape[:2]) < 1:
      raise UserError(f"texture must have shape (H, W, 3|4), got {texture.shape}")
    texture_rgb = np.ascontiguousarray(_to_uint8(texture[..., :3], "texture"))
  elif vertex_colors is not None:
    colors_Vx3 = _as_color_array(vertex_colors, "vertex_colors", num_verts)
  else:
    colors_Vx3 = np.broadcast_to(_to_uint8(np.asarray(color, dtype=np.float64).reshape(1, 3), "color"),
                                 (num_verts, 3)).copy()
  smooth = shading == "smooth"
  if light_dir is not None:
    light_world_3 = np.asarray(light_dir, dtype=np.float64)
    if light_world_3.shape != (3,) or not np.linalg.norm(light_world_3) > 0:
      raise UserError(f"light_dir must be a non-zero 3-vector, got {light_dir}")
    light_world_3 = light_world_3 / np.linalg.norm(light_world_3)

  with renderer._lock, renderer.ctx:
    ctx = renderer.ctx
    program = renderer._program(smooth, textured)
    targets = renderer._get_targets(width, height, 0 if samples <= 1 else samples, return_depth)
    draw_fbo = targets.multisampled if targets.multisampled is not None else targets.resolved
    resources = []
    try:
      index_buffer = ctx.buffer(faces_Fx3.tobytes())
      pos_buffer = ctx.buffer(reserve=num_verts * 12, dynamic=True)
      resources += [index_buffer, pos_buffer]
      content = [(pos_buffer, "3f", "in_pos")]
      if smooth:
        normal_buffer = ctx.buffer(reserve=num_verts * 12, dynamic=True)
        resources.append(normal_buffer)
        content.append((normal_buffer, "3f", "in_normal"))
      if textured:
        uv_buffer = ctx.buffer(uv_Vx2.tobytes())
        tex = ctx.texture((texture_rgb.shape[1], texture_rgb.shape[0]), 3, texture_rgb.tobytes(), alignment=1)
        tex.build_mipmaps()
        tex.repeat_x = tex.repeat_y = True
        resources += [uv_buffer, tex]
        content.append((uv_buffer, "2f", "in_uv"))
        tex.use(location=0)
        program["u_texture"].value = 0
      else:
        color_buffer = ctx.buffer(colors_Vx3.tobytes())
        resources.append(color_buffer)
        content.append((color_buffer, "3f1", "in_color"))
      vao = ctx.vertex_array(program, content, index_buffer=index_buffer, index_element_size=4)
      resources.append(vao)

      program["u_ambient"].value = float(ambient)
      program["u_diffuse"].value = float(diffuse)
      aspect = width / height
      ctx.enable(ctx.DEPTH_TEST)
      ctx.disable(ctx.CULL_FACE | ctx.BLEND)

      frames = np.empty((num_frames, height, width, 3), dtype=np.uint8)
      masks = np.empty((num_frames, height, width), dtype=np.float32)
      depths = np.empty((num_frames, height, width), dtype=np.float32) if return_depth else None
      clear_rgb = tuple(float(c) for c in background_3)
      for t in range(num_frames):
        if t == 0 or verts_TxVx3.shape[0] > 1:
          verts_Vx3 = verts_TxVx3[t if verts_TxVx3.shape[0] > 1 else 0]
          pos_buffer.write(np.ascontiguousarray(verts_Vx3).tobytes())
          if smooth:
            normals_Vx3 = vertex_normal_sums(verts_Vx3, faces_Fx3)
            normal_buffer.write(normals_Vx3.astype(np.float32, copy=False).tobytes())
        cam = cams[t if len(cams) > 1 else 0]
        # GLSL matrices are column-major: upload the transpose of the row-major numpy matrices.
        program["u_view"].write(cam.view_4x4.T.astype(np.float32).tobytes())
        program["u_proj"].write(cam.projection(aspect).T.astype(np.float32).tobytes())
        light_eye_3 = (0.0, 0.0, 1.0) if light_dir is None else tuple(cam.view_4x4[:3, :3] @ light_world_3)
        program["u_light_eye"].value = tuple(float(x) for x in light_eye_3)

        draw_fbo.use()
        if return_depth:
          # A clear sets every attachment to one value: the depth attachment needs zeros, not the background.
          draw_fbo.color_mask = ((True,) * 4, (False,) * 4)
          draw_fbo.clear(*clear_rgb, 0.0, depth=1.0)
          draw_fbo.color_mask = ((False,) * 4, (True,) * 4)
          draw_fbo.clear(0.0, 0.0, 0.0, 0.0)
          draw_fbo.color_mask = ((True,) * 4, (True,) * 4)
        else:
          draw_fbo.clear(*clear_rgb, 0.0, depth=1.0)
        vao.render()
        if draw_fbo is not targets.resolved:
          ctx.copy_framebuffer(targets.resolved, draw_fbo)
        targets.resolved.read_into(targets.color_buffer, components=4, attachment=0)
        # OpenGL's row 0 is the bottom of the image.
        rgba = targets.color_buffer[::-1]
        frames[t] = rgba[..., :3]
        masks[t] = rgba[..., 3] * np.float32(1.0 / 255.0)
        if return_depth:
          targets.resolved.read_into(targets.depth_buffer, components=2, attachment=1, dtype="f4")
          weighted, coverage = targets.depth_buffer[::-1, :, 0], targets.depth_buffer[::-1, :, 1]
          depths[t] = np.where(coverage > 0, weighted / np.where(coverage > 0, coverage, 1.0), 0.0)
    finally:
      for resource in reversed(resources):
        resource.release()
  return (frames, masks, depths) if return_depth else (frames, masks)


def render_sequence(verts_TxVx3, faces_Fx3, cameras: Camera | Sequence[Camera], *, width: int = 256,
                    height: int | None = None, vertex_colors=None, uv=None, texture=None,
                    color=(0.7, 0.7, 0.7), background=(1.0, 1.0, 1.0), ambient: float = 0.35,
                    diffuse: float = 0.65, light_dir=None, shading: str = "smooth", samples: int = 4,
                    return_depth: bool = False):
  """Renders T frames of one mesh topology: faces and colors are uploaded once, vertices once per frame.

  Args:
    verts_TxVx3: vertex positions per frame (T may be 1 with several cameras: a static mesh seen T ways).
    faces_Fx3: triangle indices.
    cameras: one Camera for every frame, or one per frame.
    width, height: image size in pixels (height defaults to width).
    vertex_colors: (V, 3|4) uint8 or floats in [0, 1]; `uv` (V, 2) with `texture` (H, W, 3|4) take precedence.
    color: the uniform RGB in [0, 1] used when neither is given.
    background: RGB in [0, 1] where nothing is drawn.
    ambient, diffuse, light_dir: the Lambert + ambient light (see the module docstring).
    shading: "smooth" (area-weighted vertex normals) or "flat" (facet normals).
    samples: MSAA samples per pixel (0 or 1: no anti-aliasing).
    return_depth: also return linear eye depth.

  Returns:
    `(frames (T,H,W,3) uint8, masks (T,H,W) float32 in [0, 1])`, plus `depths (T,H,W) float32` if
    `return_depth`.
  """
  return default_renderer().render_sequence(
      verts_TxVx3, faces_Fx3, cameras, width=width, height=height, vertex_colors=vertex_colors, uv=uv,
      texture=texture, color=color, background=background, ambient=ambient, diffuse=diffuse,
      light_dir=light_dir, shading=shading, samples=samples, return_depth=return_depth)


def render(verts_Vx3, faces_Fx3, camera: Camera, **kwargs):
  """One frame: `(rgb (H,W,3) uint8, mask (H,W) float32)` [+ `depth (H,W) float32`]; options as `render_sequence`."""
  return default_renderer().render(verts_Vx3, faces_Fx3, camera, **kwargs)
