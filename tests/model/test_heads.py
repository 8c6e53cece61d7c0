"""Rigid, skinning and offset heads: identity at init, softmax weights, chunking does not change results."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blarm_jax.model import heads
from blarm_jax.model.config import ModelConfig
from model_testing import fast_jit, perturb, random_params

CFG = ModelConfig.tiny(dropout=0.0, skin_query_chunk=7)


def _points(num, seed=0):
  rng = np.random.default_rng(seed)
  points = rng.uniform(-0.5, 0.5, (2, num, 3)).astype(np.float32)
  normals = rng.normal(size=(2, num, 3)).astype(np.float32)
  normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
  return jnp.asarray(points), jnp.asarray(normals)


def test_rigid_head_starts_at_identity_and_stays_rigid():
  head = heads.RigidHead(CFG)
  z = jnp.asarray(np.random.default_rng(0).normal(size=(2, 3, 4, CFG.width)).astype(np.float32))
  variables = fast_jit(head.init)(jax.random.PRNGKey(0), z)
  apply = fast_jit(head.apply)
  rot, trans = apply(variables, z)
  np.testing.assert_allclose(np.asarray(rot), np.broadcast_to(np.eye(3), (2, 3, 4, 3, 3)), atol=1e-7)
  assert np.all(np.asarray(trans) == 0.0)
  rot, trans = apply(perturb(variables, 1), z)
  rot = np.asarray(rot, np.float64)
  np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
  np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
  assert np.abs(rot - np.eye(3)).max() > 1e-2 and np.abs(np.asarray(trans)).max() > 1e-2


def test_skinning_weights_are_tempered_softmax_and_chunking_changes_nothing():
  cfg = dataclasses.replace(CFG, skinning_temperature=0.5)
  points, normals = _points(20)  # 20 points in chunks of 7: three chunks, the last one padded
  latents = jnp.asarray(np.random.default_rng(1).normal(size=(2, cfg.num_components, cfg.width)).astype(np.float32))
  head = heads.SkinningHead(cfg)
  variables = random_params(head, points, normals, latents, seed=2)
  weights, logits = fast_jit(head.apply)(variables, points, normals, latents)
  logits = np.asarray(logits, np.float64)
  e = np.exp((logits - logits.max(-1, keepdims=True)) / 0.5)
  np.testing.assert_allclose(np.asarray(weights), e / e.sum(-1, keepdims=True), rtol=1e-5, atol=1e-6)
  assert weights.shape == (2, 20, cfg.num_components - 1)
  whole = heads.SkinningHead(dataclasses.replace(cfg, skin_query_chunk=1000))
  weights_whole, _ = fast_jit(whole.apply)(variables, points, normals, latents)
  np.testing.assert_allclose(np.asarray(weights_whole), np.asarray(weights), rtol=1e-5, atol=1e-6)
  # One point alone gets the same weights as inside the batch of points: points do not interact.
  single, _ = fast_jit(whole.apply)(variables, points[:, 13:14], normals[:, 13:14], latents)
  np.testing.assert_allclose(np.asarray(single)[:, 0], np.asarray(weights)[:, 13], rtol=1e-5, atol=1e-6)


def test_part_features_enter_the_weights_and_are_checked():
  cfg = dataclasses.replace(CFG, use_part_features=True, part_feature_dim=5)
  points, normals = _points(6)
  parts = jnp.asarray(np.random.default_rng(3).normal(size=(2, 6, 5)).astype(np.float32))
  latents = jnp.asarray(np.random.default_rng(4).normal(size=(2, cfg.num_components, cfg.width)).astype(np.float32))
  head = heads.SkinningHead(cfg)
  variables = random_params(head, points, normals, latents, parts, seed=5)
  apply = fast_jit(head.apply)
  w1, _ = apply(variables, points, normals, latents, parts)
  w2, _ = apply(variables, points, normals, latents, parts[:, ::-1])
  assert np.abs(np.asarray(w1) - np.asarray(w2)).max() > 1e-4
  with pytest.raises(ValueError, match="use_part_features"):
    jax.eval_shape(lambda: head.apply(variables, points, normals, latents))
  with pytest.raises(ValueError, match="part_feature_dim"):
    jax.eval_shape(lambda: head.apply(variables, points, normals, latents, parts[..., :4]))
  plain = heads.SkinningHead(CFG)
  with pytest.raises(ValueError, match="use_part_features is off"):
    jax.eval_shape(lambda: plain.init(jax.random.PRNGKey(0), points, normals, latents, parts))


def test_offset_head_starts_at_zero_and_chunks_consistently():
  cfg = dataclasses.replace(CFG, representation="vertex_offsets")
  points, normals = _points(10)
  latents = jnp.asarray(np.random.default_rng(6).normal(size=(2, 3, cfg.num_components, cfg.width)).astype(np.float32))
  head = heads.OffsetHead(cfg)
  variables = fast_jit(head.init)(jax.random.PRNGKey(0), points, normals, latents)
  apply = fast_jit(head.apply)
  offsets = np.asarray(apply(variables, points, normals, latents))
  assert offsets.shape == (2, 3, 10, 3) and np.all(offsets == 0.0)
  moved = perturb(variables, 7)
  chunked = np.asarray(apply(moved, points, normals, latents))
  whole = np.asarray(fast_jit(heads.OffsetHead(dataclasses.replace(cfg, skin_query_chunk=64)).apply)(
      moved, points, normals, latents))
  np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-6)
  # Frame t's offsets read frame t's latents only.
  latents2 = latents.at[:, 1].set(-latents[:, 1])
  changed = np.asarray(apply(moved, points, normals, latents2))
  np.testing.assert_allclose(changed[:, [0, 2]], chunked[:, [0, 2]], rtol=1e-5, atol=1e-6)
  assert np.abs(changed[:, 1] - chunked[:, 1]).max() > 1e-4


def test_dropout_acts_only_when_not_deterministic():
  cfg = dataclasses.replace(CFG, dropout=0.5)
  points, normals = _points(20)
  latents = jnp.asarray(np.random.default_rng(8).normal(size=(2, cfg.num_components, cfg.width)).astype(np.float32))
  head = heads.SkinningHead(cfg)
  variables = random_params(head, points, normals, latents, seed=9)
  train = fast_jit(lambda v, key: head.apply(v, points, normals, latents, deterministic=False,
                                             rngs={"dropout": key})[0])
  a, b, a2 = (np.asarray(train(variables, jax.random.PRNGKey(s))) for s in (0, 1, 0))
  test = np.asarray(fast_jit(lambda v: head.apply(v, points, normals, latents)[0])(variables))
  np.testing.assert_array_equal(a, a2)
  assert np.abs(a - b).max() > 1e-4 and np.abs(a - test).max() > 1e-4
  np.testing.assert_allclose(a.sum(-1), 1.0, atol=1e-5)
  # Chunks draw their own masks: two chunks holding the same points get different weights in training.
  same = jnp.concatenate([points[:, :7]] * 2, axis=1), jnp.concatenate([normals[:, :7]] * 2, axis=1)
  w = np.asarray(fast_jit(lambda v, key: head.apply(v, *same, latents, deterministic=False,
                                                    rngs={"dropout": key})[0])(variables, jax.random.PRNGKey(3)))
  assert np.abs(w[:, :7] - w[:, 7:]).max() > 1e-4
