"""Gradient ICP against scipy's rotation group, brute-force numpy chamfer, finite differences and known transforms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from blarm_jax.errors import UserError
from blarm_jax.eval import icp

# One cloud size for every ICP run in this file (and in test_eval_metrics.py), so the jitted ICP compiles once.
ICP_POINTS = 200


def _brute_chamfer_sq(source_Nx3: np.ndarray, target_Mx3: np.ndarray) -> float:
  dist_NxM = np.sum((source_Nx3[:, None, :] - target_Mx3[None, :, :]) ** 2, axis=-1)
  return float(dist_NxM.min(axis=1).mean() + dist_NxM.min(axis=0).mean())


def _brute_chamfer_sq_grads(source_Nx3: np.ndarray, target_Mx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Closed-form gradient of the squared chamfer, ties split equally among the minima."""
  n, m = len(source_Nx3), len(target_Mx3)
  diff_NxMx3 = source_Nx3[:, None, :] - target_Mx3[None, :, :]
  dist_NxM = np.sum(diff_NxMx3 ** 2, axis=-1)
  row_hit = np.isclose(dist_NxM, dist_NxM.min(axis=1, keepdims=True), rtol=0, atol=1e-12)
  col_hit = np.isclose(dist_NxM, dist_NxM.min(axis=0, keepdims=True), rtol=0, atol=1e-12)
  weight_NxM = row_hit / row_hit.sum(1, keepdims=True) / n + col_hit / col_hit.sum(0, keepdims=True) / m
  grad_src = 2 * np.einsum("nm,nmd->nd", weight_NxM, diff_NxMx3)
  grad_tgt = -2 * np.einsum("nm,nmd->md", weight_NxM, diff_NxMx3)
  return grad_src, grad_tgt


def _asymmetric_cloud(n: int, seed: int) -> np.ndarray:
  """Random points in an elongated box: no rotation or reflection maps the cloud onto itself."""
  return np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3)) * np.array([1.0, 0.6, 0.3])


def _angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
  return float(np.rad2deg(Rotation.from_matrix(np.asarray(rot_a, np.float64).T @ rot_b).magnitude()))


def test_axis_aligned_rotations_are_the_cube_group():
  starts = icp.axis_aligned_rotations()
  assert starts.shape == (24, 3, 3)
  np.testing.assert_array_equal(starts[0], np.eye(3))
  group = Rotation.create_group("O").as_matrix()
  # Every start is one of scipy's 24 octahedral rotations, and no two starts are the same.
  match = np.all(np.isclose(starts[:, None], group[None]), axis=(-2, -1))
  assert np.all(match.sum(axis=1) == 1) and np.all(match.sum(axis=0) == 1)


