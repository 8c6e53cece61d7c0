"""Camera matrices against closed forms of the OpenGL conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from blarm_jax.errors import UserError
from blarm_jax.render import camera as cam_lib


def _apply(m_4x4, p_3):
  q = m_4x4 @ np.append(np.asarray(p_3, dtype=np.float64), 1.0)
  return q[:3] / q[3]


def test_look_at_from_plus_z_is_a_translation():
  view = cam_lib.look_at_matrix((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))
  expected = np.eye(4)
  expected[2, 3] = -5.0
  np.testing.assert_allclose(view, expected, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_look_at_maps_eye_target_and_up(seed):
  rng = np.random.default_rng(seed)
  eye, target = rng.normal(size=3) * 3, rng.normal(size=3)
  up = rng.normal(size=3)
  view = cam_lib.look_at_matrix(eye, target, up)
  rot = view[:3, :3]
  np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
  assert np.linalg.det(rot) == pytest.approx(1.0)
  np.testing.assert_allclose(_apply(view, eye), 0.0, atol=1e-12)
  # The target lies straight ahead, on -z at its distance.
  np.testing.assert_allclose(_apply(view, target), [0.0, 0.0, -np.linalg.norm(target - eye)], atol=1e-12)
  # The world up vector lands in the eye's y-z plane, pointing up.
  up_eye = rot @ up
  assert abs(up_eye[0]) < 1e-12 and up_eye[1] > 0


def test_orbit_positions():
  target = np.array([0.1, -0.2, 0.3])
  for az, el, expected_dir in [(0, 0, (0, 0, 1)), (90, 0, (1, 0, 0)), (180, 0, (0, 0, -1)), (-90, 0, (-1, 0, 0)),
                               (0, 90, (0, 1, 0)), (45, -90, (0, -1, 0))]:
    camera = cam_lib.orbit(az, el, 2.5, target)
    np.testing.assert_allclose(camera.eye, target + 2.5 * np.array(expected_dir, dtype=np.float64), atol=1e-12)
    np.testing.assert_allclose(_apply(camera.view_4x4, target), [0, 0, -2.5], atol=1e-12)
  # Elevation 30 at azimuth 0: up and in front.
  camera = cam_lib.orbit(0, 30, 2.0)
  np.testing.assert_allclose(camera.eye, [0.0, 2.0 * math.sin(math.pi / 6), 2.0 * math.cos(math.pi / 6)],
                             atol=1e-12)


def test_orbit_is_continuous_through_the_pole():
  near_pole = cam_lib.orbit(30, 89.999, 2.0).view_4x4
  at_pole = cam_lib.orbit(30, 90.0, 2.0).view_4x4
  np.testing.assert_allclose(near_pole, at_pole, atol=1e-4)


def test_projection_frustum_edges_and_clip_planes():
  camera = cam_lib.Camera(np.eye(4), fov_deg=50.0, near=0.1, far=20.0)
  aspect = 1.5
  proj = camera.projection(aspect)
  half = math.tan(math.radians(25.0))
  z = 3.0
  np.testing.assert_allclose(_apply(proj, (0.0, half * z, -z))[1], 1.0, atol=1e-12)
  np.testing.assert_allclose(_apply(proj, (half * z * aspect, 0.0, -z))[0], 1.0, atol=1e-12)
  np.testing.assert_allclose(_apply(proj, (0.0, 0.0, -0.1))[2], -1.0, atol=1e-12)
  np.testing.assert_allclose(_apply(proj, (0.0, 0.0, -20.0))[2], 1.0, atol=1e-12)


def test_project_pixels_follow_image_convention():
  camera = cam_lib.look_at((0.0, 0.0, 4.0), fov_deg=60.0)
  width, height = 200, 100
  f = 1.0 / math.tan(math.radians(30.0))
  pixels, depth = camera.project(np.array([[0.0, 0.0, 0.0], [0.5, 0.25, 1.0]]), width, height)
  np.testing.assert_allclose(pixels[0], [100.0, 50.0])
  np.testing.assert_allclose(depth, [4.0, 3.0])
  # x right, y down from the top-left corner; square pixels: both scale by f * height / 2 per unit of x/z.
  np.testing.assert_allclose(pixels[1], [100.0 + f * 0.5 / 3.0 * 50.0, 50.0 - f * 0.25 / 3.0 * 50.0])


@pytest.mark.parametrize("elevation", [-75.0, 0.0, 35.0, 89.0])
def test_framing_distance_is_the_tightest_fit(elevation):
  """At the returned distance (margin 1) every point projects inside the image and one touches its border."""
  rng = np.random.default_rng(int(elevation) + 100)
  points = rng.normal(size=(200, 3)) * np.array([0.6, 0.3, 0.2]) + np.array([0.1, -0.2, 0.05])
  azimuth, fov, size = float(rng.uniform(0, 360)), 40.0, 64
  for margin in (1.0, 1.08):
    distance = cam_lib.framing_distance(points, azimuth, elevation, fov, margin=margin)
    pixels, depth = cam_lib.orbit(azimuth, elevation, distance, fov_deg=fov).project(points, size, size)
    assert (depth > 0).all()
    offset = np.abs(pixels - size / 2).max() / (size / 2)  # 1 at the image border
    if margin == 1.0:
      assert offset == pytest.approx(1.0, abs=1e-9)
    else:
      assert 0.85 < offset < 1.0


def test_bad_cameras_raise_user_errors():
  with pytest.raises(UserError):
    cam_lib.look_at((0, 0, 1), (0, 0, 1))
  with pytest.raises(UserError):
    cam_lib.look_at((0, 1, 0), (0, 0, 0), up=(0, 1, 0))
  with pytest.raises(UserError):
    cam_lib.Camera(np.eye(4), fov_deg=180.0)
  with pytest.raises(UserError):
    cam_lib.Camera(np.eye(4), near=1.0, far=0.5)
  with pytest.raises(UserError):
    cam_lib.orbit(0, 0, 0.0)
