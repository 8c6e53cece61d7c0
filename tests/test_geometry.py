"""Numpy geometry: rigid algebra against 4x4 homogeneous matrices, the unit box in closed form, window covers,
vertex normals against a loop over faces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import trimesh

from blarm_jax import geometry


def _homogeneous(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray) -> np.ndarray:
  out = np.zeros(rot_Nx3x3.shape[:-2] + (4, 4))
  out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = rot_Nx3x3, trans_Nx3, 1.0
  return out


def _random(rng, shape):
  return Rotation.random(int(np.prod(shape)), random_state=rng).as_matrix().reshape(shape + (3, 3)), \
      rng.normal(size=shape + (3,))


def test_compose_and_invert_are_products_and_inverses_of_homogeneous_matrices():
  rng = np.random.default_rng(0)
  (ra, ta), (rb, tb) = _random(rng, (5,)), _random(rng, (5,))
  rot, trans = geometry.compose(ra, ta, rb, tb)
  np.testing.assert_allclose(_homogeneous(rot, trans), _homogeneous(ra, ta) @ _homogeneous(rb, tb), atol=1e-12)
  inv_rot, inv_trans = geometry.invert(ra, ta)
  np.testing.assert_allclose(_homogeneous(inv_rot, inv_trans), np.linalg.inv(_homogeneous(ra, ta)), atol=1e-12)


def test_world_bones_apply_the_root_after_each_component():
  rng = np.random.default_rng(1)
  rot, trans = _random(rng, (3, 4))  # 3 frames, J = 4
  (root_rot, root_trans), (world_rot, world_trans) = geometry.world_from_relative(rot, trans)
  np.testing.assert_array_equal(root_rot, rot[:, 0])
  for t in range(3):
    for j in range(1, 4):
      expected = _homogeneous(rot[t, 0], trans[t, 0]) @ _homogeneous(rot[t, j], trans[t, j])
      np.testing.assert_allclose(_homogeneous(world_rot[t, j - 1], world_trans[t, j - 1]), expected, atol=1e-12)


def test_unnormalized_transforms_conjugate_the_normalization():
  """S^-1(A(S(x))) == A'(x) for S(x) = (x - c) s."""
  rng = np.random.default_rng(2)
  rot, trans = _random(rng, (6,))
  center, scale = rng.normal(size=3), 0.37
  x = rng.normal(size=(10, 3))
  rot_in, trans_in = geometry.unnormalize_transforms(rot, trans, center, scale)
  moved_n = np.einsum("kij,nj->kni", rot, (x - center) * scale) + trans[:, None]
  np.testing.assert_allclose(moved_n / scale + center, np.einsum("kij,nj->kni", rot_in, x) + trans_in[:, None],
                             atol=1e-12)


def test_unit_box_transform_closed_form():
  verts = np.array([[1, 2, 3], [3, 3, 3], [2, 2, 7]], float)
  center, scale = geometry.unit_box_transform(verts)
  np.testing.assert_allclose(center, [2, 2.5, 5])
  assert scale == pytest.approx(1 / 4)
  assert geometry.unit_box_transform(np.ones((4, 3)))[1] == 1.0  # a degenerate box keeps its size


@pytest.mark.parametrize("max_frames", [2, 3, 8])
def test_windows_cover_every_frame_and_share_one_frame(max_frames):
  for num_frames in range(1, 30):
    starts = geometry.window_starts(num_frames, max_frames)
    assert starts[0] == 0 and starts[-1] + max_frames >= num_frames  # the last window reaches the end
    assert all(b - a == max_frames - 1 for a, b in zip(starts, starts[1:]))  # window w ends where w + 1 starts
    assert len(starts) == 1 or starts[-1] < num_frames - 1  # no window starts on the last frame


