"""Rendered images against what the camera model and the light predict, worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from blarm_jax.errors import UserError
from blarm_jax.render import camera as cam_lib
from blarm_jax.render import renderer as renderer_lib

UNLIT = dict(ambient=1.0, diffuse=0.0)


def _quad(center, half_x, half_y, z=0.0):
  """Two triangles in the plane z, wound counter-clockwise seen from +z; vertices BL, BR, TR, TL."""
  cx, cy = center
  verts = np.array([[cx - half_x, cy - half_y, z], [cx + half_x, cy - half_y, z],
                    [cx + half_x, cy + half_y, z], [cx - half_x, cy + half_y, z]], dtype=np.float32)
  faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
  return verts, faces


def _ndc_to_world(x_ndc, y_ndc, depth, camera, aspect):
  """Camera on +z looking at the origin: the world x, y seen at NDC (x, y) on the plane at `depth`."""
  return x_ndc * depth * aspect / camera.focal, y_ndc * depth / camera.focal


@pytest.mark.parametrize("width,height,distance,fov", [(128, 128, 3.0, 40.0), (160, 120, 2.2, 55.0)])
def test_cube_covers_predicted_area(width, height, distance, fov):
  side = 1.0
  cube = trimesh.creation.box(extents=(side, side, side))
  camera = cam_lib.look_at((0.0, 0.0, distance), fov_deg=fov)
  _, mask = renderer_lib.render(cube.vertices, cube.faces, camera, width=width, height=height)
  f = 1.0 / math.tan(math.radians(fov) / 2)
  side_ndc = f * side / (distance - side / 2)
  side_px = side_ndc * height / 2  # square pixels: x and y share the scale height / 2 per NDC unit
  assert mask.sum() == pytest.approx(side_px**2, rel=0.01)
  cols = np.nonzero(mask.max(axis=0) > 0.5)[0]
  rows = np.nonzero(mask.max(axis=1) > 0.5)[0]
  assert cols.size == pytest.approx(side_px, abs=1.01)
  assert rows.size == pytest.approx(side_px, abs=1.01)
  assert (cols.min() + cols.max() + 1) / 2 == pytest.approx(width / 2, abs=0.51)
  assert (rows.min() + rows.max() + 1) / 2 == pytest.approx(height / 2, abs=0.51)


def test_colors_background_and_pixel_aligned_coverage():
  width, height = 64, 48
  camera = cam_lib.look_at((0.0, 0.0, 2.0), fov_deg=45.0)
  aspect = width / height
  # Two quads whose edges fall on pixel boundaries: NDC x in [-0.5, 0] and [0, 0.5], y in [-0.5, 0.5].
  x0, y0 = _ndc_to_world(-0.25, 0.0, 2.0, camera, aspect)
  hx, hy = _ndc_to_world(0.25, 0.5, 2.0, camera, aspect)
  left_v, left_f = _quad((x0, y0), hx, hy)
  right_v, right_f = _quad((-x0, y0), hx, hy)
  verts = np.concatenate([left_v, right_v])
  faces = np.concatenate([left_f, right_f + 4])
  colors = np.array([[200, 30, 90]] * 4 + [[10, 250, 128]] * 4, dtype=np.uint8)
  background = (0.2, 0.4, 0.6)
  for shading in ("smooth", "flat"):
    rgb, mask = renderer_lib.render(verts, faces, camera, width=width, height=height, vertex_colors=colors,
                                    background=background, shading=shading, **UNLIT)
    expected_mask = np.zeros((height, width), dtype=np.float32)
    expected_mask[12:36, 16:48] = 1.0
    np.testing.assert_array_equal(mask, expected_mask)
    np.testing.assert_array_equal(rgb[12:36, 16:32], np.broadcast_to(colors[0], (24, 16, 3)))
    np.testing.assert_array_equal(rgb[12:36, 32:48], np.broadcast_to(colors[4], (24, 16, 3)))
    outside = expected_mask == 0
    np.testing.assert_array_equal(rgb[outside], np.broadcast_to([51, 102, 153], (int(outside.sum()), 3)))


def test_uniform_color_and_float_vertex_colors():
  camera = cam_lib.look_at((0.0, 0.0, 2.0))
  verts, faces = _quad((0.0, 0.0), 0.3, 0.3)
  rgb, mask = renderer_lib.render(verts, faces, camera, width=32, color=(0.2, 0.6, 1.0), **UNLIT)
  np.testing.assert_array_equal(rgb[mask == 1.0], np.broadcast_to([51, 153, 255], (int((mask == 1).sum()), 3)))
  rgb2, _ = renderer_lib.render(verts, faces, camera, width=32, vertex_colors=np.full((4, 3), 0.6), **UNLIT)
  assert np.all(rgb2[mask == 1.0] == 153)


def test_mask_is_coverage_and_rgb_is_composited():
  width = height = 96
  camera = cam_lib.look_at((0.0, 0.0, 3.0), fov_deg=40.0)
  # A slanted triangle: its edges cut pixels at every fraction.
  tri_ndc = np.array([[-0.8, -0.7], [0.75, -0.3], [-0.1, 0.85]])
  verts = np.array([(*_ndc_to_world(x, y, 3.0, camera, 1.0), 0.0) for x, y in tri_ndc], dtype=np.float32)
  faces = np.array([[0, 1, 2]], dtype=np.int32)
  color = np.array([240, 20, 60], dtype=np.uint8)
  background = np.array([0.0, 1.0, 0.5])
  rgb, mask = renderer_lib.render(verts, faces, camera, width=width, height=height,
                                  vertex_colors=np.tile(color, (3, 1)), background=tuple(background), **UNLIT)
  px = (tri_ndc + 1.0) / 2.0 * width
  area_px = 0.5 * abs(np.cross(px[1] - px[0], px[2] - px[0]))
  assert mask.sum() == pytest.approx(area_px, rel=0.005)
  partial = (mask > 0) & (mask < 1)
  assert partial.sum() > 50  # anti-aliased edges
  expected = mask[..., None] * color + (1.0 - mask[..., None]) * np.round(background * 255)
  np.testing.assert_allclose(rgb, expected, atol=1.5)
  # Without multisampling coverage is all or nothing.
  _, hard = renderer_lib.render(verts, faces, camera, width=width, height=height, samples=0, **UNLIT)
  assert set(np.unique(hard)) <= {0.0, 1.0}
  assert hard.sum() == pytest.approx(area_px, rel=0.02)


def test_depth_of_planes():
  width = height = 64
  distance = 2.5
  camera = cam_lib.look_at((0.0, 0.0, distance), fov_deg=50.0)
  verts, faces = _quad((0.0, 0.0), 0.4, 0.3)
  _, mask, depth = renderer_lib.render(verts, faces, camera, width=width, height=height, return_depth=True)
  inside = mask == 1.0
  assert inside.sum() > 200
  np.testing.assert_allclose(depth[inside], distance, rtol=1e-5)
  assert np.all(depth[mask == 0] == 0.0)
  # A plane tilted by 35 degrees about y, 0.3 behind the origin: depth at pixel centres by ray casting.
  angle = math.radians(35.0)
  rot = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
  big_v, big_f = _quad((0.0, 0.0), 4.0, 4.0)
  plane_v = (big_v @ rot.T + np.array([0.0, 0.0, -0.3])).astype(np.float32)
  _, mask, depth = renderer_lib.render(plane_v, big_f, camera, width=width, height=height, return_depth=True)
  assert np.all(mask == 1.0)
  normal = rot @ np.array([0.0, 0.0, 1.0])
  point = np.array([0.0, 0.0, -0.3])
  jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  x_ndc, y_ndc = 2 * jj / width - 1, 1 - 2 * ii / height
  rays = np.stack([x_ndc / camera.focal, y_ndc / camera.focal, -np.ones_like(x_ndc)], axis=-1)
  eye = np.array([0.0, 0.0, distance])
  s = ((point - eye) @ normal) / (rays @ normal)
  np.testing.assert_allclose(depth, s, rtol=1e-4)


@pytest.mark.parametrize("shading", ["smooth", "flat"])
def test_lambert_fixed_light_and_headlight(shading):
  camera = cam_lib.look_at((0.0, 0.0, 3.0))
  verts, faces = _quad((0.0, 0.0), 0.5, 0.5)
  angle = math.radians(50.0)
  rot = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
  tilted = (verts @ rot.T).astype(np.float32)
  base = np.array([200, 150, 100], dtype=np.float64)
  colors = np.tile(base.astype(np.uint8), (4, 1))
  ambient, diffuse = 0.25, 0.6
  common = dict(vertex_colors=colors, ambient=ambient, diffuse=diffuse, shading=shading, width=48)

  rgb, mask = renderer_lib.render(tilted, faces, camera, **common)  # headlight: l = camera axis
  expected = np.round(base * (ambient + diffuse * math.cos(angle)))
  np.testing.assert_allclose(rgb[mask == 1.0], np.broadcast_to(expected, ((mask == 1).sum(), 3)), atol=1.0)

  light = np.array([1.0, 2.0, 2.0]) / 3.0
  normal = rot @ np.array([0.0, 0.0, 1.0])
  rgb, mask = renderer_lib.render(tilted, faces, camera, light_dir=tuple(light * 7), **common)
  expected = np.round(base * (ambient + diffuse * max(normal @ light, 0.0)))
  np.testing.assert_allclose(rgb[mask == 1.0], np.broadcast_to(expected, ((mask == 1).sum(), 3)), atol=1.0)

  # Seen from behind (reversed winding) the surface is lit as seen from the camera: two-sided.
  rgb_back, mask_back = renderer_lib.render(tilted, faces[:, ::-1], camera, **common)
  rgb_front, _ = renderer_lib.render(tilted, faces, camera, **common)
  np.testing.assert_allclose(rgb_back[mask_back == 1.0].astype(float), rgb_front[mask_back == 1.0], atol=1.0)

  # A light from behind the surface leaves only the ambient term.
  rgb, mask = renderer_lib.render(tilted, faces, camera, light_dir=tuple(-normal), **common)
  np.testing.assert_allclose(rgb[mask == 1.0], np.broadcast_to(np.round(base * ambient), ((mask == 1).sum(), 3)),
                             atol=1.0)


def test_smooth_shading_of_a_sphere_matches_the_analytic_sphere():
  radius, distance, width = 0.6, 3.0, 96
  sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
  camera = cam_lib.look_at((0.0, 0.0, distance), fov_deg=40.0)
  rgb, mask = renderer_lib.render(sphere.vertices, sphere.faces, camera, width=width, ambient=0.0, diffuse=1.0,
                                  color=(1.0, 1.0, 1.0))
  jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(width) + 0.5)
  rays = np.stack([(2 * jj / width - 1) / camera.focal, (1 - 2 * ii / width) / camera.focal,
                   -np.ones_like(jj, dtype=np.float64)], axis=-1)
  rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
  eye = np.array([0.0, 0.0, distance])
  b = rays @ eye
  disc = b**2 - (eye @ eye - radius**2)
  hit = disc > 0
  s = -b - np.sqrt(np.where(hit, disc, 0.0))
  normal_z = (eye[2] + s * rays[..., 2]) / radius  # the eye-space z of the unit normal (camera is unrotated)
  # Away from the silhouette, where the inscribed polyhedron and the sphere are hit at nearly the same point.
  interior = (mask == 1.0) & hit & (normal_z > 0.6)
  assert interior.sum() > 1000
  error = np.abs(rgb[..., 0][interior] - 255.0 * normal_z[interior])
  assert error.mean() < 1.0 and error.max() < 4.0
  flat_rgb, _ = renderer_lib.render(sphere.vertices, sphere.faces, camera, width=width, ambient=0.0,
                                    diffuse=1.0, color=(1.0, 1.0, 1.0), shading="flat")
  # Facets: flat shading departs further from the smooth sphere than interpolated normals do.
  assert np.abs(flat_rgb[..., 0][interior] - 255.0 * normal_z[interior]).mean() > error.mean()


def test_texture_orientation_and_colors():
  blocks = np.random.default_rng(3).integers(0, 256, size=(4, 4, 3), dtype=np.uint8)
  texture = np.repeat(np.repeat(blocks, 16, axis=0), 16, axis=1)  # 64x64, row 0 = top of the image
  width = 128
  camera = cam_lib.look_at((0.0, 0.0, 2.0), fov_deg=50.0)
  hx, hy = _ndc_to_world(0.8, 0.8, 2.0, camera, 1.0)
  verts, faces = _quad((0.0, 0.0), hx, hy)
  uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float32)  # BL, BR, TR, TL: glTF's v = 0 is the top
  rgb, _ = renderer_lib.render(verts, faces, camera, width=width, uv=uv, texture=texture,
                               vertex_colors=np.zeros((4, 3), np.uint8), **UNLIT)
  # The quad spans NDC [-0.8, 0.8]: pixels 12.8..115.2, so block k covers 12.8 + 25.6 * [k, k + 1).
  for r in range(4):
    for c in range(4):
      i, j = int(12.8 + 25.6 * (r + 0.5)), int(12.8 + 25.6 * (c + 0.5))
      np.testing.assert_array_equal(rgb[i - 3:i + 3, j - 3:j + 3], np.broadcast_to(blocks[r, c], (6, 6, 3)))


def test_render_sequence_moves_with_vertices_and_cameras():
  verts, faces = _quad((0.0, 0.0), 0.1, 0.1)
  offsets = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, -0.25, 0.2]], dtype=np.float32)
  verts_T = verts[None] + offsets[:, None]
  cameras = [cam_lib.look_at((0.0, 0.0, 2.0)), cam_lib.look_at((0.1, 0.0, 2.0), (0.1, 0.0, 0.0)),
             cam_lib.orbit(10.0, 5.0, 2.5)]
  width, height = 80, 64
  frames, masks = renderer_lib.render_sequence(verts_T, faces, cameras, width=width, height=height)
  assert frames.shape == (3, height, width, 3) and frames.dtype == np.uint8
  assert masks.shape == (3, height, width) and masks.dtype == np.float32
  jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  for t in range(3):
    centroid = np.array([(masks[t] * jj).sum(), (masks[t] * ii).sum()]) / masks[t].sum()
    predicted, _ = cameras[t].project(verts_T[t].mean(axis=0, keepdims=True), width, height)
    np.testing.assert_allclose(centroid, predicted[0], atol=0.25)
  # One static pose seen by several cameras.
  frames_s, masks_s = renderer_lib.render_sequence(verts[None], faces, cameras, width=width, height=height)
  for t in range(3):
    centroid = np.array([(masks_s[t] * jj).sum(), (masks_s[t] * ii).sum()]) / masks_s[t].sum()
    predicted, _ = cameras[t].project(verts.mean(axis=0, keepdims=True), width, height)
    np.testing.assert_allclose(centroid, predicted[0], atol=0.25)


def test_renderer_object_defaults_and_overrides():
  verts, faces = _quad((0.0, 0.0), 0.3, 0.3)
  camera = cam_lib.look_at((0.0, 0.0, 2.0))
  renderer = renderer_lib.Renderer(40, 24, samples=0)
  frames, masks = renderer.render_sequence(verts[None], faces, camera)
  assert frames.shape == (1, 24, 40, 3) and set(np.unique(masks)) <= {0.0, 1.0}
  rgb, mask, depth = renderer.render(verts, faces, camera, width=20, height=30, return_depth=True)
  assert rgb.shape == (30, 20, 3) and mask.shape == depth.shape == (30, 20)
  np.testing.assert_allclose(depth[mask == 1.0], 2.0, rtol=1e-5)


def test_bad_inputs_raise_user_errors():
  verts, faces = _quad((0.0, 0.0), 0.1, 0.1)
  camera = cam_lib.look_at((0.0, 0.0, 2.0))
  with pytest.raises(UserError, match="face"):
    renderer_lib.render(verts, faces + 3, camera)
  with pytest.raises(UserError, match="cameras"):
    renderer_lib.render_sequence(np.stack([verts] * 3), faces, [camera, camera])
  with pytest.raises(UserError, match="NaN"):
    renderer_lib.render(np.full_like(verts, np.nan), faces, camera)
  with pytest.raises(UserError, match="vertex_colors"):
    renderer_lib.render(verts, faces, camera, vertex_colors=np.zeros((3, 3), np.uint8))


def test_forked_child_of_a_rendering_parent_fails_fast():
  import os
  import signal

  verts, faces = _quad((0.0, 0.0), 0.1, 0.1)
  camera = cam_lib.look_at((0.0, 0.0, 2.0))
  renderer_lib.render(verts, faces, camera, width=8)
  pid = os.fork()
  if pid == 0:  # the child: a clear error, not a hang (SIGALRM ends a hang with a non-zero status)
    signal.alarm(20)
    try:
      renderer_lib.render(verts, faces, camera, width=8)
      code = 1
    except RuntimeError as e:
      code = 0 if "forked" in str(e) else 1
    except BaseException:  # noqa: BLE001
      code = 1
    os._exit(code)
  _, status = os.waitpid(pid, 0)
  assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def test_missing_egl_gives_one_line_error(monkeypatch):
  import moderngl

  def fail(*args, **kwargs):
    raise Exception("eglGetDisplay failed\nmore detail")

  monkeypatch.setattr(moderngl, "create_standalone_context", fail)
  monkeypatch.setattr(renderer_lib, "_CONTEXT", None)
  monkeypatch.setattr(renderer_lib, "_DEFAULT_RENDERER", None)
  with pytest.raises(RuntimeError) as info:
    renderer_lib.render(*_quad((0.0, 0.0), 0.1, 0.1), cam_lib.look_at((0.0, 0.0, 2.0)))
  assert isinstance(info.value, UserError)
  message = str(info.value)
  assert message.startswith(renderer_lib.EGL_HINT) and "\n" not in message and "eglGetDisplay" in message
