"""Gradient ICP of the ActionBench protocol: a similarity (rotation, translation, per-axis scale) from many starts.

The protocol aligns the *prediction* to the ground truth: the source cloud (the prediction) is moved by

    x' = R @ (s * x) + t        (s: per-axis scale, applied in the source's own axes, then rotation, then translation)

and the target (the ground truth) stays where it is, so every chamfer distance is measured in ground-truth units.
It starts from the 24 axis-aligned rotations (the rotation group of the cube: signed permutation matrices with
det +1) with t = 0 and s = 1, runs Adam (lr 0.01) for 200 iterations on every start at once, and keeps the start
and iteration whose loss was lowest. The rotation of a start is R = rotation_6d_to_matrix(r6) @ R0 with r6
initialized to the identity, i.e. the learned rotation is applied after the axis-aligned one, as in the protocol.

The loss is the squared-L2 chamfer distance of the protocol: mean squared nearest-neighbour distance from each
transformed source point to the target plus the same from each target point to the transformed source.

What we do beyond the protocol, and why:
  * Nearest neighbours are brute force over the full distance matrix. A small matrix is one block kept for the
    backward pass; a large one is computed in chunks of source rows (a scan) and recomputed in the backward pass,
    so 10,000 x 10,000 points and 24 starts never hold more than a chunk of the matrix in memory. The protocol's
    10,000-point subsets need ~1e13 distance evaluations per 16-frame sequence: seconds on an accelerator, but far
    too many for a few CPU cores, where callers pick smaller subsets (`num_points`; see `metrics.Protocol`).
  * The squared distances use |x|^2 + |y|^2 - 2 x.y (one small matmul per chunk) after centering both clouds on the
    target's centroid, and the gradient of each minimum is routed to its arg-min entry through a custom VJP (a mask
    of the minima, so the backward pass is again a matmul). Duplicate points are merged into weights first
    (`unique_points`), so the loss is unchanged and no exact tie is left: this is the exact gradient of the
    chamfer loss everywhere but on a set of measure zero (distinct points at exactly equal distances).
  * The loss and the parameters recorded as "best" belong to the same iterate: the loss of iteration i is
    evaluated at the parameters before the i-th Adam update and those parameters are kept.
  * Starts are independent problems: the gradient of the summed loss gives each start its own gradient (the
    protocol back-propagates the mean over starts, 1/24 of it, which Adam's normalization cancels up to its
    epsilon). They run in groups of `start_batch` (on CPU small enough to keep the distance chunks in cache,
    all at once on accelerators).
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from blarm_jax.errors import UserError
from blarm_jax.ops.rotations import rotation_6d_to_matrix

# A padded source row gets this squared norm: far from every target point, yet finite so 0 * pad stays 0.
_PAD_SQ_NORM = 1e30


class Similarity(NamedTuple):
  """x' = rotation @ (scale * x) + translation; `loss` is the squared chamfer loss it reached (leading axes allowed)."""
  rotation: jax.Array  # ...x3x3
  translation: jax.Array  # ...x3
  scale: jax.Array  # ...x3, per source axis
  loss: jax.Array  # ...


def axis_aligned_rotations() -> np.ndarray:
  """The 24 rotations of the cube (signed permutation matrices with det +1), identity first: 24x3x3 float32."""
  mats = []
  for perm in itertools.permutations(range(3)):
    for signs in itertools.product((1.0, -1.0), repeat=3):
      mat = np.zeros((3, 3), np.float32)
      mat[np.arange(3), perm] = signs
      if np.linalg.det(mat) > 0:
        mats.append(mat)
  return np.stack(mats)


def apply_similarity(sim: Similarity, points_Nx3: jax.Array) -> jax.Array:
  """Moves points ...xNx3 by one similarity (x' = R @ (s * x) + t); numpy or jax input, jax output."""
  points_Nx3 = jnp.asarray(points_Nx3)
  lead = (1,) * (points_Nx3.ndim - 1)
  scaled = points_Nx3 * jnp.reshape(sim.scale, lead + (3,)).astype(points_Nx3.dtype)
  moved = jnp.einsum("ij,...j->...i", jnp.asarray(sim.rotation, points_Nx3.dtype), scaled)
  return moved + jnp.reshape(sim.translation, lead + (3,)).astype(points_Nx3.dtype)


