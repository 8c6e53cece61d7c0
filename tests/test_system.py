"""BLARMSystem: encoders wired to the network, cached-feature bypass, frozen encoders get no gradient."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blarm_jax.backbones.small import SmallPatchViT, SmallPointPerceiver
from blarm_jax.model.config import ModelConfig
from blarm_jax.system import BLARMSystem, SystemConfig, build_system
from model_testing import fast_jit, perturb

CFG = SystemConfig(model=ModelConfig.tiny(num_motion_blocks=1, skin_query_chunk=16), video_width=16, video_depth=1,
                   video_heads=2, patch_size=8, shape_width=16, shape_depth=1, shape_heads=2, shape_num_latents=6,
                   image_size=16, num_points=24)


def _inputs(seed=0):
  rng = np.random.default_rng(seed)
  normals = rng.normal(size=(2, 24, 3))
  normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
  return dict(frames=jnp.asarray(rng.integers(0, 256, (2, 3, 16, 16, 3), dtype=np.uint8)),
              points=jnp.asarray(rng.uniform(-0.5, 0.5, (2, 24, 3)).astype(np.float32)),
              normals=jnp.asarray(normals.astype(np.float32)))


@functools.lru_cache(maxsize=None)
def _setup():
  """A system with a trainable video encoder and a frozen shape encoder, its initial and perturbed parameters."""
  system = build_system(dataclasses.replace(CFG, freeze_shape=True))
  x = _inputs()
  params = fast_jit(lambda k, x: system.init(k, **x))(jax.random.PRNGKey(0), x)
  return system, x, params, perturb(params, 1, scale=0.2), fast_jit(lambda params, x: system.apply(params, **x))


def test_untrained_system_leaves_the_points_in_place():
  _, x, params, _, forward = _setup()
  pred = forward(params, x)
  np.testing.assert_allclose(np.asarray(pred.vertices), np.broadcast_to(x["points"][:, None], pred.vertices.shape),
                             atol=1e-6)
  np.testing.assert_allclose(np.asarray(pred.rotations), np.broadcast_to(np.eye(3), pred.rotations.shape), atol=1e-7)
  assert np.all(np.asarray(pred.translations) == 0.0)
  np.testing.assert_allclose(np.asarray(pred.weights).sum(-1), 1.0, atol=1e-5)


def test_system_equals_network_on_encoder_tokens_and_cached_tokens_bypass_the_encoders():
  system, x, _, params, forward = _setup()
  p = params["params"]
  pred = forward(params, x)
  vit = SmallPatchViT(embed_dim=16, patch_size=8, depth=1, num_heads=2)
  perceiver = SmallPointPerceiver(embed_dim=16, num_latents=6, depth=1, num_heads=2)
  features = fast_jit(vit.apply)({"params": p["video_encoder"]}, x["frames"])
  shape_tokens = fast_jit(perceiver.apply)({"params": p["shape_encoder"]}, x["points"], x["normals"])
  assert features.grid_hw == (2, 2) and features.tokens.shape == (2, 3, 4, 16)
  assert shape_tokens.shape == (2, 6, 16)
  # No encoder parameters are needed when the tokens are given.
  cached = fast_jit(lambda params, x, v, s: system.apply(params, points=x["points"], normals=x["normals"],
                                                          video_tokens=v, shape_tokens=s))(
      {"params": {"network": p["network"]}}, x, features.tokens, shape_tokens)
  for got, want in ((cached.vertices, pred.vertices), (cached.weights, pred.weights),
                    (cached.rotations, pred.rotations)):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
  assert pred.vertices.shape == (2, 3, 24, 3) and pred.weights.shape == (2, 24, CFG.model.num_components - 1)
  assert np.abs(np.asarray(pred.vertices) - np.asarray(x["points"])[:, None]).max() > 1e-2


def test_gradients_reach_every_trainable_parameter_and_skip_the_frozen_encoder():
  # Perturbed parameters: zero-initialized last layers would otherwise block the gradient by construction.
  system, x, _, params, _ = _setup()
  target = jnp.asarray(np.random.default_rng(2).normal(size=(2, 3, 24, 3)).astype(np.float32))
  loss = lambda params: jnp.sum(system.apply(params, **x).vertices * target)  # noqa: E731
  grads = fast_jit(jax.grad(loss))(params)["params"]
  chex.assert_tree_all_finite(grads)
  mask = system.trainable_mask(params["params"])
  flat_grads = jax.tree_util.tree_flatten_with_path(grads)[0]
  flat_mask = jax.tree.leaves(mask)
  dead = [jax.tree_util.keystr(path) for (path, g), trainable in zip(flat_grads, flat_mask)
          if trainable and not np.any(np.asarray(g) != 0.0)]
  assert not dead, f"no gradient reaches {dead}"
  assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["shape_encoder"]))
  assert not any(jax.tree.leaves(mask["shape_encoder"]))
  assert all(jax.tree.leaves(mask["video_encoder"])) and all(jax.tree.leaves(mask["network"]))


def test_precomputed_system_has_no_encoders_and_uses_the_config_grid():
  cfg = dataclasses.replace(CFG, video_encoder="precomputed", shape_encoder="precomputed", image_size=24)
  system = build_system(cfg)
  assert isinstance(system, BLARMSystem) and system.video_encoder is None and system.shape_encoder is None
  x = _inputs()
  video_tokens = jnp.zeros((2, 3, 9, 5))  # the (3, 3) grid of a 24-pixel image in 8-pixel patches
  shape_tokens = jnp.zeros((2, 4, 7))
  params, pred = jax.eval_shape(lambda k: _init_and_apply(system, k, x, video_tokens, shape_tokens),
                                jax.random.PRNGKey(0))
  assert set(params["params"]) == {"network"}
  assert pred.vertices.shape == (2, 3, 24, 3)
  with pytest.raises(ValueError, match="no video encoder"):
    jax.eval_shape(lambda k: system.init(k, **x, shape_tokens=shape_tokens), jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="does not hold"):
    jax.eval_shape(lambda k: system.init(k, **x, video_tokens=video_tokens[:, :, :4], shape_tokens=shape_tokens),
                   jax.random.PRNGKey(0))


def _init_and_apply(system, key, x, video_tokens, shape_tokens):
  kwargs = dict(points=x["points"], normals=x["normals"], video_tokens=video_tokens, shape_tokens=shape_tokens)
  params = system.init(key, **kwargs)
  return params, system.apply(params, **kwargs)


@pytest.mark.parametrize("field,value", [("image_size", 20), ("video_width", 15), ("shape_heads", 0),
                                         ("video_encoder", "vit"), ("num_points", 0)])
def test_system_config_validate_names_the_bad_field(field, value):
  with pytest.raises(ValueError, match=f"SystemConfig.{field}="):
    dataclasses.replace(CFG, **{field: value}).validate()
  with pytest.raises(ValueError, match="ModelConfig.width"):
    dataclasses.replace(CFG, model=dataclasses.replace(CFG.model, width=0)).validate()


@pytest.mark.parametrize("difference,channels", [(False, 3), (True, 6)])
def test_frame_difference_option_reaches_the_small_encoder(difference, channels):
  system = build_system(dataclasses.replace(CFG, video_frame_difference=difference))
  assert system.video_encoder.frame_difference == difference
  shapes = jax.eval_shape(lambda k: system.init(k, **_inputs()), jax.random.PRNGKey(0))
  assert shapes["params"]["video_encoder"]["patch_embed"]["kernel"].shape == (8 * 8 * channels, 16)
