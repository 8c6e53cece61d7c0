"""The camera of the video, relative to the mesh: read from a file, or estimated from the first frame.

A camera file is JSON:

    {"fov_y_deg": 40.0,                 # vertical field of view (or "fy": focal length in pixels)
     "width": 256, "height": 256,       # the video frame size the intrinsics are for
     "world_to_camera": [[...4 numbers...] x 4]}   # rigid, mesh coordinates -> eye space (OpenGL: looks down -z)

The principal point is the image centre. Mesh coordinates are those of the `--mesh` file. The fitting stage
works in the mesh's unit box (centre c, scale s: x_n = (x - c) s), where the same camera is the rigid
`[R, s (R c + t)]` (a projection does not change when eye space is scaled).

Estimation (`estimate_camera`): the mesh is the object as it stands in frame 0. For each start of a grid of
orbit directions (the model's training band of views, or all directions), the camera looks at the mesh from that
direction, at the distance and image offset that match the observed silhouette's box; the start of best
silhouette IoU is refined by a local search over rotations on the IoU, then by Gauss-Newton on the silhouette's
outline (`fit.rigid.refine_camera`). The IoU reached is reported: below `MIN_IOU` the estimate is not trusted.
Where the mesh has colours of its own (vertex colours, or a texture at its uvs: `Appearance`), the start of best
IoU gives way to the start whose colours, drawn by its camera, lie nearest frame 0's (`colour_difference`:
chromaticity, so that the video's light does not count) among those whose IoU is within `COLOUR_TIE` of the best,
where it is nearer by more than `COLOUR_MARGIN`: a silhouette with a symmetry (a box seen from any of its four
sides) has near-equal IoUs from several directions, and its colours tell them apart; between neighbouring starts,
which show the same sides, the colours' small differences are noise, and the IoU decides.
"""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.render import camera as cam
from blarm_jax.render.face_ids import render_face_ids

DEFAULT_FOV_DEG = 40.0
COLOUR_TIE = 0.05  # starts within this IoU of the best may take its place by their colours
COLOUR_MARGIN = 0.05  # of `colour_difference`, by which such a start's colours must be nearer frame 0's
FOV_RANGE_DEG = (1.0, 170.0)  # the fields of view a camera file or `--fov` may give
MIN_IOU = 0.6


def default_fov_y_deg(height: int, width: int, fov_deg: float | None = None) -> float:
  """The vertical field of view of an unknown camera whose field of view across the frame's shorter side is
  `fov_deg` (`--fov` in `python -m blarm_jax.infer`; None: `DEFAULT_FOV_DEG`, what the fit assumes).

  So a portrait video (a phone held upright) gets the field of view of the same camera held level, whose shorter
  side is the vertical one; square frames, the model's training renders among them, get 40 degrees.
  """
  fov_deg = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
  if height <= width:
    return float(fov_deg)
  return math.degrees(2.0 * math.atan(math.tan(math.radians(fov_deg) / 2.0) * height / width))


def focal_px(height: int, fov_y_deg: float) -> float:
  """The focal length in pixels of a pinhole camera `height` pixels tall with that vertical field of view."""
  return height / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))


@dataclasses.dataclass(frozen=True)
class FitCamera:
  """A pinhole camera over a `width` x `height` image, in the coordinates the fit works in."""

  view_4x4: np.ndarray  # rigid world -> eye (OpenGL)
  fov_y_deg: float
  width: int
  height: int

  @property
  def intrinsics(self) -> np.ndarray:
    """(fx, fy, cx, cy) in pixels (see `ops.projection`)."""
    f = focal_px(self.height, self.fov_y_deg)
    return np.array([f, f, self.width / 2.0, self.height / 2.0])

  def render_camera(self, near: float = 0.01, far: float = 100.0) -> cam.Camera:
    return cam.Camera(self.view_4x4, fov_deg=self.fov_y_deg, near=near, far=far)

  def to_mesh_coordinates(self, center_3: np.ndarray, scale: float) -> FitCamera:
    """The same camera for mesh coordinates, given the unit-box transform x_n = (x - c) s it is expressed in."""
    view = np.array(self.view_4x4, np.float64)
    rot, trans = view[:3, :3], view[:3, 3]
    view[:3, 3] = trans / scale - rot @ np.asarray(center_3, np.float64)
    return dataclasses.replace(self, view_4x4=view)

  def to_unit_box(self, center_3: np.ndarray, scale: float) -> FitCamera:
    """The inverse of `to_mesh_coordinates`: `[R, s (R c + t)]`."""
    view = np.array(self.view_4x4, np.float64)
    rot, trans = view[:3, :3], view[:3, 3]
    view[:3, 3] = scale * (rot @ np.asarray(center_3, np.float64) + trans)
    return dataclasses.replace(self, view_4x4=view)

  def to_json(self) -> dict:
    return {"fov_y_deg": float(self.fov_y_deg), "width": int(self.width), "height": int(self.height),
            "world_to_camera": np.asarray(self.view_4x4, np.float64).tolist()}


