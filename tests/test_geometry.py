"""Numpy geometry: rigid algebra against 4x4 homogeneous matrices, the unit box in closed form, window covers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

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
