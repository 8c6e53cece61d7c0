"""The losses of the paper (sec. 3.3) on a batch, one jitted training step, and the evaluation statistics."""

from __future__ import annotations

import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from blarm_jax.ops import losses
from blarm_jax.train.config import LossConfig
from blarm_jax.train.state import TrainState

Batch = Mapping[str, jax.Array]


def model_inputs(batch: Batch) -> dict[str, jax.Array]:
  """The system's keyword inputs from a batch: the sampled points are both shape input and skinning queries.

  The batch holds only what training reads (`data.pipeline.model_example` filtered its keys): frames or cached
  video tokens, and cached shape tokens and part features where the examples have them.
  """
  inputs = {
      "points": batch["points"],
      "normals": batch["normals"],
      "query_points": batch["points"],
      "query_normals": batch["normals"],
  }
  if "video_tokens" in batch:
    inputs["video_tokens"] = batch["video_tokens"]
  else:
    inputs["frames"] = batch["frames"]
  if "shape_tokens" in batch:
    inputs["shape_tokens"] = batch["shape_tokens"]
  if "part_features" in batch:
    inputs["part_features"] = batch["part_features"]
  return inputs


def _contrastive_one(key: jax.Array, traj_TxNx3: jax.Array, weights_NxK: jax.Array, cfg: LossConfig) -> jax.Array:
  """InfoNCE of one example, with pairs mined among a random subset of its points (the similarity is NxN)."""
  n = traj_TxNx3.shape[1]
  k_subset, k_mine = jax.random.split(key)
  m = min(cfg.mining_points, n)
  subset_M = jax.random.choice(k_subset, n, (m,), replace=False)
  pairs = losses.mine_contrastive_pairs(
      k_mine, traj_TxNx3[:, subset_M], num_anchors=cfg.num_anchors, num_negatives=cfg.num_negatives,
      theta_pos=cfg.theta_pos, theta_neg=cfg.theta_neg, hard_fraction=cfg.hard_fraction,
      static_threshold=cfg.static_threshold)
  return losses.contrastive_loss(weights_NxK[subset_M], pairs, tau=cfg.tau)


def compute_losses(pred: Any, batch: Batch, key: jax.Array, cfg: LossConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Weighted total and its parts; `pred.weights` is None for the per-vertex-offset variant (no ent / con)."""
  traj_BxTxNx3 = batch["trajectories"].astype(jnp.float32)
  verts_BxTxNx3 = pred.vertices.astype(jnp.float32)
  rec = jnp.mean(losses.trajectory_loss(verts_BxTxNx3, traj_BxTxNx3))
  total = cfg.rec_weight * rec
  metrics = {"rec": rec}
  if pred.weights is not None:
    weights_BxNxK = pred.weights.astype(jnp.float32)
    ent = jnp.mean(losses.skinning_entropy(weights_BxNxK))
    metrics["ent"] = ent
    total = total + cfg.ent_weight * ent
    if cfg.con_weight > 0:
      keys = jax.random.split(key, traj_BxTxNx3.shape[0])
      con = jnp.mean(jax.vmap(functools.partial(_contrastive_one, cfg=cfg))(keys, traj_BxTxNx3, weights_BxNxK))
      metrics["con"] = con
      total = total + cfg.con_weight * con
  metrics["loss"] = total
  metrics.update(motion_errors(verts_BxTxNx3, traj_BxTxNx3))
  return total, metrics


def motion_errors(pred_BxTxNx3: jax.Array, traj_BxTxNx3: jax.Array) -> dict[str, jax.Array]:
  """Mean L2 error of the prediction and of the static first frame (unit-box units)."""
  err = jnp.linalg.norm(pred_BxTxNx3 - traj_BxTxNx3, axis=-1)
  static = jnp.linalg.norm(traj_BxTxNx3[:, :1] - traj_BxTxNx3, axis=-1)
  return {"l2": jnp.mean(err), "l2_static": jnp.mean(static)}


def train_step(state: TrainState, batch: Batch, *, system: Any, optimizer: Any, loss_cfg: LossConfig):
  """(state, batch) -> (state, metrics). Jit it with the state donated."""
  step_key = jax.random.fold_in(state.rng, state.step)
  k_dropout, k_loss = jax.random.split(step_key)

  def loss_fn(params):
    pred = system.apply({"params": params}, **model_inputs(batch), deterministic=False, rngs={"dropout": k_dropout})
    return compute_losses(pred, batch, k_loss, loss_cfg)

  (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
  params = jax.tree.map(lambda p, u: p + u, state.params, updates)
  metrics["grad_norm"] = jnp.sqrt(sum(jnp.sum(jnp.square(g.astype(jnp.float32))) for g in jax.tree.leaves(grads)))
  new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
  return new_state, metrics


def eval_step(params: Any, batch: Batch, *, system: Any, threshold: float = 0.01) -> dict[str, jax.Array]:
  """Per-example statistics of the held-out split: errors and the paper's Lat./Vtx and Lat./Shape, plus the
  predicted point trajectories (`vertices`, B x T x N x 3) for the chamfer scores computed on the host."""
  pred = system.apply({"params": params}, **model_inputs(batch), deterministic=True)
  traj = batch["trajectories"].astype(jnp.float32)
  verts = pred.vertices.astype(jnp.float32)
  out = {
      "l2": jnp.mean(jnp.linalg.norm(verts - traj, axis=-1), axis=(1, 2)),
      "l2_static": jnp.mean(jnp.linalg.norm(traj[:, :1] - traj, axis=-1), axis=(1, 2)),
      "vertices": verts,
  }
  if pred.weights is not None:
    active_BxNxK = pred.weights > threshold
    out["lat_per_vtx"] = jnp.mean(jnp.sum(active_BxNxK, axis=-1), axis=-1).astype(jnp.float32)
    out["lat_per_shape"] = jnp.sum(jnp.any(active_BxNxK, axis=1), axis=-1).astype(jnp.float32)
  return out
