"""Training losses of the paper (sec. 3.3 and appendix D).

* `trajectory_loss`: focal-weighted L1 between predicted and ground-truth point trajectories (L_rec).
* `skinning_entropy`: per-vertex entropy of the non-root skinning weights (L_ent).
* `motion_descriptor`, `motion_similarity`, `mine_contrastive_pairs`: the appendix-D trajectory descriptor and the
  motion-based mining of positives and negatives from ground-truth trajectories.
* `bhattacharyya`, `contrastive_loss`: symmetric InfoNCE on the Bhattacharyya coefficient of skinning weights
  (L_con).

Trajectories are expected in the unit-box normalization of the first frame (longest side 1), which is what the
static threshold below is measured in.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# A point whose mean displacement per frame is below 1/1000 of the object's size counts as static. With the
# unit-box normalization this is 1e-3; over a 16-frame window such a point moves at most ~1.5% of the object.
DEFAULT_STATIC_THRESHOLD = 1e-3

# Canonical distances are clamped here before 1/d or log d, so coincident points do not give infinite weight.
MIN_PAIR_DISTANCE = 1e-4


def _norm(x: jax.Array, keepdims: bool = True) -> jax.Array:
  """Euclidean norm over the last axis whose gradient is zero (not NaN) at x == 0."""
  sq = jnp.sum(jnp.square(x), axis=-1, keepdims=keepdims)
  positive = sq > 0
  return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def trajectory_loss(pred: jax.Array, target: jax.Array, eps: float = 1e-6) -> jax.Array:
  """Focal-weighted L1 trajectory loss, the paper's L_rec.

  L = 1/(T N) sum_{t,n} omega_{t,n} |pred - target|_1, with
  omega_{t,n} = |pred - target|_2 / (mean_m |pred_{t,m} - target_{t,m}|_2 + eps), normalized per frame.

  The weights omega are held constant in the gradient (stop-gradient). They are a reweighting that says which
  points matter; differentiating through them would turn the loss into a different, higher-power objective
  (roughly |e|_2 |e|_1 / mean|e|_2, quadratic in the error and coupled across all points of a frame through the
  mean) whose gradient can be unstable when the mean error is small.

  Args:
    pred: ...xTxNx3 predicted positions.
    target: ...xTxNx3 ground truth.
    eps: keeps the per-frame normalization finite when the error vanishes.

  Returns:
    The loss, shape ... (mean over T and N).
  """
  diff = pred - target
  l1 = jnp.sum(jnp.abs(diff), axis=-1)
  err = _norm(jax.lax.stop_gradient(diff), keepdims=False)
  omega = err / (jnp.mean(err, axis=-1, keepdims=True) + eps)
  return jnp.mean(omega * l1, axis=(-2, -1))


def skinning_entropy(weights: jax.Array, eps: float = 1e-8) -> jax.Array:
  """Mean per-point entropy -1/N sum_n sum_k w_nk log(w_nk + eps) of weights ...xNxK -> ...."""
  return -jnp.mean(jnp.sum(weights * jnp.log(weights + eps), axis=-1), axis=-1)


def motion_descriptor(traj: jax.Array, static_threshold: float, eps: float = 1e-8, *,
                      axis_eps: float = 1e-3) -> jax.Array:
  """Appendix-D trajectory descriptor m_{t,n} of every interior frame: ...xTxNx3 -> ...x(T-2)xNx7.

  From the triplet (x_{t-1}, x_t, x_{t+1}): u- and u+ are the unit incoming and outgoing displacements,
  r = u- x u+ / (|u- x u+| + axis_eps) the turning axis (for a point rotating about an axis at constant speed, the
  rotation axis, right-handed), h = (u- + u+) / |u- + u+| the travel direction, and b = [s < static_threshold] a
  static flag with s the mean of the two displacement lengths. m = [(1-b) r, (1-b) h, b], divided by its norm
  (a moving point that reverses exactly has m = 0, and similarity 0 to everything).

  `axis_eps` is the epsilon of r. It is larger than `eps` on purpose: for a straight (translating) trajectory
  u- x u+ is rounding noise, ~1e-7 to 1e-5 in float32 (it is not exactly 0 even for bitwise-equal displacements,
  as compiled code fuses multiply-adds); with a tiny epsilon r would be a unit vector of random direction and
  would split one translating part into dissimilar points. With 1e-3, turning rates below ~1e-3 rad per
  frame give a short r, while ordinary rotations (a degree per frame and more) keep |r| > 0.9.

  Args:
    traj: ...xTxNx3 ground-truth trajectories (unit-box scale), T >= 3.
    static_threshold: delta, in the units of `traj` per frame; DEFAULT_STATIC_THRESHOLD is 1e-3.
    eps: epsilon of the normalizations of u-, u+, h and m.
    axis_eps: epsilon of the normalization of r (see above).

  Returns:
    ...x(T-2)xNx7 unit (or zero) descriptors.
  """
  d_minus = traj[..., 1:-1, :, :] - traj[..., :-2, :, :]
  d_plus = traj[..., 2:, :, :] - traj[..., 1:-1, :, :]
  n_minus, n_plus = _norm(d_minus), _norm(d_plus)
  u_minus = d_minus / (n_minus + eps)
  u_plus = d_plus / (n_plus + eps)
  turn = jnp.cross(u_minus, u_plus)
  axis = turn / (_norm(turn) + axis_eps)
  travel = u_minus + u_plus
  heading = travel / (_norm(travel) + eps)
  static = (0.5 * (n_minus + n_plus) < static_threshold).astype(traj.dtype)
  desc = jnp.concatenate([(1.0 - static) * axis, (1.0 - static) * heading, static], axis=-1)
  return desc / (_norm(desc) + eps)


def motion_similarity(desc: jax.Array) -> jax.Array:
  """s_mot[n, m] = mean_t <m_{t,n}, m_{t,m}>: descriptors ...xSxNx7 -> ...xNxN.

  Memory is N^2 per example: fine for the few thousand points that mining works on (4096^2 float32 is 64 MiB);
  `mine_contrastive_pairs` only forms the rows it needs.
  """
  return jnp.einsum("...snc,...smc->...nm", desc, desc) / desc.shape[-3]


class ContrastivePairs(NamedTuple):
  """Indices (into the N mined points) of anchors, their positives and negatives; a pytree."""
  anchor_A: jax.Array         # int32 (A,)
  positive_A: jax.Array       # int32 (A,), in P(anchor)
  negatives_AxM: jax.Array    # int32 (A, M), in N(anchor): hard ones first, then easy ones
  negatives_b_AxM: jax.Array  # int32 (A, M), in N(positive), same layout
  valid_A: jax.Array          # bool (A,): the anchor has a positive and both it and the positive have negatives


def _rows(desc_SxNx7: jax.Array, canon_Nx3: jax.Array, idx_A: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Motion similarity and canonical distance of points idx to all points: (AxN, AxN)."""
  sim_AxN = jnp.einsum("sac,snc->an", desc_SxNx7[:, idx_A], desc_SxNx7) / desc_SxNx7.shape[0]
  dist_AxN = _norm(canon_Nx3[idx_A][:, None, :] - canon_Nx3[None, :, :], keepdims=False)
  return sim_AxN, dist_AxN


