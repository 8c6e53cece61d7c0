"""Perspective pinhole cameras in OpenGL conventions.

Conventions (the same as OpenGL and glTF):
- World space is right-handed with +y up.
- Eye space: the camera sits at the origin looking down -z, +x to the right, +y up. `view_4x4` maps world
  points to eye space (column vectors: `p_eye = view @ [p, 1]`).
- Clip space: `projection(aspect) @ p_eye`; after the divide by w, NDC x, y, z lie in [-1, 1] with +y up and
  z = -1 at the near plane. `fov_deg` is the vertical field of view; `aspect` = width / height keeps pixels square.
- Images are stored with row 0 at the top (numpy convention): `pixel_row = (1 - y_ndc) / 2 * height`.
- Linear eye depth is the distance along the viewing axis, `-z_eye` (positive in front of the camera).

`orbit` places the camera on a sphere around a target: azimuth 0 and elevation 0 look at the target from +z
(towards -z); azimuth grows counter-clockwise seen from above (+y), so azimuth 90 looks from +x; elevation
90 looks straight down.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from blarm_jax.errors import UserError

_DEFAULT_FOV_DEG = 40.0
# The bands of orbit-camera angles (degrees) that training renders draw from by default: all azimuths, and
# elevations from a little below the object to well above it.
DEFAULT_AZIMUTH_BAND = (0.0, 360.0)
DEFAULT_ELEVATION_BAND = (-10.0, 45.0)
_DEFAULT_NEAR = 0.05
_DEFAULT_FAR = 50.0


@dataclasses.dataclass(frozen=True, eq=False)  # eq=False: an array field cannot take part in == or hash
class Camera:
  """A pinhole camera: a world-to-eye rigid transform plus a vertical field of view and clip planes."""

  view_4x4: np.ndarray
  fov_deg: float = _DEFAULT_FOV_DEG
  near: float = _DEFAULT_NEAR
  far: float = _DEFAULT_FAR

  def __post_init__(self):
    view = np.asarray(self.view_4x4, dtype=np.float64)
    if view.shape != (4, 4) or not np.all(np.isfinite(view)):
      raise UserError(f"camera view matrix must be a finite 4x4 matrix, got shape {view.shape}")
    if not 0.0 < self.fov_deg < 180.0:
      raise UserError(f"camera fov_deg must lie in (0, 180), got {self.fov_deg}")
    if not 0.0 < self.near < self.far:
      raise UserError(f"camera clip planes need 0 < near < far, got near={self.near}, far={self.far}")
    view = view.copy()
    view.setflags(write=False)
    object.__setattr__(self, "view_4x4", view)

  @property
  def focal(self) -> float:
    """The NDC focal length `1 / tan(fov / 2)` (vertical)."""
    return 1.0 / math.tan(math.radians(self.fov_deg) / 2.0)

  @property
  def eye(self) -> np.ndarray:
    """The camera position in world space."""
    rot_3x3, trans_3 = self.view_4x4[:3, :3], self.view_4x4[:3, 3]
    return -rot_3x3.T @ trans_3

  def projection(self, aspect: float = 1.0) -> np.ndarray:
    """The OpenGL perspective matrix (eye -> clip) for `aspect` = width / height."""
    f, n, fa = self.focal, self.near, self.far
    proj = np.zeros((4, 4), dtype=np.float64)
    proj[0, 0] = f / aspect
    proj[1, 1] = f
    proj[2, 2] = (fa + n) / (n - fa)
    proj[2, 3] = 2.0 * fa * n / (n - fa)
    proj[3, 2] = -1.0
    return proj

  def view_projection(self, aspect: float = 1.0) -> np.ndarray:
    """World -> clip, `projection(aspect) @ view_4x4`."""
    return self.projection(aspect) @ self.view_4x4

  def project(self, points_Nx3: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (pixel coordinates `(N,2)` as (x right, y down), linear eye depth `(N,)`).

    Pixel (0, 0) is the top-left corner of the image; the centre of pixel (i, j) is at (j + 0.5, i + 0.5).
    """
    points_Nx3 = np.asarray(points_Nx3, dtype=np.float64)
    eye_Nx3 = points_Nx3 @ self.view_4x4[:3, :3].T + self.view_4x4[:3, 3]
    depth_N = -eye_Nx3[:, 2]
    f = self.focal
    x_ndc = f / (width / height) * eye_Nx3[:, 0] / depth_N
    y_ndc = f * eye_Nx3[:, 1] / depth_N
    pixels_Nx2 = np.stack([(x_ndc + 1.0) / 2.0 * width, (1.0 - y_ndc) / 2.0 * height], axis=-1)
    return pixels_Nx2, depth_N


