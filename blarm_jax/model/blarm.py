"""BLARM: video tokens + shape tokens + query points -> rigid components, skinning weights, animated points.

Encoding (geometry + motion encoders) does not depend on the query points, so inference can encode once and then
evaluate skinning on any point set from the same latents:

  latents = model.apply(params, video_tokens, grid_hw, shape_tokens, method=BLARM.encode)
  pred = model.apply(params, latents, mesh_vertices, mesh_normals, method=BLARM.skin)
"""

from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from blarm_jax.model.config import ModelConfig
from blarm_jax.model.geometry import GeometryEncoder
from blarm_jax.model.heads import OffsetHead, RigidHead, SkinningHead
from blarm_jax.model.motion import MotionEncoder
from blarm_jax.ops import skinning


@flax.struct.dataclass
class Prediction:
  """The network's output for a batch of B videos with T frames and V query points.

  Attributes:
    rotations: (B,T,J,3,3) component rotations, component 0 the root; None for "vertex_offsets".
    translations: (B,T,J,3); None for "vertex_offsets".
    weights: (B,V,J-1) skinning weights over the non-root components (non-negative, summing to 1); None for
      "vertex_offsets".
    vertices: (B,T,V,3) animated query points.
    latents: (B,T,J,D) motion latents, float32, for diagnostics.
  """

  rotations: jax.Array | None
  translations: jax.Array | None
  weights: jax.Array | None
  vertices: jax.Array
  latents: jax.Array


class BLARM(nn.Module):
  """The BLARM network of paper sec. 3.2 (see `ModelConfig` for its settings)."""

  config: ModelConfig

  def setup(self):
    cfg = self.config.validate()
    self.geometry = GeometryEncoder(cfg)
    self.motion = MotionEncoder(cfg)
    if cfg.representation == "lbs":
      self.rigid_head = RigidHead(cfg)
      self.skinning_head = SkinningHead(cfg)
    else:
      self.offset_head = OffsetHead(cfg)

  def encode(self, video_tokens_BxTxKxC: jax.Array, video_grid_hw: tuple[int, int], shape_tokens_BxMxC: jax.Array,
             deterministic: bool = True, masked: bool = False) -> jax.Array:
    """Motion latents (B,T,J,D) from video tokens on a (h, w) patch grid (K = h*w, row-major) and shape tokens.

    `masked` evaluates the factorized attentions as masked full attention (same result, slower; for checks).
    """
    if video_tokens_BxTxKxC.ndim != 4 or shape_tokens_BxMxC.ndim != 3:
      raise ValueError(f"expected video tokens (B,T,K,C) and shape tokens (B,M,C), got "
                       f"{video_tokens_BxTxKxC.shape} and {shape_tokens_BxMxC.shape}")
    if video_tokens_BxTxKxC.shape[0] != shape_tokens_BxMxC.shape[0]:
      raise ValueError(f"batch sizes differ: video tokens {video_tokens_BxTxKxC.shape}, "
                       f"shape tokens {shape_tokens_BxMxC.shape}")
    h_BxJxD = self.geometry(shape_tokens_BxMxC, deterministic=deterministic)
    return self.motion(h_BxJxD, video_tokens_BxTxKxC, tuple(video_grid_hw), deterministic=deterministic,
                       masked=masked)

  def skin(self, latents_BxTxJxD: jax.Array, query_points_BxVx3: jax.Array, query_normals_BxVx3: jax.Array,
           part_features_BxVxP: jax.Array | None = None, deterministic: bool = True) -> Prediction:
    """Decodes latents into transforms and evaluates weights and animated positions at the query points."""
    cfg = self.config
    if query_points_BxVx3.shape != query_normals_BxVx3.shape or query_points_BxVx3.ndim != 3:
      raise ValueError(f"query points {query_points_BxVx3.shape} and normals {query_normals_BxVx3.shape} "
                       "must both be (B,V,3)")
    points_BxVx3 = query_points_BxVx3.astype(jnp.float32)
    normals_BxVx3 = query_normals_BxVx3.astype(jnp.float32)
    if cfg.representation == "vertex_offsets":
      offsets_BxTxVx3 = self.offset_head(points_BxVx3, normals_BxVx3, latents_BxTxJxD, part_features_BxVxP,
                                         deterministic=deterministic)
      return Prediction(rotations=None, translations=None, weights=None,
                        vertices=points_BxVx3[:, None] + offsets_BxTxVx3,
                        latents=latents_BxTxJxD.astype(jnp.float32))
    rotations_BxTxJx3x3, translations_BxTxJx3 = self.rigid_head(latents_BxTxJxD)
    # Skinning weights are time-invariant, so they read the latents averaged over the video.
    latents_mean_BxJxD = jnp.mean(latents_BxTxJxD.astype(jnp.float32), axis=1)
    weights_BxVxK, _ = self.skinning_head(points_BxVx3, normals_BxVx3, latents_mean_BxJxD, part_features_BxVxP,
                                          deterministic=deterministic)
    vertices_BxTxVx3 = skinning.blend_root_relative(rotations_BxTxJx3x3, translations_BxTxJx3, weights_BxVxK,
                                                    points_BxVx3, chunk_size=cfg.skin_query_chunk)
    return Prediction(rotations=rotations_BxTxJx3x3, translations=translations_BxTxJx3, weights=weights_BxVxK,
                      vertices=vertices_BxTxVx3, latents=latents_BxTxJxD.astype(jnp.float32))

  def __call__(self, video_tokens_BxTxKxC: jax.Array, video_grid_hw: tuple[int, int], shape_tokens_BxMxC: jax.Array,
               query_points_BxVx3: jax.Array, query_normals_BxVx3: jax.Array,
               part_features_BxVxP: jax.Array | None = None, *, deterministic: bool = True) -> Prediction:
    latents_BxTxJxD = self.encode(video_tokens_BxTxKxC, video_grid_hw, shape_tokens_BxMxC,
                                  deterministic=deterministic)
    return self.skin(latents_BxTxJxD, query_points_BxVx3, query_normals_BxVx3, part_features_BxVxP,
                     deterministic=deterministic)