def test_apply_similarity_matches_numpy():
  rng = np.random.default_rng(0)
  rotation = Rotation.random(random_state=1).as_matrix()
  sim = icp.Similarity(rotation, rng.normal(size=3), rng.uniform(0.5, 2, 3), np.nan)
  points_BxNx3 = rng.normal(size=(2, 5, 3))
  expected = np.stack([[rotation @ (sim.scale * p) + sim.translation for p in batch] for batch in points_BxNx3])
  np.testing.assert_allclose(icp.apply_similarity(sim, points_BxNx3), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("chunk", [7, 64])
def test_squared_chamfer_matches_brute_force(chunk):
  rng = np.random.default_rng(3)
  source, target = rng.normal(size=(45, 3)) + 2.0, rng.normal(size=(31, 3)) + 2.0
  value = icp.squared_chamfer(jnp.asarray(source, jnp.float32), jnp.asarray(target, jnp.float32), chunk=chunk)
  np.testing.assert_allclose(float(value), _brute_chamfer_sq(source, target), rtol=1e-5)


@pytest.mark.parametrize("chunk", [5, 64])  # chunks recomputed (5 does not divide 23: padding) or one kept block
def test_squared_chamfer_gradient_closed_form_and_finite_differences(chunk):
  rng = np.random.default_rng(4)
  source, target = rng.normal(size=(23, 3)), rng.normal(size=(17, 3))
  with jax.enable_x64(True):
    fun = jax.jit(lambda s, t: icp.squared_chamfer(s, t, chunk=chunk))
    grads = jax.grad(fun, argnums=(0, 1))(jnp.asarray(source), jnp.asarray(target))
    expected = _brute_chamfer_sq_grads(source, target)
    np.testing.assert_allclose(grads[0], expected[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(grads[1], expected[1], rtol=1e-9, atol=1e-12)
    # The loss is smooth where no nearest neighbour changes: small steps see the same assignment.
    check_grads(fun, (jnp.asarray(source), jnp.asarray(target)), order=1, modes=["rev"], eps=1e-6)


@pytest.mark.parametrize("chunk", [2, 8])
def test_duplicates_become_weights_with_the_same_loss_and_gradient(chunk):
  rng = np.random.default_rng(5)
  distinct_src, distinct_tgt = rng.normal(size=(6, 3)), rng.normal(size=(5, 3))
  # Duplicates on both sides: source point 0 has a tied pair of nearest neighbours among the targets, and so on.
  source = distinct_src[[0, 1, 2, 2, 3, 4, 5, 5, 5]]
  target = distinct_tgt[[0, 0, 1, 2, 3, 3, 4]]
  points_s, weights_s, valid_s = icp.unique_points(source)
  points_t, weights_t, valid_t = icp.unique_points(target)
  assert valid_s.sum() == 6 and valid_t.sum() == 5
  np.testing.assert_allclose(weights_s.sum(), 1.0)
  k_s, k_t = valid_s.sum(), valid_t.sum()
  with jax.enable_x64(True):
    loss, grad_s = jax.value_and_grad(lambda s: icp.squared_chamfer(
        s, points_t[:k_t], source_weights_N=weights_s[:k_s], target_weights_M=weights_t[:k_t], chunk=chunk))(
            jnp.asarray(points_s[:k_s]))
  assert float(loss) == pytest.approx(_brute_chamfer_sq(source, target), rel=1e-9)
  # The gradient at a distinct point is the sum of the (tie-split) gradients at its copies in the original cloud.
  expected_src, _ = _brute_chamfer_sq_grads(source, target)
  for i, point in enumerate(points_s[:k_s]):
    copies = np.all(source == point, axis=1)
    np.testing.assert_allclose(grad_s[i], expected_src[copies].sum(axis=0), atol=1e-12)


@pytest.mark.parametrize("start", [0, 13])
def test_icp_recovers_a_known_similarity(start):
  """Default path (24 starts, Adam lr 0.01, 200 iterations): 30 degrees off an axis-aligned start, per-axis scale."""
  source = _asymmetric_cloud(ICP_POINTS, seed=5)
  axis = np.random.default_rng(6).normal(size=3)
  rotation = Rotation.from_rotvec(np.deg2rad(30.0) * axis / np.linalg.norm(axis)).as_matrix()
  rotation = rotation @ icp.axis_aligned_rotations()[start]
  scale, translation = np.array([1.1, 0.9, 1.2]), np.array([0.2, -0.1, 0.3])
  target = (source * scale) @ rotation.T + translation

  best = icp.icp_align(source, target)
  assert _angle_deg(best.rotation, rotation) < 1.0
  np.testing.assert_allclose(best.scale, scale, atol=1e-2)
  np.testing.assert_allclose(best.translation, translation, atol=1e-2)
  moved = np.asarray(icp.apply_similarity(best, source), np.float64)
  # The reported loss is the brute-force loss of the reported parameters: they come from the same iterate.
  np.testing.assert_allclose(float(best.loss), _brute_chamfer_sq(moved, target), rtol=1e-3, atol=1e-7)
  assert _brute_chamfer_sq(moved, target) < 1e-5
  assert _brute_chamfer_sq(source, target) > 0.05


def test_icp_keeps_the_best_iterate_over_starts_and_iterations():
  """A target 90 degrees from the identity: the kept loss is the minimum over all starts and iterations."""
  source = _asymmetric_cloud(ICP_POINTS, seed=7)
  rotation = Rotation.from_euler("xz", [90.0, 10.0], degrees=True).as_matrix()
  target = source @ rotation.T + np.random.default_rng(8).normal(size=source.shape) * 0.01
  best, history = icp.icp_align(source, target, num_iters=200, return_history=True)
  history = np.asarray(history)
  assert history.shape == (200, 24)
  assert float(best.loss) == pytest.approx(history.min(), rel=1e-6)
  # Some starts stay in other basins: the start matters, and the best of them is kept.
  assert history.min(axis=0).max() > 10 * history.min()
  assert _angle_deg(best.rotation, rotation) < 1.0
  # A step far too large never improves on the starts: the best iterate is not the last one.
  best, history = icp.icp_align(source, target, lr=1.0, return_history=True)
  history = np.asarray(history)
  assert float(best.loss) == pytest.approx(history.min(), rel=1e-6)
  assert history[-1].min() > 1.2 * float(best.loss)


def test_icp_with_duplicate_points_matches_the_brute_force_loss():
  distinct = _asymmetric_cloud(150, seed=9)
  source = np.concatenate([distinct, distinct[:ICP_POINTS - 150]])  # 50 duplicates: 50 rows become padding
  rotation = Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix()
  target = source @ rotation.T + np.array([0.1, 0.0, -0.2])
  best = icp.icp_align(source, target)
  assert _angle_deg(best.rotation, rotation) < 1.0
  moved = np.asarray(icp.apply_similarity(best, source), np.float64)
  np.testing.assert_allclose(float(best.loss), _brute_chamfer_sq(moved, target), rtol=1e-3, atol=1e-7)


def test_icp_ignores_invalid_rows_wherever_they_are():
  """Rows marked invalid (padding) take no part, even where they would be the nearest neighbours."""
  offset = np.array([0.05, 0.0, 0.0])
  source = _asymmetric_cloud(150, seed=10)
  target = source + offset + np.random.default_rng(11).normal(size=source.shape) * 0.01

  def padded(points_Kx3, fill_Px3):
    points, weights, valid = icp.unique_points(points_Kx3)
    pad = len(fill_Px3)
    return (np.concatenate([points, fill_Px3]).astype(np.float32),
            np.concatenate([weights, np.zeros(pad)]).astype(np.float32), np.concatenate([valid, np.zeros(pad, bool)]))

  # Invalid source rows that the solution moves exactly onto target points, and invalid target rows exactly where
  # the solution moves source points: counted, they would pull the loss below the true chamfer.
  src = padded(source, target[:ICP_POINTS - 150] - offset)
  tgt = padded(target, source[:ICP_POINTS - 150] + offset)
  best, _ = icp._icp(src, tgt, jnp.asarray(icp.axis_aligned_rotations()), jnp.float32(0.01), num_iters=200,
                     chunk=ICP_POINTS, start_batch=24)
  moved = np.asarray(icp.apply_similarity(best, source), np.float64)
  np.testing.assert_allclose(float(best.loss), _brute_chamfer_sq(moved, target), rtol=1e-3)
  np.testing.assert_allclose(best.translation, offset, atol=1e-2)


def test_icp_rejects_bad_clouds():
  with pytest.raises(UserError, match="source"):
    icp.icp_align(np.zeros((0, 3)), np.zeros((5, 3)))
  with pytest.raises(UserError, match="target"):
    icp.icp_align(np.zeros((5, 3)), np.full((5, 3), np.nan))


def test_icp_subsets_follow_the_seeded_permutation():
  source = _asymmetric_cloud(300, seed=8)
  target = source + np.array([0.05, 0.0, 0.0])
  sub = icp.subset_indices(300, ICP_POINTS, seed=44)
  assert len(np.unique(sub)) == ICP_POINTS
  via_option = icp.icp_align(source, target, num_points=ICP_POINTS, seed=44)
  via_subsets = icp.icp_align(source[sub], target[sub])
  np.testing.assert_allclose(via_option.translation, via_subsets.translation, atol=1e-6)
  compiled = icp._icp._cache_size()
  icp.icp_align(target[sub], source[sub], lr=0.02)
  assert icp._icp._cache_size() == compiled  # new data and a new learning rate reuse the compiled ICP
  np.testing.assert_allclose(via_option.translation, [0.05, 0.0, 0.0], atol=5e-3)
