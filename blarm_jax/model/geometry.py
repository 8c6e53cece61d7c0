"""GeometryEncoder: J learned queries compress dense shape tokens into J deformation latents (paper eq. 2)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from blarm_jax.model.config import ModelConfig
from blarm_jax.model.layers import CrossAttentionBlock, MlpBlock, SelfAttentionBlock


class GeometryEncoder(nn.Module):
  """Shape tokens (B,M,C) -> geometry-aware deformation latents h (B,J,D).

  The tokens are projected to the width; then a DETR-style stack of `num_geometry_blocks` blocks, each
  (J queries cross-attend to the shape tokens) -> (self-attention among the J queries) -> MLP, all pre-norm
  residual; a final LayerNorm.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, shape_tokens_BxMxC: jax.Array, deterministic: bool = True) -> jax.Array:
    cfg = self.config
    dtype = cfg.compute_dtype
    batch = shape_tokens_BxMxC.shape[0]
    tokens_BxMxD = nn.Dense(cfg.width, dtype=dtype, name="shape_in")(shape_tokens_BxMxC)
    queries_JxD = self.param("queries", nn.initializers.normal(0.02), (cfg.num_components, cfg.width))
    h_BxJxD = jnp.broadcast_to(queries_JxD[None], (batch, cfg.num_components, cfg.width))
    for index in range(cfg.num_geometry_blocks):
      common = dict(num_heads=cfg.num_heads, head_dim=cfg.head_dim, dropout=cfg.dropout, dtype=dtype,
                    attention_impl=cfg.attention_impl)
      h_BxJxD = CrossAttentionBlock(**common, name=f"block{index}_cross")(
          h_BxJxD, tokens_BxMxD, deterministic=deterministic)
      h_BxJxD = SelfAttentionBlock(**common, name=f"block{index}_self")(h_BxJxD, deterministic=deterministic)
      h_BxJxD = MlpBlock(cfg.mlp_dim, dropout=cfg.dropout, dtype=dtype, name=f"block{index}_mlp")(
          h_BxJxD, deterministic=deterministic)
    return nn.LayerNorm(dtype=dtype, name="norm_out")(h_BxJxD)
