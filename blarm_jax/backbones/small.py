"""Small trainable encoders for runs without pretrained weights: a patch ViT for frames, a perceiver for points.

Both follow the interfaces of `backbones.video.VideoEncoder` and `backbones.shape.ShapeEncoder`, so they stand in
for the frozen DINOv3 and TripoSG encoders; they are sized to train on a CPU.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from blarm_jax.backbones.video import VideoFeatures
from blarm_jax.model.layers import CrossAttentionBlock, SelfAttentionBlock
from blarm_jax.ops import encoding

# ImageNet statistics, the normalization most image backbones (DINOv3 among them) expect.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


def patchify(images_NxHxWxC: jax.Array, patch_size: int) -> tuple[jax.Array, tuple[int, int]]:
  """Images (...,H,W,C) -> non-overlapping patches (..., h*w, p*p*C) in row-major patch order, and (h, w).

  A patch is flattened as (row within patch, column within patch, channel).
  """
  *lead, height, width, channels = images_NxHxWxC.shape
  if height % patch_size or width % patch_size:
    raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {patch_size}")
  grid_h, grid_w = height // patch_size, width // patch_size
  x = images_NxHxWxC.reshape(*lead, grid_h, patch_size, grid_w, patch_size, channels)
  x = jnp.moveaxis(x, -4, -3)  # (..., h, w, p, p, C)
  return x.reshape(*lead, grid_h * grid_w, patch_size * patch_size * channels), (grid_h, grid_w)


def grid_position_embedding(grid_hw: tuple[int, int], dim: int) -> jax.Array:
  """(h*w, dim) fixed 2-D sinusoidal embedding: the first half encodes the patch row, the second the column."""
  grid_h, grid_w = grid_hw
  half = dim // 2
  rows_HxE = encoding.sinusoidal_embedding(jnp.arange(grid_h, dtype=jnp.float32), half)
  cols_WxE = encoding.sinusoidal_embedding(jnp.arange(grid_w, dtype=jnp.float32), dim - half)
  rows_HxWxE = jnp.broadcast_to(rows_HxE[:, None, :], (grid_h, grid_w, half))
  cols_HxWxE = jnp.broadcast_to(cols_WxE[None, :, :], (grid_h, grid_w, dim - half))
  return jnp.concatenate([rows_HxWxE, cols_HxWxE], axis=-1).reshape(grid_h * grid_w, dim)


def _check_heads(embed_dim: int, num_heads: int) -> None:
  if embed_dim % num_heads or embed_dim % 2:
    raise ValueError(f"embed_dim={embed_dim} must be even and divisible by num_heads={num_heads}")


class SmallPatchViT(nn.Module):
  """Frames (B,T,H,W,3) in [0, 255] -> VideoFeatures (B,T,(H/p)*(W/p),embed_dim), each frame on its own.

  Image normalization (ImageNet mean/std) -> patchify -> linear patch embedding + fixed 2-D sinusoidal position
  -> `depth` pre-norm transformer blocks -> LayerNorm.

  With `frame_difference`, each pixel also carries its change since the clip's first frame (normalized frame t
  minus normalized frame 0, three more channels before patchifying): a direct motion cue for an encoder too small
  to learn one from appearance alone in a CPU-sized training run. Frame 0 then carries zeros in those channels,
  and the tokens of a frame depend on the clip's first frame as well as on its own.
  """

  embed_dim: int = 128
  patch_size: int = 16
  depth: int = 2
  num_heads: int = 4
  mlp_ratio: float = 4.0
  frame_difference: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, frames_BxTxHxWx3: jax.Array) -> VideoFeatures:
    _check_heads(self.embed_dim, self.num_heads)
    if frames_BxTxHxWx3.ndim != 5 or frames_BxTxHxWx3.shape[-1] != 3:
      raise ValueError(f"expected frames (B,T,H,W,3), got {frames_BxTxHxWx3.shape}")
    shape5 = (1, 1, 1, 1, 3)
    mean = jnp.asarray(IMAGE_MEAN, jnp.float32).reshape(shape5)
    std = jnp.asarray(IMAGE_STD, jnp.float32).reshape(shape5)
    images = (frames_BxTxHxWx3.astype(jnp.float32) / 255.0 - mean) / std
    if self.frame_difference:
      images = jnp.concatenate([images, images - images[:, :1]], axis=-1)
    patches_BxTxKxP, grid_hw = patchify(images, self.patch_size)
    tokens = nn.Dense(self.embed_dim, dtype=self.dtype, name="patch_embed")(patches_BxTxKxP)
    tokens = tokens + grid_position_embedding(grid_hw, self.embed_dim)[None, None].astype(tokens.dtype)
    mlp_dim = int(round(self.embed_dim * self.mlp_ratio))
    for index in range(self.depth):
      tokens = SelfAttentionBlock(self.num_heads, self.embed_dim // self.num_heads, mlp_dim=mlp_dim,
                                  dtype=self.dtype, name=f"block{index}")(tokens)
    return VideoFeatures(nn.LayerNorm(dtype=self.dtype, name="norm_out")(tokens), grid_hw)


class SmallPointPerceiver(nn.Module):
  """Points (B,N,3) + normals (B,N,3) -> shape tokens (B,num_latents,embed_dim).

  Per point [frequency encoding of the position, normal] -> linear; `num_latents` learned latents cross-attend to
  all points, then `depth` self-attention blocks and a LayerNorm. Attention pools over the points, so the output
  does not depend on their order.
  """

  embed_dim: int = 128
  num_latents: int = 64
  depth: int = 2
  num_heads: int = 4
  num_freqs: int = 8
  mlp_ratio: float = 4.0
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, points_BxNx3: jax.Array, normals_BxNx3: jax.Array) -> jax.Array:
    _check_heads(self.embed_dim, self.num_heads)
    if points_BxNx3.ndim != 3 or points_BxNx3.shape != normals_BxNx3.shape or points_BxNx3.shape[-1] != 3:
      raise ValueError(f"expected points and normals (B,N,3), got {points_BxNx3.shape} and {normals_BxNx3.shape}")
    points_BxNx3 = points_BxNx3.astype(jnp.float32)
    features = jnp.concatenate([encoding.frequency_encoding(points_BxNx3, self.num_freqs),
                                normals_BxNx3.astype(jnp.float32)], axis=-1)
    tokens_BxNxD = nn.Dense(self.embed_dim, dtype=self.dtype, name="point_in")(features)
    latents_MxD = self.param("latents", nn.initializers.normal(0.02), (self.num_latents, self.embed_dim))
    batch = points_BxNx3.shape[0]
    x_BxMxD = jnp.broadcast_to(latents_MxD[None], (batch, self.num_latents, self.embed_dim))
    head_dim = self.embed_dim // self.num_heads
    mlp_dim = int(round(self.embed_dim * self.mlp_ratio))
    x_BxMxD = CrossAttentionBlock(self.num_heads, head_dim, mlp_dim=mlp_dim, dtype=self.dtype, name="cross")(
        x_BxMxD, tokens_BxNxD)
    for index in range(self.depth):
      x_BxMxD = SelfAttentionBlock(self.num_heads, head_dim, mlp_dim=mlp_dim, dtype=self.dtype,
                                   name=f"block{index}")(x_BxMxD)
    return nn.LayerNorm(dtype=self.dtype, name="norm_out")(x_BxMxD)
