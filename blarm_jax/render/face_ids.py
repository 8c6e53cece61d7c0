"""Which surface point each pixel sees: a face-id and barycentric render (no anti-aliasing).

`render_face_ids` rasterizes a mesh as `render_sequence` does (same cameras, same pixel grid, depth test) but
writes, per pixel, the index of the visible triangle and the perspective-correct barycentric coordinates of the
visible point on it, read back as float32. The point a pixel sees is then `sum_k bary_k verts[faces[f, k]]`
exactly, in any pose of the mesh: this is how the fitting stage ties pixels of the video to surface points.
"""

from __future__ import annotations

import threading

import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.render.camera import Camera
from blarm_jax.render.renderer import get_context

_VERTEX_SHADER = """
#version 330
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_bary;
out vec3 v_bary;
void main() {
  v_bary = in_bary;
  gl_Position = u_proj * u_view * vec4(in_pos, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
in vec3 v_bary;
layout(location = 0) out vec4 out_id;
void main() {
  // Face indices below 2^24 are exact in float32.
  out_id = vec4(float(gl_PrimitiveID), v_bary.x, v_bary.y, 1.0);
}
"""

_MAX_FACES = 1 << 24
_LOCK = threading.Lock()
_PROGRAMS: dict[int, object] = {}


def _program(ctx):
  key = id(ctx)
  if key not in _PROGRAMS:
    _PROGRAMS[key] = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
  return _PROGRAMS[key]


def render_face_ids(verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, cameras: Camera | list[Camera], width: int,
                    height: int) -> tuple[np.ndarray, np.ndarray]:
  """Per frame and pixel: the visible face (-1 where nothing is drawn) and its barycentric coordinates.

  Args:
    verts_TxVx3: vertex positions per frame (world space of the cameras).
    faces_Fx3: triangles.
    cameras: one camera, or one per frame.
    width, height: image size in pixels.

  Returns:
    `(face_TxHxW int32, bary_TxHxWx3 float32)`, rows from the top of the image.
  """
  verts_TxVx3 = np.asarray(verts_TxVx3, np.float32)
  faces_Fx3 = np.asarray(faces_Fx3, np.int64)
  if verts_TxVx3.ndim != 3 or verts_TxVx3.shape[-1] != 3:
    raise UserError(f"vertices must have shape (T, V, 3), got {verts_TxVx3.shape}")
  if faces_Fx3.ndim != 2 or faces_Fx3.shape[1] != 3 or not 0 < len(faces_Fx3) < _MAX_FACES:
    raise UserError(f"faces must have shape (F, 3) with 0 < F < {_MAX_FACES}, got {faces_Fx3.shape}")
  num_t = verts_TxVx3.shape[0]
  cams = [cameras] * num_t if isinstance(cameras, Camera) else list(cameras)
  if len(cams) != num_t:
    raise UserError(f"{len(cams)} cameras for {num_t} frames")
  corner_bary = np.tile(np.eye(3, dtype=np.float32), (len(faces_Fx3), 1))
  face_id = np.empty((num_t, height, width), np.int32)
  bary = np.empty((num_t, height, width, 3), np.float32)
  buffer = np.empty((height, width, 4), np.float32)
  ctx = get_context()
  with _LOCK, ctx:
    program = _program(ctx)
    resources = []
    try:
      color = ctx.renderbuffer((width, height), 4, dtype="f4")
      depth = ctx.depth_renderbuffer((width, height))
      fbo = ctx.framebuffer([color], depth)
      pos_buffer = ctx.buffer(reserve=corner_bary.nbytes, dynamic=True)
      bary_buffer = ctx.buffer(corner_bary.tobytes())
      resources += [color, depth, fbo, pos_buffer, bary_buffer]
      vao = ctx.vertex_array(program, [(pos_buffer, "3f", "in_pos"), (bary_buffer, "3f", "in_bary")])
      resources.append(vao)
      ctx.enable(ctx.DEPTH_TEST)
      ctx.disable(ctx.CULL_FACE | ctx.BLEND)
      aspect = width / height
      for t in range(num_t):
        corners = np.ascontiguousarray(verts_TxVx3[t][faces_Fx3.reshape(-1)])
        pos_buffer.write(corners.tobytes())
        program["u_view"].write(cams[t].view_4x4.T.astype(np.float32).tobytes())
        program["u_proj"].write(cams[t].projection(aspect).T.astype(np.float32).tobytes())
        fbo.use()
        fbo.clear(-1.0, 0.0, 0.0, 0.0, depth=1.0)
        vao.render()
        fbo.read_into(buffer, components=4, dtype="f4")
        rows = buffer[::-1]
        face_id[t] = np.where(rows[..., 3] > 0, np.rint(rows[..., 0]), -1).astype(np.int32)
        b0, b1 = rows[..., 1], rows[..., 2]
        bary[t] = np.stack([b0, b1, 1.0 - b0 - b1], axis=-1)
    finally:
      for resource in reversed(resources):
        resource.release()
  return face_id, bary


# Frames per `render_face_ids` call in `face_id_chunks`: a frame's render takes 16 bytes a pixel (4 MB at 512 x 512),
# and a long video's frames at once would take gigabytes.
CHUNK_FRAMES = 16


def face_id_chunks(verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, cameras: Camera | list[Camera], width: int,
                   height: int, chunk: int = CHUNK_FRAMES):
  """`render_face_ids` a few frames at a time: yields `(frames, face_id, bary)` with `frames` a slice of the
  frames (each frame is rendered on its own, so the renders are those of one call)."""
  num_t = len(verts_TxVx3)
  cams = [cameras] * num_t if isinstance(cameras, Camera) else list(cameras)
  for start in range(0, num_t, chunk):
    frames = slice(start, min(start + chunk, num_t))
    yield (frames, *render_face_ids(np.asarray(verts_TxVx3[frames], np.float32), faces_Fx3, cams[frames], width,
                                    height))