@functools.lru_cache(maxsize=64)
def _subset_indices(num_total: int, num_points: int | None, seed: int) -> np.ndarray:
  if num_points is None or num_points <= 0 or num_total <= num_points:
    indices = np.arange(num_total)
  else:
    indices = np.random.RandomState(seed).permutation(num_total)[:num_points]
  indices.flags.writeable = False
  return indices


def subset_indices(num_total: int, num_points: int | None, seed: int) -> np.ndarray:
  """The protocol's subset: the first `num_points` of a seeded permutation (all points if there are not more).

  Read-only and cached: scoring asks for the same permutation once per frame.
  """
  return _subset_indices(int(num_total), None if num_points is None else int(num_points), int(seed))


# ---------------------------------------------------------------------------------------------------------------
# Squared chamfer distance with a brute-force nearest-neighbour search.
#
# Points are "augmented" rows whose dot products are squared distances. Each side carries weights (the terms of
# its mean); a row whose point must not take part (padding, a removed duplicate) is a "far" row: its distance to
# every real point of the other side is ~1e30, so it never is a nearest neighbour, and its weight is 0.


def _augment_source(source_Nx3: jax.Array, valid_N: jax.Array | None = None) -> jax.Array:
  """Rows [x, 1, |x|^2] (far rows [0, 0, 0, 0, 1e30] where not valid); their dot product with
  `_augment_target` rows [-2y, |y|^2, 1] is |x - y|^2."""
  rows_Nx5 = jnp.concatenate(
      [source_Nx3, jnp.ones_like(source_Nx3[:, :1]), jnp.sum(jnp.square(source_Nx3), -1, keepdims=True)], -1)
  return rows_Nx5 if valid_N is None else jnp.where(valid_N[:, None], rows_Nx5, _far_rows(rows_Nx5, 4))


def _augment_target(target_Mx3: jax.Array, valid_M: jax.Array | None = None) -> jax.Array:
  """Rows [-2y, |y|^2, 1] (far rows [0, 0, 0, 1e30, 0] where not valid); see `_augment_source`."""
  rows_Mx5 = jnp.concatenate(
      [-2.0 * target_Mx3, jnp.sum(jnp.square(target_Mx3), -1, keepdims=True), jnp.ones_like(target_Mx3[:, :1])], -1)
  return rows_Mx5 if valid_M is None else jnp.where(valid_M[:, None], rows_Mx5, _far_rows(rows_Mx5, 3))


def _far_rows(like_Nx5: jax.Array, column: int) -> jax.Array:
  return jnp.zeros_like(like_Nx5).at[:, column].set(_PAD_SQ_NORM)


def _weighted_loss(row_min_N, col_min_M, src_w_N, tgt_w_M) -> jax.Array:
  # Rounding in the expanded form can dip a hair below 0 for coincident points.
  return jnp.sum(src_w_N * jnp.maximum(row_min_N, 0.0)) + jnp.sum(tgt_w_M * jnp.maximum(col_min_M, 0.0))


def _dist_weights(dist_CxM, row_min_C, col_min_M, src_w_C, tgt_w_M, g) -> jax.Array:
  """d loss / d dist: each minimum passes its term's weight to the entry attaining it."""
  return (jnp.where(dist_CxM == row_min_C[:, None], g * src_w_C[:, None], 0.0)
          + jnp.where(dist_CxM == col_min_M[None, :], g * tgt_w_M[None, :], 0.0))


def _chamfer_sq_aug(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, chunk: int) -> jax.Array:
  """Weighted squared chamfer of augmented rows: one block (its distance matrix kept for the backward pass) when
  it fits the chunk, else chunks of source rows, recomputed in the backward pass."""
  if chunk >= src_Nx5.shape[0]:
    return _chamfer_sq_block(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M)
  return _chamfer_sq_chunked(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, chunk)


@jax.custom_vjp
def _chamfer_sq_block(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M):
  return _chamfer_sq_block_fwd(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M)[0]


def _chamfer_sq_block_fwd(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M):
  dist_NxM = src_Nx5 @ tgt_Mx5.T
  row_min_N, col_min_M = jnp.min(dist_NxM, axis=1), jnp.min(dist_NxM, axis=0)
  loss = _weighted_loss(row_min_N, col_min_M, src_w_N, tgt_w_M)
  return loss, (src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, dist_NxM, row_min_N, col_min_M)