def _finite_number(value, name: str, path: str) -> float:
  if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
    raise UserError(f"camera file: {name} must be a finite number, got {value!r}", path)
  return float(value)


def read_camera(path: str) -> FitCamera:
  """A camera file (module docstring), checked: one `UserError` line for anything malformed."""
  try:
    with open(path, "rb") as f:
      raw = f.read(1 << 20)
    data = json.loads(raw.decode("utf-8"))
  except FileNotFoundError:
    raise UserError("camera file not found", path) from None
  except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
    raise UserError(f"camera file is not valid JSON ({type(e).__name__})", path) from None
  if not isinstance(data, dict):
    raise UserError("camera file must hold a JSON object", path)
  for key in ("width", "height"):
    if not isinstance(data.get(key), int) or isinstance(data.get(key), bool) or not 0 < data[key] <= 16384:
      raise UserError(f"camera file: {key} must be a positive integer, got {data.get(key)!r}", path)
  width, height = data["width"], data["height"]
  if "fov_y_deg" in data:
    fov = _finite_number(data["fov_y_deg"], "fov_y_deg", path)
  elif "fy" in data:
    fy = _finite_number(data["fy"], "fy", path)
    if fy <= 0:
      raise UserError(f"camera file: fy must be positive, got {fy}", path)
    fov = math.degrees(2.0 * math.atan(height / (2.0 * fy)))
  else:
    raise UserError("camera file: needs fov_y_deg or fy", path)
  if not FOV_RANGE_DEG[0] <= fov <= FOV_RANGE_DEG[1]:
    raise UserError(f"camera file: field of view {fov:.3g} degrees lies outside [{FOV_RANGE_DEG[0]:g}, "
                    f"{FOV_RANGE_DEG[1]:g}]", path)
  view = data.get("world_to_camera")
  try:
    view = np.asarray(view, np.float64)
  except (TypeError, ValueError):
    raise UserError("camera file: world_to_camera must be a 4x4 matrix of numbers", path) from None
  if view.shape != (4, 4) or not np.all(np.isfinite(view)):
    raise UserError(f"camera file: world_to_camera must be a finite 4x4 matrix, got shape {view.shape}", path)
  rot = view[:3, :3]
  if (np.abs(rot @ rot.T - np.eye(3)).max() > 1e-4 or np.linalg.det(rot) < 0
      or np.abs(view[3] - (0, 0, 0, 1)).max() > 1e-9):
    raise UserError("camera file: world_to_camera must be a rigid transform (rotation + translation, last row "
                    "0 0 0 1)", path)
  return FitCamera(view_4x4=view, fov_y_deg=fov, width=width, height=height)


def resized(camera: FitCamera, width: int, height: int, path: str | None = None) -> FitCamera:
  """The camera for frames of another size with the same aspect (the field of view is kept)."""
  if abs(camera.width * height - camera.height * width) > max(width, height):
    raise UserError(f"camera file is for {camera.width}x{camera.height} frames, the video is {width}x{height}",
                    path)
  return dataclasses.replace(camera, width=width, height=height)


def silhouette_iou(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, mask_HxW: np.ndarray) -> float:
  face, _ = render_face_ids(verts_Vx3[None], faces_Fx3, camera.render_camera(), camera.width, camera.height)
  drawn = face[0] >= 0
  union = np.logical_or(drawn, mask_HxW).sum()
  return float(np.logical_and(drawn, mask_HxW).sum() / max(union, 1))