def _negative_logits(sim_AxN: jax.Array, dist_AxN: jax.Array, not_self_AxN: jax.Array,
                     theta_neg: float) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Log-probabilities of hard (q ~ 1/d) and easy (q ~ d) negatives on {m : s_mot < theta_neg}, and any()."""
  candidates = (sim_AxN < theta_neg) & not_self_AxN
  log_dist = jnp.log(jnp.maximum(dist_AxN, MIN_PAIR_DISTANCE))
  return (jnp.where(candidates, -log_dist, -jnp.inf), jnp.where(candidates, log_dist, -jnp.inf),
          jnp.any(candidates, axis=-1))


def mine_contrastive_pairs(key: jax.Array, traj: jax.Array, num_anchors: int, num_negatives: int,
                           theta_pos: float = 0.9, theta_neg: float = 0.5, hard_fraction: float = 0.5,
                           static_threshold: float = DEFAULT_STATIC_THRESHOLD) -> ContrastivePairs:
  """Motion-based pair mining of appendix D, for one example (vmap over keys and trajectories for a batch).

  Anchors are drawn uniformly (without replacement when num_anchors <= N). For an anchor a:
  P(a) = {m != a : s_mot[a, m] > theta_pos}, N(a) = {m != a : s_mot[a, m] < theta_neg}; one positive is drawn with
  q+ ~ 1/d, round(hard_fraction * M) hard negatives with q_hard ~ 1/d and the rest easy negatives with q_easy ~ d,
  d the canonical (frame-0) distance clamped at MIN_PAIR_DISTANCE. The positive b gets its own negatives from N(b)
  the same way, for the symmetric loss. Sampling is jax.random.categorical on masked log-probabilities, with
  replacement, so all shapes are fixed; anchors without a positive or without negatives are marked invalid (their
  indices are arbitrary but in range).

  Only the similarity rows of anchors and positives are formed (O(A N), not N^2), but jax.random.categorical draws
  one Gumbel number per candidate and sample, 4 x max(hard, easy) x A x N in all (about 2M for N = 512, A = 128,
  M = 16). The points mined on are therefore meant to be a subset of at most a few thousand surface points (the
  sampled training points, or a random subset of them), not the full mesh.

  Args:
    key: PRNG key.
    traj: TxNx3 ground-truth trajectories of the points, unit-box scale.
    num_anchors: A.
    num_negatives: M per anchor (and per positive).
    theta_pos, theta_neg: motion-similarity thresholds of positives and negatives.
    hard_fraction: share of the negatives drawn near the anchor.
    static_threshold: delta of the static flag, see `motion_descriptor`.

  Returns:
    ContrastivePairs with indices into the N points.
  """
  num_points = traj.shape[-2]
  desc_SxNx7 = motion_descriptor(traj, static_threshold)
  canon_Nx3 = traj[0]
  num_hard = int(round(hard_fraction * num_negatives))
  num_easy = num_negatives - num_hard
  key_anchor, key_pos, key_neg = jax.random.split(key, 3)
  anchors = jax.random.choice(key_anchor, num_points, (num_anchors,), replace=num_anchors > num_points)
  anchors = anchors.astype(jnp.int32)
  point_ids = jnp.arange(num_points, dtype=jnp.int32)[None, :]

  sim_a, dist_a = _rows(desc_SxNx7, canon_Nx3, anchors)
  not_self_a = point_ids != anchors[:, None]
  pos_candidates = (sim_a > theta_pos) & not_self_a
  pos_logits = jnp.where(pos_candidates, -jnp.log(jnp.maximum(dist_a, MIN_PAIR_DISTANCE)), -jnp.inf)
  positives = jax.random.categorical(key_pos, pos_logits, axis=-1).astype(jnp.int32)
  hard_a, easy_a, has_neg_a = _negative_logits(sim_a, dist_a, not_self_a, theta_neg)

  sim_b, dist_b = _rows(desc_SxNx7, canon_Nx3, positives)
  hard_b, easy_b, has_neg_b = _negative_logits(sim_b, dist_b, point_ids != positives[:, None], theta_neg)
  # One draw for all four negative sets (each random op compiles to its own generator).
  draws = jax.random.categorical(key_neg, jnp.stack([hard_a, easy_a, hard_b, easy_b]), axis=-1,
                                 shape=(max(num_hard, num_easy), 4, num_anchors)).astype(jnp.int32)
  neg_a = jnp.concatenate([draws[:num_hard, 0], draws[:num_easy, 1]], axis=0).T
  neg_b = jnp.concatenate([draws[:num_hard, 2], draws[:num_easy, 3]], axis=0).T
  valid = jnp.any(pos_candidates, axis=-1) & has_neg_a & has_neg_b
  return ContrastivePairs(anchors, positives, neg_a, neg_b, valid)


def bhattacharyya(weights_a: jax.Array, weights_b: jax.Array, eps: float = 1e-12) -> jax.Array:
  """Bhattacharyya coefficient sum_k sqrt(w_a,k w_b,k) over the last axis: ...xK, ...xK -> ....

  sqrt has an infinite slope at 0, and softmax weights do underflow to 0; below a product of `eps` the square
  root is continued linearly (p / sqrt(eps)), which changes the value by at most sqrt(eps) per component and keeps
  gradients finite.
  """
  prod = weights_a * weights_b
  above = prod > eps
  root = jnp.where(above, jnp.sqrt(jnp.where(above, prod, 1.0)), prod / jnp.sqrt(eps))
  return jnp.sum(root, axis=-1)


def contrastive_loss(weights: jax.Array, pairs: ContrastivePairs, tau: float = 1.0) -> jax.Array:
  """Symmetric InfoNCE on Bhattacharyya similarities of skinning weights, the paper's L_con.

  For each valid anchor a with positive b: 0.5 * [-log softmax_0(s_ab, s_ac for c in N_s(a)) - log softmax_0(s_ba,
  s_bc for c in N_s(b))], all divided by tau; averaged over valid anchors (0 if there are none).

  Args:
    weights: NxK predicted non-root skinning weights of the mined points.
    pairs: indices from `mine_contrastive_pairs`.
    tau: temperature.

  Returns:
    Scalar loss.
  """
  w_anchor = weights[pairs.anchor_A]
  w_pos = weights[pairs.positive_A]
  s_ab = bhattacharyya(w_anchor, w_pos)
  s_an = bhattacharyya(w_anchor[:, None, :], weights[pairs.negatives_AxM])
  s_bn = bhattacharyya(w_pos[:, None, :], weights[pairs.negatives_b_AxM])

  def info_nce(pos_A: jax.Array, neg_AxM: jax.Array) -> jax.Array:
    logits = jnp.concatenate([pos_A[:, None], neg_AxM], axis=-1) / tau
    return jax.nn.logsumexp(logits, axis=-1) - pos_A / tau

  per_anchor = 0.5 * (info_nce(s_ab, s_an) + info_nce(s_ab, s_bn))
  valid = pairs.valid_A.astype(per_anchor.dtype)
  return jnp.sum(per_anchor * valid) / jnp.maximum(jnp.sum(valid), 1.0)
