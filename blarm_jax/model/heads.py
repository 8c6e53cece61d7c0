"""Decoders of the motion latents: rigid transforms, skinning weights, and per-point offsets (the ablation).

Paper sec. 3.2, "Rigid transformation decoding" and "Skinning weight prediction". The skinning and offset heads
evaluate any set of query points in chunks of `ModelConfig.skin_query_chunk` (a `nn.scan` over chunks with the
parameters broadcast), so memory stays bounded on meshes with many vertices and the parameters do not depend on
the number of points.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from blarm_jax.model.config import ModelConfig
from blarm_jax.model.layers import CrossAttentionBlock, Mlp
from blarm_jax.ops import encoding, rotations

# First two columns of the identity, [R[:, 0], R[:, 1]]: the 6D code of "no rotation".
IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _add_last_axis(x_Nx6: jax.Array, offset: tuple[float, ...]) -> jax.Array:
  offset_6 = jnp.asarray(offset, x_Nx6.dtype)
  return x_Nx6 + offset_6.reshape((1,) * (x_Nx6.ndim - 1) + offset_6.shape)


class RigidHead(nn.Module):
  """Motion latents (...,D) -> rotations (...,3,3) and translations (...,3) by two two-layer MLPs.

  The last layers start at zero and the rotation MLP's output is offset by the identity's 6D code, so an untrained
  head outputs identity transforms and the untrained network leaves the mesh where it is.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, z_NxD: jax.Array) -> tuple[jax.Array, jax.Array]:
    width = self.config.width
    z_NxD = z_NxD.astype(jnp.float32)
    r6_Nx6 = Mlp(width, 6, zero_init_output=True, name="rotation")(z_NxD)
    translation_Nx3 = Mlp(width, 3, zero_init_output=True, name="translation")(z_NxD)
    return rotations.rotation_6d_to_matrix(_add_last_axis(r6_Nx6, IDENTITY_6D)), translation_Nx3


