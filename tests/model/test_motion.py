"""Motion encoder: factorized attention equals masked full attention; positional encoding; equivariance."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blarm_jax.model import layers, motion
from blarm_jax.model.config import ModelConfig
from model_testing import fast_jit, random_params

CFG = ModelConfig.tiny(dropout=0.0)


def test_masks_match_brute_force():
  frames, latents = 3, 4
  spatial = motion.spatial_attention_mask(frames, latents)
  temporal = motion.temporal_attention_mask(frames, latents)
  for a in range(frames * latents):
    for b in range(frames * latents):
      (ta, ia), (tb, ib) = divmod(a, latents), divmod(b, latents)
      assert spatial[a, b] == (ta == tb)
      assert temporal[a, b] == (ia == ib)


def test_factorized_block_equals_full_attention_with_block_masks():
  rng = np.random.default_rng(0)
  z = jnp.asarray(rng.normal(size=(2, 3, 4, CFG.width)).astype(np.float32))
  visual = jnp.asarray(rng.normal(size=(2, 3, 5, CFG.width)).astype(np.float32))
  block = motion.MotionBlock(CFG)
  variables = random_params(block, z, visual, seed=1)
  factorized = fast_jit(lambda v, z, x: block.apply(v, z, x, masked=False))(variables, z, visual)
  masked = fast_jit(lambda v, z, x: block.apply(v, z, x, masked=True))(variables, z, visual)
  np.testing.assert_allclose(np.asarray(factorized), np.asarray(masked), rtol=1e-5, atol=1e-5)
  # Without the masks the same parameters give something else: the masks are what makes them equal.
  unmasked = fast_jit(_UnmaskedPair(CFG).apply)(variables, z, visual)
  assert np.abs(np.asarray(unmasked) - np.asarray(factorized)).max() > 1e-3


class _UnmaskedPair(nn.Module):
  """The block's sub-blocks (same parameter names) with spatial and temporal attention over all T*J tokens."""

  config: ModelConfig

  @nn.compact
  def __call__(self, z, visual):
    cfg = self.config
    common = dict(num_heads=cfg.num_heads, head_dim=cfg.head_dim)
    z = layers.CrossAttentionBlock(**common, name="visual")(z, visual)
    flat = z.reshape(z.shape[0], -1, z.shape[-1])
    flat = layers.SelfAttentionBlock(**common, name="spatial")(flat)
    flat = layers.SelfAttentionBlock(**common, name="temporal")(flat)
    return layers.MlpBlock(cfg.mlp_dim, name="mlp")(flat.reshape(z.shape))


def _np_sinusoid(pos, dim, max_period=10000.0):
  half = dim // 2
  freqs = np.exp(-np.log(max_period) * np.arange(half) / half)
  args = pos[:, None] * freqs[None]
  return np.concatenate([np.sin(args), np.cos(args)], axis=-1)


def test_visual_position_encoding_is_projection_of_concatenated_sinusoids():
  enc = motion.VisualPositionEncoding(width=12, pos_dim=6)
  variables = random_params(enc, 3, (2, 4), seed=2)
  got = np.asarray(enc.apply(variables, 3, (2, 4)))
  p = variables["params"]
  kernel = np.concatenate([p["frame"]["kernel"], p["row"]["kernel"], p["col"]["kernel"]], axis=0)
  want = np.zeros((3, 8, 12))
  for t in range(3):
    for k in range(8):
      row, col = divmod(k, 4)  # row-major patch order
      feats = np.concatenate([_np_sinusoid(np.array([t]), 6)[0], _np_sinusoid(np.array([row]), 6)[0],
                              _np_sinusoid(np.array([col]), 6)[0]])
      want[t, k] = feats @ kernel + p["col"]["bias"]
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("attention", ["factorized", "full"])
def test_encoder_is_equivariant_to_permuting_latents(attention):
  # Latent identity comes only from h: permuting the J input latents permutes the J output latents.
  cfg = ModelConfig.tiny(dropout=0.0, attention=attention, num_motion_blocks=1)
  rng = np.random.default_rng(3)
  h = jnp.asarray(rng.normal(size=(2, cfg.num_components, cfg.width)).astype(np.float32))
  video = jnp.asarray(rng.normal(size=(2, 3, 6, 5)).astype(np.float32))
  enc = motion.MotionEncoder(cfg)
  variables = random_params(enc, h, video, (2, 3), seed=4)
  apply = fast_jit(lambda v, h, x: enc.apply(v, h, x, (2, 3)))
  perm = np.array([2, 0, 3, 1])
  base = np.asarray(apply(variables, h, video))
  permuted = np.asarray(apply(variables, h[:, perm], video))
  np.testing.assert_allclose(permuted, base[:, :, perm], rtol=1e-5, atol=1e-5)
  assert base.shape == (2, 3, cfg.num_components, cfg.width)


def test_encoder_rejects_bad_frame_counts_and_grids():
  cfg = ModelConfig.tiny(max_frames=2)
  enc = motion.MotionEncoder(cfg)
  h = jnp.zeros((1, cfg.num_components, cfg.width))
  with pytest.raises(ValueError, match="max_frames"):
    jax.eval_shape(lambda: enc.init(jax.random.PRNGKey(0), h, jnp.zeros((1, 3, 6, 5)), (2, 3)))
  with pytest.raises(ValueError, match="video_grid_hw"):
    jax.eval_shape(lambda: enc.init(jax.random.PRNGKey(0), h, jnp.zeros((1, 2, 6, 5)), (2, 2)))
