"""Small trainable encoders: patchify against slicing, per-frame independence, point-order invariance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blarm_jax.backbones.shape import ShapeEncoder
from blarm_jax.backbones.small import SmallPatchViT, SmallPointPerceiver, grid_position_embedding, patchify
from blarm_jax.backbones.video import VideoEncoder, VideoFeatures

FAST = {"xla_backend_optimization_level": 0}


def _random_params(module, *args, seed=0):
  shapes = jax.eval_shape(lambda k: module.init(k, *args), jax.random.PRNGKey(0))
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.3, s.shape).astype(np.float32)), shapes)


def test_patchify_equals_slicing_each_patch():
  images = np.random.default_rng(0).normal(size=(2, 12, 8, 3)).astype(np.float32)
  patches, grid = patchify(jnp.asarray(images), 4)
  assert grid == (3, 2) and patches.shape == (2, 6, 48)
  for k in range(6):
    row, col = k // 2, k % 2
    want = images[:, row * 4:(row + 1) * 4, col * 4:(col + 1) * 4, :].reshape(2, -1)
    np.testing.assert_array_equal(np.asarray(patches[:, k]), want)
  with pytest.raises(ValueError, match="multiple of the patch size"):
    patchify(jnp.zeros((1, 10, 8, 3)), 4)


def test_grid_position_embedding_separates_rows_and_columns():
  emb = np.asarray(grid_position_embedding((3, 4), 8))
  # Row half depends only on the row, column half only on the column.
  grid = emb.reshape(3, 4, 8)
  np.testing.assert_array_equal(grid[:, :, :4], np.broadcast_to(grid[:, :1, :4], (3, 4, 4)))
  np.testing.assert_array_equal(grid[:, :, 4:], np.broadcast_to(grid[:1, :, 4:], (3, 4, 4)))
  assert len({tuple(np.round(v, 6)) for v in emb}) == 12  # all positions distinct


def test_patch_vit_shapes_and_frames_are_encoded_independently():
  vit = SmallPatchViT(embed_dim=16, patch_size=8, depth=1, num_heads=2)
  assert isinstance(vit, VideoEncoder)
  frames = np.random.default_rng(1).integers(0, 256, (2, 3, 16, 24, 3), dtype=np.uint8)
  params = _random_params(vit, frames)
  apply = jax.jit(vit.apply, compiler_options=FAST)
  out = apply(params, frames)
  assert isinstance(out, VideoFeatures) and out.grid_hw == (2, 3) and out.tokens.shape == (2, 3, 6, 16)
  changed = frames.copy()
  changed[:, 1] = 255 - changed[:, 1]
  out2 = apply(params, changed)
  np.testing.assert_allclose(np.asarray(out2.tokens)[:, [0, 2]], np.asarray(out.tokens)[:, [0, 2]], atol=1e-5)
  assert np.abs(np.asarray(out2.tokens)[:, 1] - np.asarray(out.tokens)[:, 1]).max() > 1e-3


def test_patch_vit_frame_difference_channels_match_a_numpy_reference():
  # depth 0: tokens = LayerNorm(patch_embed([x_t, x_t - x_0] per patch) + position), computed here by hand.
  vit = SmallPatchViT(embed_dim=8, patch_size=4, depth=0, num_heads=2, frame_difference=True)
  frames = np.random.default_rng(3).integers(0, 256, (1, 3, 8, 4, 3), dtype=np.uint8)
  params = _random_params(vit, frames)
  kernel = np.asarray(params["params"]["patch_embed"]["kernel"], np.float64)
  assert kernel.shape == (4 * 4 * 6, 8)
  x = (frames.astype(np.float64) / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
  x = np.concatenate([x, x - x[:, :1]], axis=-1)  # (1,3,8,4,6)
  patches = np.stack([x[:, :, 0:4], x[:, :, 4:8]], axis=2).reshape(1, 3, 2, 4 * 4 * 6)
  h = patches @ kernel + np.asarray(params["params"]["patch_embed"]["bias"])
  h = h + np.asarray(grid_position_embedding((2, 1), 8))[None, None]
  mu, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
  norm = params["params"]["norm_out"]
  want = (h - mu) / np.sqrt(var + 1e-6) * np.asarray(norm["scale"]) + np.asarray(norm["bias"])
  got = np.asarray(jax.jit(vit.apply, compiler_options=FAST)(params, frames).tokens)
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
  # Frame 0's tokens do not depend on the difference half of the kernel (its differences are zero).
  zeroed = jax.tree.map(lambda a: a, params)
  zeroed["params"]["patch_embed"]["kernel"] = jnp.asarray(
      np.where(np.arange(96)[:, None] % 6 >= 3, 0.0, kernel).astype(np.float32))
  np.testing.assert_allclose(np.asarray(vit.apply(zeroed, frames).tokens)[:, 0], got[:, 0], rtol=1e-5, atol=1e-5)


def test_point_perceiver_is_invariant_to_point_order_and_trains():
  perceiver = SmallPointPerceiver(embed_dim=16, num_latents=5, depth=1, num_heads=2, num_freqs=3)
  assert isinstance(perceiver, ShapeEncoder)
  rng = np.random.default_rng(2)
  points = rng.uniform(-0.5, 0.5, (2, 30, 3)).astype(np.float32)
  normals = rng.normal(size=(2, 30, 3)).astype(np.float32)
  params = _random_params(perceiver, points, normals)
  apply = jax.jit(perceiver.apply, compiler_options=FAST)
  tokens = np.asarray(apply(params, points, normals))
  assert tokens.shape == (2, 5, 16)
  perm = rng.permutation(30)
  np.testing.assert_allclose(np.asarray(apply(params, points[:, perm], normals[:, perm])), tokens, rtol=1e-5,
                             atol=1e-5)
  moved = points.copy()
  moved[:, 7] += 0.2
  assert np.abs(np.asarray(apply(params, moved, normals)) - tokens).max() > 1e-4
  target = jnp.asarray(rng.normal(size=tokens.shape).astype(np.float32))
  grads = jax.jit(jax.grad(lambda p: jnp.sum(perceiver.apply(p, points, normals) * target)),
                  compiler_options=FAST)(params)
  dead = [jax.tree_util.keystr(path) for path, g in jax.tree_util.tree_flatten_with_path(grads)[0]
          if not np.any(np.asarray(g) != 0.0)]
  assert not dead, f"no gradient reaches {dead}"