def test_pad_frames_holds_the_last_frame():
  frames = np.arange(6).reshape(3, 2)
  np.testing.assert_array_equal(geometry.pad_frames(frames, 5), [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
  assert geometry.pad_frames(frames, 2) is frames or np.array_equal(geometry.pad_frames(frames, 2), frames)


def test_strided_window_starts_cut_whole_windows():
  assert geometry.strided_window_starts(20, 4, 3, max_windows=3) == [0, 3, 6]
  assert geometry.strided_window_starts(3, 4, 3) == [0]  # from frame 0 a short sequence is one (padded) window
  assert geometry.strided_window_starts(8, 4, 3, first_frame=5) == []  # from a later frame only whole windows
  assert geometry.strided_window_starts(16, 4, 4) == [0, 4, 8, 12]


def _normals_by_a_loop(verts_Vx3, faces_Fx3, lonely):
  """Each face's cross product (twice its area times its normal) added to its corners, then normalized."""
  total = np.zeros((len(verts_Vx3), 3))
  for a, b, c in faces_Fx3:
    n = np.cross(verts_Vx3[b] - verts_Vx3[a], verts_Vx3[c] - verts_Vx3[a])
    for k in (a, b, c):
      total[k] += n
  length = np.linalg.norm(total, axis=1, keepdims=True)
  return np.where(length > 0, total / np.maximum(length, 1e-300), lonely)


def test_vertex_normals_match_a_loop_over_faces_with_either_fallback():
  rng = np.random.default_rng(3)
  verts = rng.normal(size=(40, 3))
  faces = rng.integers(0, 36, size=(60, 3))  # vertices 36..39 are on no face
  faces[0] = (5, 5, 6)  # a repeated corner
  verts[8] = verts[7]
  faces[1] = (7, 8, 36)  # two coincident corners: zero area; vertex 36 is on this face only
  frames = np.stack([verts, 2 * verts + 1, verts @ Rotation.random(random_state=rng).as_matrix().T])
  lonely = [36, 37, 38, 39]
  for fallback, expected_lonely in [(None, [0.0, 0.0, 0.0]), ("z", [0.0, 0.0, 1.0])]:
    normals = geometry.vertex_normals(verts, faces, fallback=fallback)
    np.testing.assert_allclose(normals, _normals_by_a_loop(verts, faces, expected_lonely), atol=1e-12)
    np.testing.assert_array_equal(normals[lonely], np.tile(expected_lonely, (4, 1)))
    # Frames as leading axes, each its own mesh.
    np.testing.assert_allclose(geometry.vertex_normals(frames, faces, fallback=fallback),
                               [_normals_by_a_loop(f, faces, expected_lonely) for f in frames], atol=1e-12)
  # Normals of a sphere point outwards; a flat strip faces +z.
  sphere = trimesh.creation.icosphere(subdivisions=3)
  assert np.all(np.sum(geometry.vertex_normals(sphere.vertices, sphere.faces) * sphere.vertices, axis=1) > 0.9999)
  flat_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], float)
  flat_f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
  np.testing.assert_allclose(geometry.vertex_normals(flat_v, flat_f), np.tile([0, 0, 1.0], (6, 1)), atol=1e-15)
  # A face too small to normalize reliably: normalized without a fallback, +z with one.
  tiny_v, tiny_f = np.array([[0, 0, 0], [1e-11, 0, 0], [0, 1e-11, 0]]), np.array([[0, 1, 2]])
  np.testing.assert_allclose(geometry.vertex_normals(tiny_v, tiny_f), np.tile([0, 0, 1.0], (3, 1)))
  np.testing.assert_array_equal(geometry.vertex_normals(tiny_v, tiny_f, fallback="z"), np.tile([0, 0, 1.0], (3, 1)))
  with pytest.raises(ValueError):
    geometry.vertex_normals(verts, faces, fallback="x")


def test_vertex_normal_sums_keep_the_vertices_float_type():
  sphere = trimesh.creation.icosphere(subdivisions=1)
  sums = geometry.vertex_normal_sums(sphere.vertices.astype(np.float32), sphere.faces)
  assert sums.dtype == np.float32
  unit = sums / np.linalg.norm(sums, axis=1, keepdims=True)
  np.testing.assert_allclose(unit, geometry.vertex_normals(sphere.vertices, sphere.faces), atol=1e-6)


def test_quaternions_against_scipy_with_the_identity_for_zero_and_sign_continuity():
  rng = np.random.default_rng(7)
  quat = rng.normal(size=(50, 4))
  rot = geometry.quaternion_to_rotation(3.0 * quat)  # any length: normalized first
  np.testing.assert_allclose(rot, Rotation.from_quat(quat).as_matrix(), atol=1e-12)
  np.testing.assert_allclose(geometry.quaternion_to_rotation(geometry.rotation_to_quaternion(rot)), rot, atol=1e-12)
  np.testing.assert_array_equal(geometry.normalize_quaternions(np.zeros((2, 4))), [[0, 0, 0, 1.0]] * 2)
  np.testing.assert_array_equal(geometry.quaternion_to_rotation(np.zeros(4)), np.eye(3))
  # Keys over time (T, N, 4) with random signs: flipped back to one hemisphere, each the same rotation as before.
  rotvec_TxNx3 = np.linspace(0, 1, 20)[:, None, None] * rng.normal(size=(1, 3, 3))
  smooth = Rotation.from_rotvec(rotvec_TxNx3.reshape(-1, 3)).as_quat().reshape(20, 3, 4)
  signs = rng.choice([-1.0, 1.0], size=(20, 3, 1))
  fixed = geometry.sign_continuous(smooth * signs)
  assert np.all(np.sum(fixed[1:] * fixed[:-1], axis=-1) > 0)
  np.testing.assert_allclose(np.abs(np.sum(fixed * smooth, axis=-1)), 1.0, atol=1e-12)
