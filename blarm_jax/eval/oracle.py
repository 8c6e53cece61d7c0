"""The oracle baseline: the paper's representation fitted to ground-truth trajectories by optimization.

J rigid components per frame (component 0 the root) and time-invariant softmax skinning weights over the J - 1
others, blended by the paper's root-relative LBS (`ops.skinning.blend_root_relative`):
    x_hat(t) = R_root(t) (sum_i w_i (R_i(t) x + t_i(t))) + t_root(t),     x = the frame-0 vertex.
Rotations are 6D (`ops.rotations.rotation_6d_to_matrix`), weights a softmax of per-vertex logits. The fit minimizes
the mean vertex L2 error over all frames (the measure the benchmark reports; a squared loss converges to a visibly
worse mean L2 on real assets) with Adam (cosine-decayed learning rate), the whole loop one jitted `lax.fori_loop`
(the iteration count is traced and meshes are padded to a few size buckets, so a benchmark compiles the fit a few
times); the iterate with the lowest loss is kept. No network predicts anything here: the result bounds what any
model of this representation (with this J) can reach on a sequence.

The fit runs in the unit box of frame 0 (learning rates are in those units) and is mapped back to the input's
coordinates at the end.

Initialization ("kmeans", the default): vertices are grouped by their trajectories, first by k-means (k-means++
seeding, Lloyd iterations) on the stacked positions of all frames, then refined k-means-style with rigid
prototypes: each cluster's per-frame rigid motion is fitted in closed form (weighted Kabsch), every vertex moves to
the cluster whose motion explains its trajectory best, and so on until nothing changes. Component k + 1 starts at
cluster k's motion, the root at the identity, and a vertex's logits favour its cluster by `init_margin` over
log(J - 2) (so its own weight starts at about 1 / (1 + e^-margin)). An exactly rigid sequence of <= J - 1 parts is
then already (almost) solved; the optimization removes the leftover weight leakage and, on soft skinning, finds
the blend. "random": identity transforms plus small seeded noise and N(0, 1) logits (a test of the optimizer, and
of how much the clustering matters).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax

from blarm_jax.geometry import rigid_fit, unit_box_transform
from blarm_jax.ops.rotations import matrix_to_rotation_6d, rotation_6d_to_matrix
from blarm_jax.ops.skinning import blend_root_relative


# Fits are padded to a power of two of at least this many vertices: the benchmark's meshes share a few compiled fits
# (~10 s each on two busy cores) at a per-iteration cost of a few milliseconds.
MIN_PADDED_VERTICES = 1024


@dataclasses.dataclass(frozen=True)
class OracleConfig:
  """Settings of the oracle fit.

  Attributes:
    num_components: J, components including the root.
    num_iters: Adam iterations.
    learning_rate: peak Adam learning rate (unit-box units), cosine-decayed to `final_lr_fraction` of it.
    final_lr_fraction: the learning rate at the last iteration, as a fraction of the peak.
    init: "kmeans" (trajectory clustering, see the module docstring) or "random".
    init_margin: how far a vertex's own-cluster logit starts above log(J - 2) (kmeans init).
    logit_scale: the logits are stored divided by this, so Adam's steps on them are this many times larger than
      on the transforms: weights need moves of several units, transforms a fraction of the unit box.
    kmeans_iters: Lloyd iterations of the position k-means.
    rigid_iters: rounds of the rigid-prototype refinement at most.
    seed: seed of the k-means++ seeding and of the random init.
  """

  num_components: int = 32
  num_iters: int = 1000
  learning_rate: float = 1e-2
  final_lr_fraction: float = 0.01
  init: Literal["kmeans", "random"] = "kmeans"
  init_margin: float = 8.0
  logit_scale: float = 10.0
  kmeans_iters: int = 20
  rigid_iters: int = 10
  seed: int = 0

  def validate(self) -> OracleConfig:
    if self.num_components < 2:
      raise ValueError(f"OracleConfig.num_components={self.num_components}: needs the root and one more component")
    if self.num_iters < 0:
      raise ValueError(f"OracleConfig.num_iters={self.num_iters}: must be >= 0")
    if self.init not in ("kmeans", "random"):
      raise ValueError(f"OracleConfig.init={self.init!r}: must be 'kmeans' or 'random'")
    if not self.logit_scale > 0:
      raise ValueError(f"OracleConfig.logit_scale={self.logit_scale}: must be > 0")
    if not self.learning_rate > 0:
      raise ValueError(f"OracleConfig.learning_rate={self.learning_rate}: must be > 0")
    return self


@dataclasses.dataclass
class OracleFit:
  """The fitted representation, in the input's coordinates.

  Attributes:
    vertices: (T, V, 3) the blended vertices.
    rotations: (T, J, 3, 3) component 0 the root.
    translations: (T, J, 3).
    weights: (V, J - 1) softmax weights over the non-root components.
    init_error: mean vertex L2 error of the initialization (unit box of frame 0).
    error: mean vertex L2 error of the fit (unit box of frame 0).
  """

  vertices: np.ndarray
  rotations: np.ndarray
  translations: np.ndarray
  weights: np.ndarray
  init_error: float
  error: float


# ----------------------------------------------------------------------------------------------- closed forms


def affine_motion_fit(weights_NxK: np.ndarray, source_Nx3: np.ndarray,
                      target_TxNx3: np.ndarray) -> np.ndarray:
  """The best motions for given skinning weights: per frame, the K affine maps (A_k, b_k) minimizing
  sum_n |sum_k w_nk (A_k x_n + b_k) - y_tn|^2, in closed form (linear least squares); returns the fitted
  positions (T,N,3).

  With rigid maps the blend is a subset of this, so the error of the result bounds from below what any motions
  (the network's own, or a fit of the representation's rigid ones) reach with these weights. One weight column of
  ones gives the best single affine motion of the whole object.
  """
  w_NxK = np.asarray(weights_NxK, np.float64)
  x_Nx4 = np.concatenate([np.asarray(source_Nx3, np.float64), np.ones((len(source_Nx3), 1))], axis=1)
  design_NxK4 = (w_NxK[:, :, None] * x_Nx4[:, None, :]).reshape(len(x_Nx4), -1)
  target_TxNx3 = np.asarray(target_TxNx3, np.float64)
  frames, n, _ = target_TxNx3.shape
  stacked_Nx3T = np.moveaxis(target_TxNx3, 0, 1).reshape(n, frames * 3)
  coef_K4x3T, *_ = np.linalg.lstsq(design_NxK4, stacked_Nx3T, rcond=None)
  return np.moveaxis((design_NxK4 @ coef_K4x3T).reshape(n, frames, 3), 1, 0)


def kmeans(features_VxD: np.ndarray, k: int, iters: int, rng: np.random.Generator) -> np.ndarray:
  """k-means++ seeding and Lloyd iterations: labels (V,)."""
  num_v = len(features_VxD)
  centers = [features_VxD[rng.integers(num_v)]]
  sq_VxK = np.sum(np.square(features_VxD - centers[0]), axis=1, keepdims=True)
  for _ in range(1, k):
    closest_V = sq_VxK.min(axis=1)
    total = closest_V.sum()
    index = rng.choice(num_v, p=closest_V / total) if total > 0 else rng.integers(num_v)
    centers.append(features_VxD[index])
    sq_VxK = np.concatenate([sq_VxK, np.sum(np.square(features_VxD - centers[-1]), axis=1, keepdims=True)], 1)
  centers_KxD = np.stack(centers)
  labels_V = np.argmin(sq_VxK, axis=1)
  for _ in range(iters):
    for c in range(k):
      members = labels_V == c
      if members.any():
        centers_KxD[c] = features_VxD[members].mean(axis=0)
    sq_VxK = (np.sum(np.square(features_VxD), 1, keepdims=True) - 2.0 * features_VxD @ centers_KxD.T
              + np.sum(np.square(centers_KxD), 1)[None])
    new_V = _fill_empty(np.argmin(sq_VxK, axis=1), sq_VxK, k)
    if np.array_equal(new_V, labels_V):
      break
    labels_V = new_V
  return labels_V


def _fill_empty(labels_V: np.ndarray, cost_VxK: np.ndarray, k: int) -> np.ndarray:
  """Gives every empty cluster the vertex its current cluster explains worst (clusters stay non-empty)."""
  labels_V = labels_V.copy()
  for c in range(k):
    if not np.any(labels_V == c):
      own_V = cost_VxK[np.arange(len(labels_V)), labels_V]
      counts_K = np.bincount(labels_V, minlength=k)
      own_V = np.where(counts_K[labels_V] > 1, own_V, -np.inf)  # never empty another cluster
      labels_V[int(np.argmax(own_V))] = c
  return labels_V


def _cluster_motions(rest_Vx3: np.ndarray, traj_TxVx3: np.ndarray, labels_V: np.ndarray,
                     k: int) -> tuple[np.ndarray, np.ndarray]:
  rots, transs = zip(*(rigid_fit(rest_Vx3[labels_V == c], traj_TxVx3[:, labels_V == c]) for c in range(k)))
  return np.stack(rots, 1), np.stack(transs, 1)  # TxKx3x3, TxKx3


def _rigid_residuals(rest_Vx3, traj_TxVx3, rot_TxKx3x3, trans_TxKx3) -> np.ndarray:
  """Squared error of each vertex's trajectory under each cluster's motion, summed over frames: VxK."""
  moved_TxKxVx3 = np.einsum("tkij,vj->tkvi", rot_TxKx3x3, rest_Vx3) + trans_TxKx3[:, :, None]
  return np.sum(np.square(moved_TxKxVx3 - traj_TxVx3[:, None]), axis=(0, 3)).T


def cluster_trajectories(traj_TxVx3: np.ndarray, num_clusters: int, *, seed: int = 0, kmeans_iters: int = 20,
                         rigid_iters: int = 10) -> np.ndarray:
  """Groups vertices that move together: labels (V,) in [0, min(num_clusters, V)) (see the module docstring)."""
  traj_TxVx3 = np.asarray(traj_TxVx3, np.float64)
  num_t, num_v, _ = traj_TxVx3.shape
  k = int(min(num_clusters, num_v))
  if k == num_v:
    return np.arange(num_v)
  rng = np.random.default_rng(seed)
  labels_V = kmeans(traj_TxVx3.transpose(1, 0, 2).reshape(num_v, num_t * 3), k, kmeans_iters, rng)
  rest_Vx3 = traj_TxVx3[0]
  for _ in range(rigid_iters):
    residual_VxK = _rigid_residuals(rest_Vx3, traj_TxVx3, *_cluster_motions(rest_Vx3, traj_TxVx3, labels_V, k))
    new_V = _fill_empty(np.argmin(residual_VxK, axis=1), residual_VxK, k)
    if np.array_equal(new_V, labels_V):
      break
    labels_V = new_V
  return labels_V


# ----------------------------------------------------------------------------------------------- the fit


def _init_params(rest_Vx3: np.ndarray, traj_TxVx3: np.ndarray, cfg: OracleConfig) -> dict[str, np.ndarray]:
  num_t, num_v = traj_TxVx3.shape[:2]
  num_j, num_k = cfg.num_components, cfg.num_components - 1
  rot_TxJx3x3 = np.broadcast_to(np.eye(3), (num_t, num_j, 3, 3)).copy()
  trans_TxJx3 = np.zeros((num_t, num_j, 3))
  rng = np.random.default_rng(cfg.seed)
  if cfg.init == "random":
    r6 = matrix_to_rotation_6d(rot_TxJx3x3) + rng.normal(0.0, 0.01, (num_t, num_j, 6))
    return dict(r6=np.asarray(r6, np.float32),
                translations=rng.normal(0.0, 0.01, (num_t, num_j, 3)).astype(np.float32),
                logits=(rng.normal(0.0, 1.0, (num_v, num_k)) / cfg.logit_scale).astype(np.float32))
  labels_V = cluster_trajectories(traj_TxVx3, num_k, seed=cfg.seed, kmeans_iters=cfg.kmeans_iters,
                                  rigid_iters=cfg.rigid_iters)
  k = int(labels_V.max()) + 1
  rot_TxKx3x3, trans_TxKx3 = _cluster_motions(rest_Vx3, traj_TxVx3, labels_V, k)
  rot_TxJx3x3[:, 1:k + 1], trans_TxJx3[:, 1:k + 1] = rot_TxKx3x3, trans_TxKx3
  logits_VxK = np.zeros((num_v, num_k))
  logits_VxK[np.arange(num_v), labels_V] = np.log(max(num_k - 1, 1)) + cfg.init_margin
  return dict(r6=np.asarray(matrix_to_rotation_6d(rot_TxJx3x3), np.float32),
              translations=trans_TxJx3.astype(np.float32), logits=(logits_VxK / cfg.logit_scale).astype(np.float32))


def _transforms(params, logit_scale):
  weights = jax.nn.softmax(params["logits"] * logit_scale, axis=-1)
  return rotation_6d_to_matrix(params["r6"]), params["translations"], weights


def _loss(params, rest_Vx3, target_TxVx3, valid_V, logit_scale):
  """Mean vertex L2 error (the benchmark's measure) over the valid (not padding) vertices and all frames."""
  pred_TxVx3 = blend_root_relative(*_transforms(params, logit_scale), rest_Vx3)
  # sqrt(|e|^2 + eps^2): the L2 norm with a finite gradient at zero error (eps = 1e-6 of the unit box).
  dist_TxV = jnp.sqrt(jnp.sum(jnp.square(pred_TxVx3 - target_TxVx3), axis=-1) + 1e-12)
  return jnp.sum(dist_TxV * valid_V[None, :]) / (dist_TxV.shape[0] * jnp.sum(valid_V))


@jax.jit
def _optimize(params, rest_Vx3, target_TxVx3, valid_V, num_iters, learning_rate, final_lr_fraction, logit_scale):
  """Adam on `_loss` for `num_iters` steps (traced: one compile for any count); returns the params of the lowest
  loss seen and that loss."""
  decay_steps = jnp.maximum(num_iters, 1).astype(jnp.float32)

  def schedule(count):  # cosine decay from learning_rate to final_lr_fraction of it
    progress = jnp.minimum(count.astype(jnp.float32), decay_steps) / decay_steps
    return learning_rate * (final_lr_fraction + (1.0 - final_lr_fraction) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress)))

  optimizer = optax.chain(optax.scale_by_adam(), optax.scale_by_schedule(lambda count: -schedule(count)))
  loss_fn = functools.partial(_loss, rest_Vx3=rest_Vx3, target_TxVx3=target_TxVx3, valid_V=valid_V,
                              logit_scale=logit_scale)

  def step(_, carry):
    params, opt_state, best_params, best_loss = carry
    loss, grads = jax.value_and_grad(loss_fn)(params)
    better = loss < best_loss
    best_params = jax.tree.map(lambda new, old: jnp.where(better, new, old), params, best_params)
    best_loss = jnp.where(better, loss, best_loss)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, best_params, best_loss

  init = (params, optimizer.init(params), params, jnp.array(jnp.inf, jnp.float32))
  last, _, best_params, best_loss = jax.lax.fori_loop(0, num_iters, step, init)
  last_loss = loss_fn(last)
  last_better = last_loss < best_loss
  best_params = jax.tree.map(lambda new, old: jnp.where(last_better, new, old), last, best_params)
  return best_params, jnp.minimum(last_loss, best_loss)


