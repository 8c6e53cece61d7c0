"""MotionEncoder: deformation latents -> time-varying motion latents conditioned on per-frame visual tokens.

Paper sec. 3.2, "Motion encoding": the J latents are broadcast over T frames plus a learned temporal embedding
theta_t; visual tokens are projected to the width and get a spatiotemporal positional encoding f_pos(t, row, col);
then B blocks of D (each frame's latents cross-attend to that frame's tokens) -> S (self-attention over the J
latents of a frame) -> T (self-attention over the T frames of a latent) -> MLP.

Latent tokens flattened over (T, J) are ordered frame-major: token index t * J + i. With that order the spatial and
temporal attentions are full attention over the T*J tokens restricted by `spatial_attention_mask` and
`temporal_attention_mask`; `MotionBlock(..., masked=True)` evaluates them that way (slower, for checking).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.model.config import ModelConfig
from blarm_jax.model.layers import CrossAttentionBlock, MlpBlock, SelfAttentionBlock
from blarm_jax.ops import encoding


def spatial_attention_mask(num_frames: int, num_latents: int) -> np.ndarray:
  """(T*J, T*J) bool: token (t, i) attends to (t', i') iff t == t' (same frame)."""
  frame_of_token = np.repeat(np.arange(num_frames), num_latents)
  return frame_of_token[:, None] == frame_of_token[None, :]


def temporal_attention_mask(num_frames: int, num_latents: int) -> np.ndarray:
  """(T*J, T*J) bool: token (t, i) attends to (t', i') iff i == i' (same latent)."""
  latent_of_token = np.tile(np.arange(num_latents), num_frames)
  return latent_of_token[:, None] == latent_of_token[None, :]


class VisualPositionEncoding(nn.Module):
  """f_pos(t, row, col) = W [sin(t); sin(row); sin(col)] + b, a learned projection of concatenated sinusoids.

  Each of the frame index, patch row and patch column gets a transformer-style sinusoidal embedding of width
  `pos_dim`; the linear projection of their concatenation is evaluated separably (one projection per axis, summed),
  which is the same map at the cost of T + h + w rows instead of T*h*w.
  """

  width: int
  pos_dim: int

  @nn.compact
  def __call__(self, num_frames: int, grid_hw: tuple[int, int]) -> jax.Array:
    grid_h, grid_w = grid_hw
    def axis_term(count: int, name: str, use_bias: bool) -> jax.Array:
      positions = jnp.arange(count, dtype=jnp.float32)
      embedding = encoding.sinusoidal_embedding(positions, self.pos_dim)
      return nn.Dense(self.width, use_bias=use_bias, name=name)(embedding)

    frame_TxD = axis_term(num_frames, "frame", False)
    row_HxD = axis_term(grid_h, "row", False)
    col_WxD = axis_term(grid_w, "col", True)
    grid_KxD = (row_HxD[:, None, :] + col_WxD[None, :, :]).reshape(grid_h * grid_w, self.width)
    return frame_TxD[:, None, :] + grid_KxD[None, :, :]


class MotionBlock(nn.Module):
  """One motion encoder block on latents (B,T,J,D) given position-augmented visual tokens (B,T,K,D).

  "factorized": visual cross-attn -> spatial self-attn over J -> temporal self-attn over T -> MLP.
  "full": visual cross-attn -> one self-attention over all T*J tokens -> MLP.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, z_BxTxJxD: jax.Array, visual_BxTxKxD: jax.Array, deterministic: bool = True,
               masked: bool = False) -> jax.Array:
    cfg = self.config
    batch, frames, latents, width = z_BxTxJxD.shape
    common = dict(num_heads=cfg.num_heads, head_dim=cfg.head_dim, dropout=cfg.dropout, dtype=cfg.compute_dtype,
                  attention_impl=cfg.attention_impl)
    # Leading axes (B, T): each frame's latents see only that frame's tokens.
    z_BxTxJxD = CrossAttentionBlock(**common, name="visual")(z_BxTxJxD, visual_BxTxKxD, deterministic=deterministic)
    flat_shape = (batch, frames * latents, width)
    if cfg.attention == "full":
      flat = SelfAttentionBlock(**common, name="joint")(z_BxTxJxD.reshape(flat_shape), deterministic=deterministic)
      z_BxTxJxD = flat.reshape(z_BxTxJxD.shape)
    elif masked:
      spatial = jnp.asarray(spatial_attention_mask(frames, latents))[None, None]
      temporal = jnp.asarray(temporal_attention_mask(frames, latents))[None, None]
      flat = SelfAttentionBlock(**common, name="spatial")(z_BxTxJxD.reshape(flat_shape), mask=spatial,
                                                          deterministic=deterministic)
      flat = SelfAttentionBlock(**common, name="temporal")(flat, mask=temporal, deterministic=deterministic)
      z_BxTxJxD = flat.reshape(z_BxTxJxD.shape)
    else:
      z_BxTxJxD = SelfAttentionBlock(**common, name="spatial")(z_BxTxJxD, deterministic=deterministic)
      z_BxJxTxD = SelfAttentionBlock(**common, name="temporal")(jnp.swapaxes(z_BxTxJxD, 1, 2),
                                                                deterministic=deterministic)
      z_BxTxJxD = jnp.swapaxes(z_BxJxTxD, 1, 2)
    return MlpBlock(cfg.mlp_dim, dropout=cfg.dropout, dtype=cfg.compute_dtype, name="mlp")(
        z_BxTxJxD, deterministic=deterministic)


class MotionEncoder(nn.Module):
  """Deformation latents h (B,J,D) + video tokens (B,T,K,C) on a (h, w) patch grid -> motion latents (B,T,J,D)."""

  config: ModelConfig

  @nn.compact
  def __call__(self, h_BxJxD: jax.Array, video_tokens_BxTxKxC: jax.Array, video_grid_hw: tuple[int, int],
               deterministic: bool = True, masked: bool = False) -> jax.Array:
    cfg = self.config
    _, frames, num_tokens, _ = video_tokens_BxTxKxC.shape
    grid_h, grid_w = (int(n) for n in video_grid_hw)
    if frames > cfg.max_frames:
      raise ValueError(f"{frames} frames exceed ModelConfig.max_frames={cfg.max_frames}")
    if grid_h * grid_w != num_tokens:
      raise ValueError(f"video_grid_hw={video_grid_hw} does not hold the {num_tokens} tokens per frame")
    theta_FxD = self.param("temporal_embedding", nn.initializers.normal(0.02), (cfg.max_frames, cfg.width))
    z_BxTxJxD = h_BxJxD[:, None, :, :] + theta_FxD[None, :frames, None, :]

    visual_BxTxKxD = nn.Dense(cfg.width, dtype=cfg.compute_dtype, name="video_in")(video_tokens_BxTxKxC)
    pos_TxKxD = VisualPositionEncoding(cfg.width, cfg.visual_pos_dim, name="visual_pos")(frames, (grid_h, grid_w))
    visual_BxTxKxD = visual_BxTxKxD + pos_TxKxD[None].astype(visual_BxTxKxD.dtype)

    for index in range(cfg.num_motion_blocks):
      z_BxTxJxD = MotionBlock(cfg, name=f"block{index}")(z_BxTxJxD, visual_BxTxKxD, deterministic=deterministic,
                                                         masked=masked)
    return nn.LayerNorm(dtype=cfg.compute_dtype, name="norm_out")(z_BxTxJxD)
