"""Losses and pair mining against hand-computed values, numpy evaluations of the formulas and finite differences."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from blarm_jax.ops import losses

_trajectory_loss = jax.jit(losses.trajectory_loss)
_descriptor = jax.jit(losses.motion_descriptor, static_argnames=("static_threshold", "eps", "axis_eps"))
_mine = jax.jit(losses.mine_contrastive_pairs, static_argnums=(2, 3),
                static_argnames=("theta_pos", "theta_neg", "hard_fraction", "static_threshold"))
_contrastive = jax.jit(losses.contrastive_loss)


# ----------------------------------------------------------------------------------------------- trajectory loss


def test_trajectory_loss_hand_computed():
  """Frame 0: errors (3,4,0), (0,0,1): L2 5, 1 (mean 3), L1 7, 1. Frame 1: errors (1,0,0), 0: L2 1, 0 (mean 0.5).

  L = (5/3 * 7 + 1/3 * 1 + 2 * 1 + 0) / 4 = 3.5.
  """
  target = np.zeros((2, 2, 3))
  pred = np.array([[[3.0, 4, 0], [0, 0, 1]], [[1, 0, 0], [0, 0, 0]]])
  np.testing.assert_allclose(losses.trajectory_loss(jnp.asarray(pred), jnp.asarray(target), eps=0.0), 3.5,
                             rtol=1e-6)
  np.testing.assert_allclose(_trajectory_loss(jnp.asarray(pred), jnp.asarray(target)), 3.5, rtol=1e-5)


def _numpy_trajectory_loss(pred, target, eps=1e-6):
  err = pred - target
  l2 = np.sqrt(np.sum(err**2, -1))
  omega = l2 / (l2.mean(-1, keepdims=True) + eps)
  return (omega * np.abs(err).sum(-1)).mean((-2, -1)), omega


def test_trajectory_loss_matches_numpy_and_vanishes_at_zero_error():
  rng = np.random.default_rng(0)
  pred, target = rng.normal(size=(2, 2, 4, 5, 3)), rng.normal(size=(2, 2, 4, 5, 3))
  out = _trajectory_loss(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32))
  assert out.shape == (2, 2)
  np.testing.assert_allclose(out, _numpy_trajectory_loss(pred, target)[0], rtol=1e-5)
  zero = jnp.asarray(target, jnp.float32)
  assert float(jnp.max(jnp.abs(_trajectory_loss(zero, zero)))) == 0.0
  grad = jax.jit(jax.grad(lambda p: jnp.sum(losses.trajectory_loss(p, zero))))(zero)
  assert np.all(np.isfinite(np.asarray(grad)))


def test_trajectory_loss_gradient_holds_focal_weights_fixed():
  """The gradient is that of sum(omega * L1) / (T N) with omega frozen: closed form and finite differences."""
  rng = np.random.default_rng(1)
  pred, target = rng.normal(size=(3, 4, 3)), rng.normal(size=(3, 4, 3))
  _, omega = _numpy_trajectory_loss(pred, target)
  closed_form = omega[..., None] * np.sign(pred - target) / (3 * 4)
  with jax.enable_x64(True):
    grad = np.asarray(jax.jit(jax.grad(losses.trajectory_loss))(jnp.asarray(pred), jnp.asarray(target)))
  np.testing.assert_allclose(grad, closed_form, rtol=1e-10)

  def frozen(p):
    return (omega * np.abs(p - target).sum(-1)).mean()

  step = 1e-6
  numeric = np.zeros_like(pred)
  for idx in np.ndindex(pred.shape):
    delta = np.zeros_like(pred)
    delta[idx] = step
    numeric[idx] = (frozen(pred + delta) - frozen(pred - delta)) / (2 * step)
  np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-9)
  # ... and not the gradient through the weights, which is a different objective.
  with jax.enable_x64(True):
    def unfrozen(p):
      err = p - jnp.asarray(target)
      l2 = jnp.sqrt(jnp.sum(err**2, -1))
      return jnp.mean(l2 / (jnp.mean(l2, -1, keepdims=True) + 1e-6) * jnp.sum(jnp.abs(err), -1))
    full = np.asarray(jax.jit(jax.grad(unfrozen))(jnp.asarray(pred)))
  assert np.max(np.abs(full - grad)) > 1e-2


# --------------------------------------------------------------------------------------------------------- entropy


def test_skinning_entropy_closed_forms_and_gradient():
  rng = np.random.default_rng(2)
  w = rng.dirichlet(np.ones(5), size=(2, 6))
  expected = -np.mean(np.sum(w * np.log(w + 1e-8), -1), -1)
  np.testing.assert_allclose(jax.jit(losses.skinning_entropy)(jnp.asarray(w, jnp.float32)), expected, rtol=1e-5)
  np.testing.assert_allclose(losses.skinning_entropy(jnp.full((3, 4), 0.25)), np.log(4.0), rtol=1e-5)
  np.testing.assert_allclose(losses.skinning_entropy(jnp.eye(4)), 0.0, atol=1e-6)
  with jax.enable_x64(True):
    check_grads(jax.jit(losses.skinning_entropy), (jnp.asarray(w),), order=1, modes=("rev",), eps=1e-7)


# ------------------------------------------------------------------------------------------------------ descriptor


def _numpy_descriptor(traj, delta, eps=1e-8, axis_eps=1e-3):
  """The appendix-D formulas, frame by frame and point by point, in float64."""
  num_frames, num_points = traj.shape[-3], traj.shape[-2]
  out = np.zeros((*traj.shape[:-3], num_frames - 2, num_points, 7))
  for idx in np.ndindex(traj.shape[:-3]):
    x = traj[idx]
    for t in range(1, num_frames - 1):
      for n in range(num_points):
        dm, dp = x[t, n] - x[t - 1, n], x[t + 1, n] - x[t, n]
        um, up = dm / (np.linalg.norm(dm) + eps), dp / (np.linalg.norm(dp) + eps)
        c = np.cross(um, up)
        r = c / (np.linalg.norm(c) + axis_eps)
        h = (um + up) / (np.linalg.norm(um + up) + eps)
        b = float(0.5 * (np.linalg.norm(dm) + np.linalg.norm(dp)) < delta)
        m = np.concatenate([(1 - b) * r, (1 - b) * h, [b]])
        out[idx][t - 1, n] = m / (np.linalg.norm(m) + eps)
  return out


def test_descriptor_matches_numpy_formulas():
  rng = np.random.default_rng(3)
  traj = np.cumsum(rng.normal(scale=0.05, size=(2, 5, 6, 3)), axis=-3)
  traj[0, :, 0] = traj[0, 0, 0]  # a static point
  out = _descriptor(jnp.asarray(traj, jnp.float32), 1e-3)
  assert out.shape == (2, 3, 6, 7)
  np.testing.assert_allclose(out, _numpy_descriptor(traj, 1e-3), atol=1e-5)


def test_descriptor_of_a_translation():
  """Exactly representable steps: r ~ 0, h = direction, not static.

  r is not exactly 0: compiled cross products of equal vectors leave rounding-sized residues (fused multiply-add),
  which axis_eps keeps short.
  """
  direction = np.array([0.5, -0.25, 0.125])
  start = np.random.default_rng(4).integers(-8, 8, size=(5, 3)) / 16.0
  traj = start[None] + (np.arange(6, dtype=np.float32)[:, None, None] * direction[None, None] / 8.0)
  desc = np.asarray(_descriptor(jnp.asarray(traj, jnp.float32), 1e-3))
  np.testing.assert_allclose(desc[..., :3], 0.0, atol=1e-4)
  np.testing.assert_allclose(desc[..., 3:6], np.broadcast_to(direction / np.linalg.norm(direction), (4, 5, 3)),
                             atol=1e-6)
  np.testing.assert_allclose(desc[..., 6], 0.0)


def test_descriptor_of_a_translation_with_float32_rounding():
  """Steps that round differently in float32 give only a short turning axis, not a random unit one."""
  rng = np.random.default_rng(5)
  direction = rng.normal(size=3)
  direction /= np.linalg.norm(direction)
  traj = (rng.uniform(-0.5, 0.5, size=(1, 50, 3)) + 0.0137 * np.arange(8)[:, None, None] * direction)
  desc = np.asarray(_descriptor(jnp.asarray(traj, jnp.float32), 1e-3))
  assert np.max(np.linalg.norm(desc[..., :3], axis=-1)) < 0.05
  np.testing.assert_allclose(desc[..., 3:6] @ direction, 1.0, atol=2e-3)


def test_descriptor_of_a_rotation_about_a_known_axis():
  rng = np.random.default_rng(6)
  axis = rng.normal(size=3)
  axis /= np.linalg.norm(axis)
  center = rng.uniform(-0.2, 0.2, size=3)
  points = rng.uniform(-0.5, 0.5, size=(20, 3))
  # Keep points away from the axis (they would be static): at least 0.1 from it.
  radial = (points - center) - ((points - center) @ axis)[:, None] * axis
  points = points + radial * np.maximum(0.0, 0.1 / np.linalg.norm(radial, axis=-1) - 1.0)[:, None]
  rotvec = 0.15 * np.arange(6)[:, None] * axis
  traj = np.stack([Rotation.from_rotvec(v).apply(points - center) + center for v in rotvec])
  desc = np.asarray(_descriptor(jnp.asarray(traj, jnp.float32), 1e-3), np.float64)
  r, h = desc[..., :3], desc[..., 3:6]
  # |r| = |h| here (both ~unit before the joint normalization); r is the axis, h the tangent at x_t.
  np.testing.assert_allclose(r / np.linalg.norm(r, axis=-1, keepdims=True), np.broadcast_to(axis, r.shape),
                             atol=1e-4)
  tangent = np.cross(axis, traj[1:-1] - center)
  tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
  np.testing.assert_allclose(h / np.linalg.norm(h, axis=-1, keepdims=True), tangent, atol=1e-4)
  np.testing.assert_allclose(np.linalg.norm(desc, axis=-1), 1.0, atol=1e-5)
  np.testing.assert_allclose(desc[..., 6], 0.0)


def test_descriptor_of_static_and_slow_points():
  rng = np.random.default_rng(7)
  still = np.repeat(rng.uniform(-0.5, 0.5, size=(1, 4, 3)), 5, axis=0)
  jitter = still + rng.normal(scale=1e-4, size=still.shape)  # moves ~2e-4 per frame < delta = 1e-3
  desc = np.asarray(_descriptor(jnp.asarray(np.concatenate([still, jitter], 1), jnp.float32), 1e-3))
  np.testing.assert_allclose(desc, np.broadcast_to(np.eye(7)[6], desc.shape), atol=1e-6)
  moving = np.asarray(_descriptor(jnp.asarray(jitter, jnp.float32), 1e-5))  # a smaller delta: moving
  np.testing.assert_allclose(moving[..., 6], 0.0)


def test_descriptor_gradient_matches_finite_differences():
  rng = np.random.default_rng(8)
  traj = np.cumsum(rng.normal(scale=0.1, size=(4, 3, 3)), axis=0)
  with jax.enable_x64(True):
    check_grads(jax.jit(functools.partial(losses.motion_descriptor, static_threshold=1e-3)), (jnp.asarray(traj),),
                order=1, modes=("rev",), eps=1e-7, rtol=1e-5)


def test_motion_similarity_matches_numpy():
  rng = np.random.default_rng(9)
  desc = rng.normal(size=(2, 3, 5, 7))
  desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
  sim = np.asarray(jax.jit(losses.motion_similarity)(jnp.asarray(desc, jnp.float32)))
  expected = np.zeros((2, 5, 5))
  for b in range(2):
    for n in range(5):
      for m in range(5):
        expected[b, n, m] = np.mean([desc[b, t, n] @ desc[b, t, m] for t in range(3)])
  np.testing.assert_allclose(sim, expected, atol=1e-6)
  np.testing.assert_allclose(np.diagonal(sim, axis1=-2, axis2=-1), 1.0, atol=1e-6)
  with jax.enable_x64(True):
    check_grads(losses.motion_similarity, (jnp.asarray(desc),), order=1, modes=("rev",), eps=1e-6)


# ---------------------------------------------------------------------------------------------------- pair mining


def _grid(n: int) -> np.ndarray:
  g = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n), indexing="ij"), -1).reshape(-1, 2)
  return np.concatenate([g, np.zeros((len(g), 1))], -1)


def _static_and_translating(n: int = 16, num_frames: int = 5) -> tuple[np.ndarray, np.ndarray]:
  canon = _grid(n)
  right = canon[:, 0] > 0
  traj = np.repeat(canon[None], num_frames, 0)
  traj[:, right, 1] += 0.02 * np.arange(num_frames)[:, None]
  return traj, right


def _expected_mean_and_se(dist_AxN, candidates_AxN, power, samples_per_anchor):
  """Mean over anchors of E_q[d] for q ~ d^power on the candidates, and the standard error of a sampled mean."""
  d = np.maximum(dist_AxN, losses.MIN_PAIR_DISTANCE)
  q = np.where(candidates_AxN, d**power, 0.0)
  q /= q.sum(-1, keepdims=True)
  mean = (q * d).sum(-1)
  var = (q * d**2).sum(-1) - mean**2
  return mean.mean(), np.sqrt(var.sum() / samples_per_anchor) / len(mean)


def test_mining_samples_from_the_paper_distributions():
  traj, right = _static_and_translating()
  num_points = len(right)
  pairs = _mine(jax.random.key(0), jnp.asarray(traj, jnp.float32), num_points, 64)
  anchors, positives = np.asarray(pairs.anchor_A), np.asarray(pairs.positive_A)
  negatives, negatives_b = np.asarray(pairs.negatives_AxM), np.asarray(pairs.negatives_b_AxM)
  assert negatives.shape == (num_points, 64) and negatives_b.shape == (num_points, 64)
  assert sorted(anchors.tolist()) == list(range(num_points))  # A = N: every point once
  assert np.all(np.asarray(pairs.valid_A))
  assert np.all(right[positives] == right[anchors]) and np.all(positives != anchors)
  assert np.all(right[negatives] != right[anchors][:, None])
  assert np.all(right[negatives_b] != right[positives][:, None])

  canon = traj[0]
  dist = np.linalg.norm(canon[:, None] - canon[None], axis=-1)
  same = right[:, None] == right[None, :]
  d_pos = dist[anchors, positives]
  d_hard = np.take_along_axis(dist[anchors], negatives[:, :32], axis=-1)
  d_easy = np.take_along_axis(dist[anchors], negatives[:, 32:], axis=-1)
  not_self = ~np.eye(num_points, dtype=bool)[anchors]
  for sampled, candidates, power, per_anchor in [
      (d_pos, same[anchors] & not_self, -1.0, 1),
      (d_hard, ~same[anchors], -1.0, 32),
      (d_easy, ~same[anchors], 1.0, 32),
  ]:
    mean, se = _expected_mean_and_se(dist[anchors], candidates, power, per_anchor)
    assert abs(sampled.mean() - mean) < 4 * se, (sampled.mean(), mean, se)
  # Hard negatives sit across the boundary near the anchor, easy ones far away on the other part.
  near_boundary = np.abs(canon[anchors, 0]) < 0.1
  assert np.abs(canon[negatives[near_boundary, :32], 0]).mean() < 0.85 * np.abs(
      canon[negatives[near_boundary, 32:], 0]).mean()
  assert d_hard.mean() < 0.9 * d_easy.mean()


def test_mining_with_a_rotating_part_respects_the_thresholds():
  canon = _grid(12)
  right = canon[:, 0] > 0
  traj = np.repeat(canon[None], 6, 0)
  traj[:, ~right, 1] += 0.03 * np.arange(6)[:, None]
  center = np.array([0.25, 0.0, 0.0])
  rotvec = 0.1 * np.arange(6)[:, None] * np.array([0.0, 0.0, 1.0])
  traj[:, right] = np.stack([Rotation.from_rotvec(v).apply(canon[right] - center) + center for v in rotvec])
  pairs = _mine(jax.random.key(1, impl="rbg"), jnp.asarray(traj, jnp.float32), 64, 16)
  sim = losses.motion_similarity(jnp.asarray(_numpy_descriptor(traj, losses.DEFAULT_STATIC_THRESHOLD)))
  sim = np.asarray(sim)
  a, b, valid = np.asarray(pairs.anchor_A), np.asarray(pairs.positive_A), np.asarray(pairs.valid_A)
  negatives, negatives_b = np.asarray(pairs.negatives_AxM), np.asarray(pairs.negatives_b_AxM)
  has_pos = np.any((sim[a] > 0.9) & ~np.eye(len(canon), dtype=bool)[a], -1)
  np.testing.assert_array_equal(valid, has_pos & np.any(sim[a] < 0.5, -1) & np.any(sim[b] < 0.5, -1))
  assert valid.sum() > 32
  assert np.all(sim[a, b][valid] > 0.9) and np.all(right[a][valid] == right[b][valid])
  assert np.all(np.take_along_axis(sim[a], negatives, -1)[valid] < 0.5)
  assert np.all(np.take_along_axis(sim[b], negatives_b, -1)[valid] < 0.5)


def test_mining_marks_anchors_without_negatives_invalid():
  traj = np.repeat(_grid(5)[None], 4, 0)
  traj[..., 2] += 0.05 * np.arange(4)[:, None]  # everything moves the same way: no negatives anywhere
  pairs = _mine(jax.random.key(2, impl="rbg"), jnp.asarray(traj, jnp.float32), 8, 4)
  assert not np.any(np.asarray(pairs.valid_A))
  weights = jax.nn.softmax(jnp.asarray(np.random.default_rng(10).normal(size=(25, 3)), jnp.float32))
  assert float(_contrastive(weights, pairs)) == 0.0


# ----------------------------------------------------------------------------------------------- contrastive loss


def test_bhattacharyya_closed_forms_and_gradients():
  rng = np.random.default_rng(11)
  wa, wb = rng.dirichlet(np.ones(4), size=5), rng.dirichlet(np.ones(4), size=5)
  bc = jax.jit(losses.bhattacharyya)
  np.testing.assert_allclose(bc(jnp.asarray(wa, jnp.float32), jnp.asarray(wb, jnp.float32)),
                             np.sum(np.sqrt(wa * wb), -1), rtol=1e-5)
  np.testing.assert_allclose(bc(jnp.asarray(wa, jnp.float32), jnp.asarray(wa, jnp.float32)), 1.0, rtol=1e-5)
  assert float(bc(jnp.eye(3)[0], jnp.eye(3)[1])) == 0.0
  with jax.enable_x64(True):
    check_grads(bc, (jnp.asarray(wa), jnp.asarray(wb)), order=1, modes=("rev",), eps=1e-8)
  grads = jax.jit(jax.grad(losses.bhattacharyya, argnums=(0, 1)))(jnp.eye(3)[0], jnp.eye(3)[1])
  assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def _numpy_info_nce(weights, a, b, neg_a, neg_b, valid, tau):
  def s(u, v):
    return np.sum(np.sqrt(weights[u] * weights[v]))

  total = []
  for i in np.flatnonzero(valid):
    terms = []
    for anchor, negs in ((a[i], neg_a[i]), (b[i], neg_b[i])):
      pos = np.exp(s(a[i], b[i]) / tau)
      terms.append(-np.log(pos / (pos + sum(np.exp(s(anchor, c) / tau) for c in negs))))
    total.append(0.5 * sum(terms))
  return np.mean(total)


def test_contrastive_loss_matches_numpy_and_gradients():
  rng = np.random.default_rng(12)
  weights = rng.dirichlet(np.ones(4), size=10)
  pairs = losses.ContrastivePairs(
      anchor_A=jnp.asarray([0, 3, 5], jnp.int32), positive_A=jnp.asarray([1, 4, 6], jnp.int32),
      negatives_AxM=jnp.asarray([[7, 8], [9, 2], [0, 1]], jnp.int32),
      negatives_b_AxM=jnp.asarray([[2, 9], [8, 7], [3, 3]], jnp.int32),
      valid_A=jnp.asarray([True, True, False]))
  np_args = [np.asarray(x) for x in pairs]
  for tau in (1.0, 0.3):
    got = _contrastive(jnp.asarray(weights, jnp.float32), pairs, tau)
    np.testing.assert_allclose(got, _numpy_info_nce(weights, *np_args, tau), rtol=1e-5)
  with jax.enable_x64(True):
    check_grads(jax.jit(lambda w: losses.contrastive_loss(w, pairs)), (jnp.asarray(weights),), order=1,
                modes=("rev",), eps=1e-7)


def test_matching_weights_give_lower_contrastive_loss():
  traj, right = _static_and_translating(n=10)
  pairs = _mine(jax.random.key(3, impl="rbg"), jnp.asarray(traj, jnp.float32), 64, 8)
  one_hot = np.eye(4)[np.where(right, 1, 2)] * 0.97 + 0.01  # each part on its own component
  swapped = np.eye(4)[np.where(np.arange(len(right)) % 2 == 0, 1, 2)] * 0.97 + 0.01  # split across parts
  uniform = np.full((len(right), 4), 0.25)
  loss = {name: float(_contrastive(jnp.asarray(w, jnp.float32), pairs))
          for name, w in (("matching", one_hot), ("mismatched", swapped), ("uniform", uniform))}
  assert loss["matching"] < loss["uniform"] - 0.3
  assert loss["matching"] < loss["mismatched"] - 0.3


def test_mining_and_loss_vmap_over_a_batch():
  traj, right = _static_and_translating(n=6)
  flipped = traj[:, ::-1]  # the second example lists its points in reverse order
  batch = jnp.asarray(np.stack([traj, flipped]), jnp.float32)
  keys = jax.random.split(jax.random.key(4, impl="rbg"), 2)
  weights = jax.nn.softmax(jnp.asarray(np.random.default_rng(13).normal(size=(2, 36, 3)), jnp.float32))

  def one(key, traj_TxNx3, weights_NxK):
    pairs = losses.mine_contrastive_pairs(key, traj_TxNx3, 16, 4)
    return pairs, losses.contrastive_loss(weights_NxK, pairs)

  batched_pairs, batched_loss = jax.jit(jax.vmap(one))(keys, batch, weights)
  for i, part in enumerate((right, right[::-1])):
    pairs = losses.ContrastivePairs(*(x[i] for x in batched_pairs))
    a, b = np.asarray(pairs.anchor_A), np.asarray(pairs.positive_A)
    assert np.all(np.asarray(pairs.valid_A)) and np.all(part[a] == part[b])
    assert np.all(part[np.asarray(pairs.negatives_AxM)] != part[a][:, None])
    np.testing.assert_allclose(batched_loss[i], _contrastive(weights[i], pairs, 1.0), rtol=1e-6)