@jax.jit
def _evaluate(params, rest_Vx3, logit_scale):
  rot, trans, weights = _transforms(params, logit_scale)
  return rot, trans, weights, blend_root_relative(rot, trans, weights, rest_Vx3)


def padded_size(num_vertices: int) -> int:
  """The vertex count a fit is padded to: the next power of two, at least `MIN_PADDED_VERTICES`."""
  return max(MIN_PADDED_VERTICES, 1 << max(int(num_vertices) - 1, 0).bit_length())


def _mean_l2(pred_TxVx3, target_TxVx3) -> float:
  return float(np.mean(np.linalg.norm(np.asarray(pred_TxVx3, np.float64) - target_TxVx3, axis=-1)))


def fit_oracle(verts_TxVx3: np.ndarray, config: OracleConfig = OracleConfig()) -> OracleFit:
  """Fits J rigid components + softmax weights to a vertex sequence (fixed topology); frame 0 is the rest pose."""
  cfg = config.validate()
  verts_TxVx3 = np.asarray(verts_TxVx3, np.float64)
  if verts_TxVx3.ndim != 3 or verts_TxVx3.shape[-1] != 3 or 0 in verts_TxVx3.shape[:2]:
    raise ValueError(f"vertices must have shape (T>=1, V>=1, 3), got {verts_TxVx3.shape}")
  center_3, scale = unit_box_transform(verts_TxVx3[0])
  center_3 = center_3.astype(np.float64)
  target_TxVx3 = (verts_TxVx3 - center_3) * scale
  rest_Vx3 = target_TxVx3[0]
  params = _init_params(rest_Vx3, target_TxVx3, cfg)
  # Padded to a size bucket (zero rows, masked out of the loss): a benchmark's meshes share a few compiled fits.
  num_v = rest_Vx3.shape[0]
  pad = padded_size(num_v) - num_v
  params["logits"] = np.pad(params["logits"], ((0, pad), (0, 0)))
  rest32 = np.pad(rest_Vx3, ((0, pad), (0, 0))).astype(np.float32)
  target32 = np.pad(target_TxVx3, ((0, 0), (0, pad), (0, 0))).astype(np.float32)
  valid_V = (np.arange(num_v + pad) < num_v).astype(np.float32)
  logit_scale = jnp.float32(cfg.logit_scale)
  init_error = _mean_l2(_evaluate(params, rest32, logit_scale)[3][:, :num_v], target_TxVx3)
  if cfg.num_iters > 0:
    params, _ = _optimize(params, rest32, target32, valid_V, jnp.int32(cfg.num_iters),
                          jnp.float32(cfg.learning_rate), jnp.float32(cfg.final_lr_fraction), logit_scale)
  rot, trans, weights, pred = (np.asarray(x, np.float64) for x in _evaluate(params, rest32, logit_scale))
  weights, pred = weights[:num_v], pred[:, :num_v]
  error = _mean_l2(pred, target_TxVx3)
  # Back to the input's coordinates: S(x) = (x - c) s conjugates every transform (R stays, t -> t/s + c - R c);
  # the weights sum to one, so the blend of the conjugated transforms is the conjugated blend.
  trans = trans / scale + center_3 - np.einsum("tjab,b->tja", rot, center_3)
  return OracleFit(vertices=(pred / scale + center_3).astype(np.float32), rotations=rot.astype(np.float32),
                   translations=trans.astype(np.float32), weights=weights.astype(np.float32),
                   init_error=init_error, error=error)