@dataclasses.dataclass(frozen=True)
class Appearance:
  """The mesh's own colours: its vertices (in the coordinates of the mesh the camera is searched for) and faces,
  with colours per vertex or a texture at per-vertex uvs (glTF's convention: (0, 0) the texture's top-left
  corner, row = v * height, repeating outside [0, 1]), as `io.mesh.load_mesh` reads them."""

  verts: np.ndarray  # (V, 3)
  faces: np.ndarray  # (F, 3)
  vertex_colors: np.ndarray | None = None  # (V, 3|4) uint8
  uv: np.ndarray | None = None  # (V, 2)
  texture: np.ndarray | None = None  # (H, W, 3) uint8

  @classmethod
  def of(cls, verts_Vx3, faces_Fx3, vertex_colors=None, uv=None, texture=None) -> "Appearance | None":
    """The appearance, or None where the mesh has no colours of its own (a texture needs its uvs)."""
    textured = texture is not None and uv is not None
    if not textured and vertex_colors is None:
      return None
    return cls(np.asarray(verts_Vx3, np.float64), np.asarray(faces_Fx3), None if textured else vertex_colors,
               uv if textured else None, texture if textured else None)

  def colours(self, face_N: np.ndarray, bary_Nx3: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 1] at surface points (face, barycentrics): the texture's nearest texel, or the vertex
    colours interpolated."""
    tri = self.faces[face_N]
    if self.texture is not None:
      uv = np.einsum("nj,njc->nc", bary_Nx3, np.asarray(self.uv, np.float64)[tri]) % 1.0
      rows, cols = self.texture.shape[:2]
      texel = self.texture[np.minimum((uv[:, 1] * rows).astype(int), rows - 1),
                           np.minimum((uv[:, 0] * cols).astype(int), cols - 1)]
      return texel[:, :3].astype(np.float64) / 255.0
    return np.einsum("nj,njc->nc", bary_Nx3, np.asarray(self.vertex_colors, np.float64)[tri][..., :3]) / 255.0


def _chromaticity(rgb_Nx3: np.ndarray) -> np.ndarray:
  # Each colour over its brightness (plus a floor, so that near-black pixels, whose hue is noise, tend to grey).
  return rgb_Nx3 / (rgb_Nx3.sum(axis=-1, keepdims=True) + 0.05)


def colour_difference(appearance: Appearance, camera: FitCamera, frame_HxWx3: np.ndarray,
                      mask_HxW: np.ndarray) -> float:
  """Mean L1 distance between the chromaticities of the mesh's own colours, drawn by `camera`, and of the frame,
  over the pixels both the drawing and the mask cover (1.0 where fewer than 16 do). Chromaticity (each colour
  over its brightness) leaves out the shading, which the video's unknown light sets."""
  face, bary = render_face_ids(appearance.verts[None], appearance.faces, camera.render_camera(), camera.width,
                               camera.height)
  both = (face[0] >= 0) & np.asarray(mask_HxW, bool)
  if both.sum() < 16:
    return 1.0
  drawn = appearance.colours(face[0][both], bary[0][both].astype(np.float64))
  seen = np.asarray(frame_HxWx3, np.float64)[both][:, :3] / 255.0
  return float(np.abs(_chromaticity(drawn) - _chromaticity(seen)).sum(axis=-1).mean())


def _look_from(direction_3: np.ndarray, up_3=(0.0, 1.0, 0.0)) -> np.ndarray:
  """The rotation (world -> eye) of a camera on `direction` (from the origin) looking at the origin."""
  back = direction_3 / np.linalg.norm(direction_3)
  up = np.asarray(up_3, np.float64)
  if abs(back @ up) > 0.99:
    up = np.array([0.0, 0.0, 1.0])
  right = np.cross(up, back)
  right /= np.linalg.norm(right)
  return np.stack([right, np.cross(back, right), back])


def _placed(rot: np.ndarray, verts_Vx3: np.ndarray, mask_HxW: np.ndarray, fov_y_deg: float,
            rounds: int = 4) -> np.ndarray:
  """A view with rotation `rot` (3x3) whose projection of the mesh matches the mask's box: its size sets the
  depth and its centre the offset, refined a few times under perspective."""
  height, width = mask_HxW.shape
  f = focal_px(height, fov_y_deg)
  rows, cols = np.nonzero(mask_HxW)
  box_size = math.sqrt((rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1))
  box_centre = np.array([0.5 * (cols.min() + cols.max() + 1), 0.5 * (rows.min() + rows.max() + 1)])
  eye = verts_Vx3 @ rot.T
  trans = -0.5 * (eye.min(axis=0) + eye.max(axis=0))
  extent = float(np.linalg.norm(eye.max(axis=0) - eye.min(axis=0)))
  trans[2] -= max(extent, 1e-6) * f / max(box_size, 1.0)
  for _ in range(rounds):
    p = eye + trans
    depth = np.maximum(-p[:, 2], 1e-6)
    px = np.stack([width / 2.0 + f * p[:, 0] / depth, height / 2.0 - f * p[:, 1] / depth], axis=-1)
    size = math.sqrt(max(np.ptp(px[:, 0]) * np.ptp(px[:, 1]), 1e-12))
    centre = 0.5 * (px.min(axis=0) + px.max(axis=0))
    mid_depth = float(np.median(depth))
    # Move laterally by the centre's offset at the object's depth, then in depth by the size ratio.
    trans[0] += (box_centre[0] - centre[0]) * mid_depth / f
    trans[1] -= (box_centre[1] - centre[1]) * mid_depth / f
    new_depth = mid_depth * size / max(box_size, 1.0)
    trans[2] -= new_depth - mid_depth
    trans[:2] *= new_depth / mid_depth
  view = np.eye(4)
  view[:3, :3], view[:3, 3] = rot, trans
  return view