def _chamfer_sq_block_bwd(residuals, g):
  src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, dist_NxM, row_min_N, col_min_M = residuals
  weight_NxM = _dist_weights(dist_NxM, row_min_N, col_min_M, src_w_N, tgt_w_M, g)
  return weight_NxM @ tgt_Mx5, weight_NxM.T @ src_Nx5, jnp.zeros_like(src_w_N), jnp.zeros_like(tgt_w_M)


_chamfer_sq_block.defvjp(_chamfer_sq_block_fwd, _chamfer_sq_block_bwd)


def _chunked(src_Nx5, src_w_N, chunk: int):
  """Source rows (far rows of weight 0 appended) as (chunks x C x 5, chunks x C)."""
  n = src_Nx5.shape[0]
  num_chunks = -(-n // chunk)
  pad = num_chunks * chunk - n
  rows = jnp.concatenate([src_Nx5, _far_rows(jnp.zeros((pad, 5), src_Nx5.dtype), 4)], 0)
  weights = jnp.concatenate([src_w_N, jnp.zeros((pad,), src_w_N.dtype)], 0)
  return rows.reshape(num_chunks, chunk, 5), weights.reshape(num_chunks, chunk)


def _nn_min_sq(src_Nx5, tgt_Mx5, chunk: int):
  """Squared NN distances of rows (chunks x C) and columns (M,), one chunk of the distance matrix at a time."""
  chunks_KxCx5, _ = _chunked(src_Nx5, jnp.zeros(src_Nx5.shape[:1], src_Nx5.dtype), chunk)

  def body(col_min_M, src_Cx5):
    dist_CxM = src_Cx5 @ tgt_Mx5.T
    return jnp.minimum(col_min_M, jnp.min(dist_CxM, axis=0)), jnp.min(dist_CxM, axis=1)

  init = jnp.full(tgt_Mx5.shape[:1], jnp.inf, src_Nx5.dtype)
  col_min_M, row_min_KxC = jax.lax.scan(body, init, chunks_KxCx5)
  return row_min_KxC, col_min_M


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _chamfer_sq_chunked(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, chunk: int):
  return _chamfer_sq_chunked_fwd(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, chunk)[0]


def _chamfer_sq_chunked_fwd(src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, chunk):
  row_min_KxC, col_min_M = _nn_min_sq(src_Nx5, tgt_Mx5, chunk)
  _, weights_KxC = _chunked(src_Nx5, src_w_N, chunk)
  loss = _weighted_loss(row_min_KxC, col_min_M, weights_KxC, tgt_w_M)
  return loss, (src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, row_min_KxC, col_min_M)


def _chamfer_sq_chunked_bwd(chunk, residuals, g):
  src_Nx5, tgt_Mx5, src_w_N, tgt_w_M, row_min_KxC, col_min_M = residuals
  chunks_KxCx5, weights_KxC = _chunked(src_Nx5, src_w_N, chunk)

  def body(grad_tgt_Mx5, inputs):
    src_Cx5, src_w_C, row_min_C = inputs
    weight_CxM = _dist_weights(src_Cx5 @ tgt_Mx5.T, row_min_C, col_min_M, src_w_C, tgt_w_M, g)
    return grad_tgt_Mx5 + weight_CxM.T @ src_Cx5, weight_CxM @ tgt_Mx5

  grad_tgt_Mx5, grad_src_KxCx5 = jax.lax.scan(
      body, jnp.zeros_like(tgt_Mx5), (chunks_KxCx5, weights_KxC, row_min_KxC))
  grad_src_Nx5 = grad_src_KxCx5.reshape(-1, 5)[:src_Nx5.shape[0]]
  return grad_src_Nx5, grad_tgt_Mx5, jnp.zeros_like(src_w_N), jnp.zeros_like(tgt_w_M)


_chamfer_sq_chunked.defvjp(_chamfer_sq_chunked_fwd, _chamfer_sq_chunked_bwd)


def default_chunk(num_source: int, num_target: int, backend: str | None = None) -> int:
  """Source rows per distance chunk: ~2^19 entries (a CPU cache) or ~2^24 on accelerators."""
  backend = backend or jax.default_backend()
  budget = 2 ** 19 if backend == "cpu" else 2 ** 24
  return int(max(8, min(num_source, budget // max(num_target, 1))))


def default_start_batch(chunk: int, num_target: int, num_starts: int = 24, backend: str | None = None) -> int:
  """Starts evaluated together: on CPU as many as keep ~2^21 distance entries in flight (small clouds run all 24
  at once, 10,000-point ones one by one); all of them on accelerators."""
  backend = backend or jax.default_backend()
  if backend != "cpu":
    return num_starts
  return int(max(1, min(num_starts, 2 ** 21 // max(chunk * num_target, 1))))


def squared_chamfer(source_Nx3, target_Mx3, *, source_weights_N=None, target_weights_M=None,
                    chunk: int | None = None) -> jax.Array:
  """Squared-L2 chamfer: sum_i a_i min_j |x_i - y_j|^2 + sum_j b_j min_i |x_i - y_j|^2, differentiable in both.

  The weights default to 1/N and 1/M (the protocol's two means). The gradient of each minimum goes to the entry
  attaining it; at an exact tie (duplicate points) each tied entry gets all of it, so deduplicate first with
  `unique_points` (as `icp_align` does), which turns duplicates into weights.
  """
  source_Nx3, target_Mx3 = jnp.asarray(source_Nx3), jnp.asarray(target_Mx3)
  n, m = source_Nx3.shape[0], target_Mx3.shape[0]
  src_w_N = jnp.full((n,), 1.0 / n, source_Nx3.dtype) if source_weights_N is None else jnp.asarray(source_weights_N)
  tgt_w_M = jnp.full((m,), 1.0 / m, target_Mx3.dtype) if target_weights_M is None else jnp.asarray(target_weights_M)
  chunk = chunk or default_chunk(n, m)
  # Centering on the target keeps |x|^2 small next to the NN distances, so the expanded form loses little.
  center_3 = jax.lax.stop_gradient(jnp.mean(target_Mx3, axis=0))
  return _chamfer_sq_aug(_augment_source(source_Nx3 - center_3[None, :]),
                         _augment_target(target_Mx3 - center_3[None, :]), src_w_N, tgt_w_M, chunk)


def unique_points(points_Nx3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Duplicates merged into weights, shapes kept: (points Nx3, weights N summing to 1, valid N).

  The distinct points come first; the remaining rows are invalid (weight 0). Each weight is the multiplicity over
  N, so a weighted chamfer of the distinct points equals the plain chamfer of the original cloud, and no exact
  tie between duplicates is left to split.
  """
  points_Nx3 = np.asarray(points_Nx3)
  distinct_Kx3, counts_K = np.unique(points_Nx3, axis=0, return_counts=True)
  n, k = len(points_Nx3), len(distinct_Kx3)
  padded_Nx3 = np.zeros_like(points_Nx3)
  padded_Nx3[:k] = distinct_Kx3
  weights_N = np.zeros(n, points_Nx3.dtype)
  weights_N[:k] = counts_K / n
  return padded_Nx3, weights_N, np.arange(n) < k


# ---------------------------------------------------------------------------------------------------------------
# The multi-start optimization.


class _Params(NamedTuple):
  r6: jax.Array  # Sx6
  translation: jax.Array  # Sx3
  scale: jax.Array  # Sx3


def _start_rotations(params: _Params, starts_Sx3x3: jax.Array) -> jax.Array:
  return rotation_6d_to_matrix(params.r6) @ starts_Sx3x3


@functools.partial(jax.jit, static_argnames=("num_iters", "chunk", "start_batch"))
def _icp(source, target, starts_Sx3x3, lr, *, num_iters: int, chunk: int, start_batch: int):
  """`source` and `target` are `unique_points` triples (points, weights, valid)."""
  (source_Nx3, src_w_N, src_valid_N), (target_Mx3, tgt_w_M, tgt_valid_M) = source, target
  num_starts = starts_Sx3x3.shape[0]
  dtype = source_Nx3.dtype
  # Distances are computed in coordinates centered on the target's centroid (they do not change); the parameters,
  # and so Adam's trajectory, live in the caller's coordinates, as in the protocol.
  center_3 = jnp.sum(target_Mx3 * tgt_w_M[:, None], axis=0)
  tgt_Mx5 = _augment_target(target_Mx3 - center_3[None, :], tgt_valid_M)

  def start_loss(rotation_3x3, translation_3, scale_3):
    moved_Nx3 = (source_Nx3 * scale_3[None, :]) @ rotation_3x3.T + translation_3[None, :]
    return _chamfer_sq_aug(_augment_source(moved_Nx3 - center_3[None, :], src_valid_N), tgt_Mx5, src_w_N, tgt_w_M,
                           chunk)

  def total_loss(params: _Params):
    rotations_Sx3x3 = _start_rotations(params, starts_Sx3x3)
    losses_S = jax.lax.map(lambda args: start_loss(*args), (rotations_Sx3x3, params.translation, params.scale),
                           batch_size=start_batch)
    return jnp.sum(losses_S), (losses_S, rotations_Sx3x3)

  optimizer = optax.adam(lr)
  params = _Params(
      r6=jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype), (num_starts, 1)),
      translation=jnp.zeros((num_starts, 3), dtype),
      scale=jnp.ones((num_starts, 3), dtype))
  best = Similarity(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype), jnp.ones(3, dtype), jnp.array(jnp.inf, dtype))

  def step(carry, _):
    params, opt_state, best = carry
    (_, (losses_S, rotations_Sx3x3)), grads = jax.value_and_grad(total_loss, has_aux=True)(params)
    i = jnp.argmin(losses_S)
    better = losses_S[i] < best.loss
    candidate = Similarity(rotations_Sx3x3[i], params.translation[i], params.scale[i], losses_S[i])
    best = jax.tree.map(lambda new, old: jnp.where(better, new, old), candidate, best)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state, best), losses_S

  (_, _, best), losses_TxS = jax.lax.scan(step, (params, optimizer.init(params), best), None, length=num_iters)
  return best, losses_TxS


def _cloud(points, name: str) -> np.ndarray:
  points = np.asarray(points, np.float32)
  if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
    raise UserError(f"expected a non-empty (N, 3) point cloud, got shape {points.shape}", name)
  if not np.isfinite(points).all():
    raise UserError("contains NaN or infinite coordinates", name)
  return points


def icp_align(source_Nx3, target_Mx3, *, num_iters: int = 200, lr: float = 0.01, num_points: int | None = None,
              seed: int = 44, chunk: int | None = None, start_batch: int | None = None,
              return_history: bool = False):
  """Fits the similarity that moves `source` (the prediction) onto `target` (the ground truth).

  Args:
    source_Nx3: points to move (the prediction).
    target_Mx3: points to reach (the ground truth).
    num_iters: Adam iterations per start (protocol: 200).
    lr: Adam learning rate (protocol: 0.01).
    num_points: if set, each cloud is first cut to this many points by the protocol's seeded permutation
      (`subset_indices`); callers that share one permutation across frames pass subsets and leave this None.
    seed: seed of that permutation.
    chunk: source rows per distance chunk (default: `default_chunk`).
    start_batch: starts evaluated together (default: `default_start_batch`).
    return_history: also return the loss of every start at every iteration (num_iters x 24).

  Returns:
    The best `Similarity` over all starts and iterations (and the loss history if asked).
  """
  source_Nx3 = _cloud(source_Nx3, "source")
  target_Mx3 = _cloud(target_Mx3, "target")
  source_Nx3 = source_Nx3[subset_indices(len(source_Nx3), num_points, seed)]
  target_Mx3 = target_Mx3[subset_indices(len(target_Mx3), num_points, seed)]
  starts_Sx3x3 = axis_aligned_rotations()
  chunk = chunk or default_chunk(len(source_Nx3), len(target_Mx3))
  start_batch = start_batch or default_start_batch(chunk, len(target_Mx3), len(starts_Sx3x3))
  best, history = _icp(unique_points(source_Nx3), unique_points(target_Mx3), jnp.asarray(starts_Sx3x3),
                       jnp.asarray(lr, jnp.float32), num_iters=int(num_iters), chunk=int(chunk),
                       start_batch=int(start_batch))
  return (best, history) if return_history else best