class PointDescriptor(nn.Module):
  """q_n = [f_pt(gamma(x_n, n_n)), s_n]: frequency-encoded position and normal through an MLP, plus part features.

  With part features the concatenation (the features layer-normalized, since their scale is the feature
  extractor's) is projected back to the width so that the descriptor can carry a residual stream.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, points_BxVx3: jax.Array, normals_BxVx3: jax.Array,
               part_features_BxVxP: jax.Array | None) -> jax.Array:
    cfg = self.config
    dtype = cfg.compute_dtype
    gamma = jnp.concatenate([encoding.frequency_encoding(points_BxVx3, cfg.pos_num_freqs),
                             encoding.frequency_encoding(normals_BxVx3, cfg.normal_num_freqs)], axis=-1)
    p_BxVxD = Mlp(cfg.width, cfg.width, dtype=dtype, name="point_mlp")(gamma.astype(jnp.float32))
    if not cfg.use_part_features:
      return p_BxVxD
    s_BxVxP = nn.LayerNorm(dtype=dtype, name="part_norm")(part_features_BxVxP)
    q_BxVx2D = jnp.concatenate([p_BxVxD, s_BxVxP.astype(p_BxVxD.dtype)], axis=-1)
    return nn.Dense(cfg.width, dtype=dtype, name="query_in")(q_BxVx2D)


class _SkinChunk(nn.Module):
  """Skinning logits (B,C,J-1) of one chunk of C query points given time-averaged latents (B,J,D)."""

  config: ModelConfig
  deterministic: bool = True

  @nn.compact
  def __call__(self, carry: None, points: tuple[jax.Array, ...], latents_BxJxD: jax.Array) -> tuple[None, jax.Array]:
    cfg = self.config
    q_BxCxD = PointDescriptor(cfg, name="descriptor")(*points)
    c_BxCxD = CrossAttentionBlock(cfg.num_heads, cfg.head_dim, mlp_dim=cfg.mlp_dim, dropout=cfg.dropout,
                                  dtype=cfg.compute_dtype, attention_impl=cfg.attention_impl, name="cross")(
        q_BxCxD, latents_BxJxD, deterministic=self.deterministic)
    c_BxCxD = nn.LayerNorm(name="norm_out")(c_BxCxD.astype(jnp.float32))
    return carry, Mlp(cfg.width, cfg.num_bones, name="logits")(c_BxCxD)


class _OffsetChunk(nn.Module):
  """Offset trajectories (B,C,T,3) of one chunk of C query points given per-frame latents (B,T,J,D)."""

  config: ModelConfig
  deterministic: bool = True

  @nn.compact
  def __call__(self, carry: None, points: tuple[jax.Array, ...], latents_BxTxJxD: jax.Array) -> tuple[None, jax.Array]:
    cfg = self.config
    q_BxCxD = PointDescriptor(cfg, name="descriptor")(*points)
    batch, frames, _, width = latents_BxTxJxD.shape
    # Each frame's copy of the descriptors attends to that frame's J latents.
    q_BxTxCxD = jnp.broadcast_to(q_BxCxD[:, None], (batch, frames, q_BxCxD.shape[1], width))
    c_BxTxCxD = CrossAttentionBlock(cfg.num_heads, cfg.head_dim, mlp_dim=cfg.mlp_dim, dropout=cfg.dropout,
                                    dtype=cfg.compute_dtype, attention_impl=cfg.attention_impl, name="cross")(
        q_BxTxCxD, latents_BxTxJxD, deterministic=self.deterministic)
    c_BxTxCxD = nn.LayerNorm(name="norm_out")(c_BxTxCxD.astype(jnp.float32))
    offsets_BxTxCx3 = Mlp(cfg.width, 3, zero_init_output=True, name="offset")(c_BxTxCxD)
    return carry, jnp.swapaxes(offsets_BxTxCx3, 1, 2)


def _check_part_features(cfg: ModelConfig, points_BxVx3: jax.Array, part_features: jax.Array | None) -> None:
  if cfg.use_part_features:
    if part_features is None:
      raise ValueError("ModelConfig.use_part_features is set but no part_features were given")
    if part_features.shape[:-1] != points_BxVx3.shape[:-1] or part_features.shape[-1] != cfg.part_feature_dim:
      raise ValueError(f"part_features of shape {part_features.shape} do not match the query points "
                       f"{points_BxVx3.shape} and part_feature_dim={cfg.part_feature_dim}")
  elif part_features is not None:
    raise ValueError("part_features were given but ModelConfig.use_part_features is off")


def _map_point_chunks(chunk_module: type[nn.Module], cfg: ModelConfig, deterministic: bool, name: str,
                      points: tuple[jax.Array | None, ...], context: jax.Array) -> jax.Array:
  """Runs `chunk_module` over the query points (axis 1 of every array in `points`) chunk by chunk."""
  num_points = points[0].shape[1]
  chunk = min(cfg.skin_query_chunk, num_points)
  num_chunks = -(-num_points // chunk)
  padded = num_chunks * chunk

  def to_chunks(x_BxVxC: jax.Array | None) -> jax.Array | None:
    if x_BxVxC is None:
      return None
    pad = [(0, 0), (0, padded - num_points)] + [(0, 0)] * (x_BxVxC.ndim - 2)
    x = jnp.pad(x_BxVxC, pad).reshape((x_BxVxC.shape[0], num_chunks, chunk) + x_BxVxC.shape[2:])
    return jnp.swapaxes(x, 0, 1)

  scanned: Callable[..., Any] = nn.scan(chunk_module, variable_broadcast="params",
                                        split_rngs={"params": False, "dropout": True},
                                        in_axes=(0, nn.broadcast), out_axes=0, length=num_chunks)
  _, out_nxBxCxO = scanned(cfg, deterministic=deterministic, name=name)(
      None, tuple(to_chunks(x) for x in points), context)
  out_BxnxCxO = jnp.swapaxes(out_nxBxCxO, 0, 1)
  out = out_BxnxCxO.reshape((out_BxnxCxO.shape[0], padded) + out_BxnxCxO.shape[3:])
  return out[:, :num_points]


class SkinningHead(nn.Module):
  """Query points (B,V,3) + normals (+ part features) x time-averaged latents (B,J,D) -> weights (B,V,J-1).

  Descriptors cross-attend to the J time-averaged latents (root included); an MLP gives logits over the J-1
  non-root components; softmax at `skinning_temperature`. Returns (weights, logits).
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, points_BxVx3: jax.Array, normals_BxVx3: jax.Array, latents_mean_BxJxD: jax.Array,
               part_features_BxVxP: jax.Array | None = None,
               deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
    cfg = self.config
    _check_part_features(cfg, points_BxVx3, part_features_BxVxP)
    logits_BxVxK = _map_point_chunks(_SkinChunk, cfg, deterministic, "points",
                                     (points_BxVx3, normals_BxVx3, part_features_BxVxP), latents_mean_BxJxD)
    weights_BxVxK = jax.nn.softmax(logits_BxVxK / cfg.skinning_temperature, axis=-1)
    return weights_BxVxK, logits_BxVxK


class OffsetHead(nn.Module):
  """The "per-vertex direct prediction" ablation: query points x per-frame latents -> offsets (B,T,V,3).

  For every frame t, the point descriptors cross-attend to that frame's J latents and an MLP (last layer
  zero-initialized, so untrained offsets are zero) gives the point's offset at t; the trajectory is
  x_n + offset_{t,n}. No rigid components and no skinning weights are involved.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, points_BxVx3: jax.Array, normals_BxVx3: jax.Array, latents_BxTxJxD: jax.Array,
               part_features_BxVxP: jax.Array | None = None, deterministic: bool = True) -> jax.Array:
    cfg = self.config
    _check_part_features(cfg, points_BxVx3, part_features_BxVxP)
    offsets_BxVxTx3 = _map_point_chunks(_OffsetChunk, cfg, deterministic, "points",
                                        (points_BxVx3, normals_BxVx3, part_features_BxVxP), latents_BxTxJxD)
    return jnp.swapaxes(offsets_BxVxTx3, 1, 2)