def estimate_camera(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, mask_HxW: np.ndarray, *,
                    fov_y_deg: float | None = None, azimuth_band=(0.0, 360.0), elevation_band=(-30.0, 60.0),
                    num_azimuths: int = 24, num_elevations: int = 5, refine_rounds: int = 4,
                    search_size: int = 128, appearance: Appearance | None = None,
                    frame_HxWx3: np.ndarray | None = None) -> tuple[FitCamera, float]:
  """The camera that best explains frame 0's silhouette (module docstring): `(camera, IoU)`. Its vertical field of
  view is `fov_y_deg`, or `default_fov_y_deg` of the frame. With `appearance` (of the same mesh) and frame 0 itself,
  the starts near the best IoU are told apart by their colours too."""
  mask = np.asarray(mask_HxW, bool)
  if not mask.any():
    raise UserError("frame 0: the object mask is empty")
  height, width = mask.shape
  if fov_y_deg is None:
    fov_y_deg = default_fov_y_deg(height, width)
  scale = search_size / max(height, width)
  small_hw = (max(8, round(height * scale)), max(8, round(width * scale)))

  small = cv2.resize(mask.astype(np.uint8), (small_hw[1], small_hw[0]), interpolation=cv2.INTER_NEAREST) > 0

  def score(view: np.ndarray, target: np.ndarray, size_hw) -> float:
    c = FitCamera(view, fov_y_deg, size_hw[1], size_hw[0])
    return silhouette_iou(verts_Vx3, faces_Fx3, c, target)

  az_lo, az_hi = azimuth_band
  full_circle = az_hi - az_lo >= 360.0 - 1e-9
  azimuths = np.linspace(az_lo, az_hi, num_azimuths, endpoint=not full_circle)
  elevations = np.linspace(*elevation_band, num_elevations)
  starts = []
  for az in azimuths:
    for el in elevations:
      a, e = math.radians(az), math.radians(el)
      direction = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
      view = _placed(_look_from(direction), verts_Vx3, small, fov_y_deg)
      starts.append((score(view, small, small_hw), view))
  starts.sort(key=lambda s: -s[0])
  best_iou, best_view = starts[0]
  if appearance is not None and frame_HxWx3 is not None:
    small_frame = cv2.resize(np.asarray(frame_HxWx3, np.uint8), (small_hw[1], small_hw[0]),
                             interpolation=cv2.INTER_AREA)

    tied = [s for s in starts if s[0] >= best_iou - COLOUR_TIE]
    apart = [colour_difference(appearance, FitCamera(view, fov_y_deg, small_hw[1], small_hw[0]), small_frame, small)
             for _, view in tied]
    nearest = int(np.argmin(apart))
    if apart[nearest] < apart[0] - COLOUR_MARGIN:
      best_iou, best_view = tied[nearest]
  # Local search: small rotations about the eye axes, then offsets re-placed from the mask.
  step_deg = 0.5 * max((az_hi - az_lo) / max(num_azimuths, 1), 5.0)
  for _ in range(refine_rounds):
    improved = True
    while improved:
      improved = False
      for axis in range(3):
        for sign in (-1.0, 1.0):
          rotvec = np.zeros(3)
          rotvec[axis] = sign * math.radians(step_deg)
          delta = cv2.Rodrigues(rotvec)[0]
          view = _placed(delta @ best_view[:3, :3], verts_Vx3, small, fov_y_deg)
          s = score(view, small, small_hw)
          if s > best_iou + 1e-6:
            best_iou, best_view, improved = s, view, True
    step_deg *= 0.5
  camera = FitCamera(_placed(best_view[:3, :3], verts_Vx3, mask, fov_y_deg), fov_y_deg, width, height)
  return camera, score(camera.view_4x4, mask, (height, width))