def look_at_matrix(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
  """The world-to-eye matrix of a camera at `eye` looking at `target`, with `up` projecting to +y."""
  eye = np.asarray(eye, dtype=np.float64)
  target = np.asarray(target, dtype=np.float64)
  up = np.asarray(up, dtype=np.float64)
  backward = eye - target
  dist = np.linalg.norm(backward)
  if not dist > 0.0:
    raise UserError("camera eye and target coincide")
  backward /= dist
  right = np.cross(up, backward)
  norm = np.linalg.norm(right)
  if not norm > 1e-9 * max(1.0, float(np.linalg.norm(up))):
    raise UserError("camera up vector is parallel to the viewing direction")
  right /= norm
  true_up = np.cross(backward, right)
  view = np.eye(4)
  view[0, :3], view[1, :3], view[2, :3] = right, true_up, backward
  view[:3, 3] = -view[:3, :3] @ eye
  return view


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), *, fov_deg: float = _DEFAULT_FOV_DEG,
            near: float = _DEFAULT_NEAR, far: float = _DEFAULT_FAR) -> Camera:
  """A camera at `eye` looking at `target`; `up` (world) appears as +y in the image."""
  return Camera(look_at_matrix(eye, target, up), fov_deg=fov_deg, near=near, far=far)


def orbit(azimuth_deg: float, elevation_deg: float, distance: float, target=(0.0, 0.0, 0.0),
          fov_deg: float = _DEFAULT_FOV_DEG, *, near: float = _DEFAULT_NEAR, far: float = _DEFAULT_FAR) -> Camera:
  """A camera on a sphere of radius `distance` around `target`, looking at it (see the module docstring)."""
  if not distance > 0.0:
    raise UserError(f"orbit distance must be positive, got {distance}")
  az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
  direction_3 = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
  eye = np.asarray(target, dtype=np.float64) + distance * direction_3
  # Near the poles the world up is parallel to the view axis; the azimuth's forward direction takes its place,
  # so the image turns continuously with the azimuth.
  up = (0.0, 1.0, 0.0) if abs(math.cos(el)) > 1e-6 else (-math.sin(az) * np.sign(el), 0.0, -math.cos(az) * np.sign(el))
  return look_at(eye, target, up, fov_deg=fov_deg, near=near, far=far)


def check_band(flag: str, band, path: str | None = None) -> tuple[float, float]:
  """A command line's `MIN MAX` band of angles as floats; a clear error if MIN > MAX."""
  lo, hi = float(band[0]), float(band[1])
  if not lo <= hi:
    raise UserError(f"{flag} MIN MAX needs MIN <= MAX, got {lo:g} {hi:g}", path)
  return lo, hi


def framing_distance(points_Nx3: np.ndarray, azimuth: float, elevation: float, fov_deg: float = _DEFAULT_FOV_DEG,
                     margin: float = 1.08) -> float:
  """The smallest orbit distance at which every point (e.g. all frames of a window) lies inside the view, times
  `margin`.

  In the camera frame of the same orbit at distance 1, a point at depth z1 and offsets (x, y) stays inside a
  square frustum of half-angle h at distance D iff D >= 1 + z1 + max(|x|, |y|) / tan(h).
  """
  view = orbit(azimuth, elevation, 1.0, target=(0.0, 0.0, 0.0), fov_deg=fov_deg).view_4x4
  p_cam = points_Nx3 @ view[:3, :3].T + view[:3, 3]
  need = 1.0 + p_cam[:, 2] + np.abs(p_cam[:, :2]).max(axis=1) / np.tan(np.radians(fov_deg) / 2)
  return float(need.max() * margin)
