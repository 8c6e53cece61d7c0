"""The whole network: shapes, simplex weights, rigid single component, permutations, encode/skin, jit."""

from __future__ import annotations

import functools
import json
import pathlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blarm_jax.model.blarm import BLARM, Prediction
from blarm_jax.model.config import ModelConfig
from model_testing import fast_jit, random_like

GRID = (2, 3)
CFG = ModelConfig.tiny(num_motion_blocks=1, skin_query_chunk=16)
RESULTS = pathlib.Path(__file__).resolve().parents[2] / "experiments" / "results" / "model_speed.json"


def make_inputs(batch=2, frames=3, grid=GRID, video_dim=12, shape_tokens=10, shape_dim=7, points=40, seed=0):
  rng = np.random.default_rng(seed)
  normals = rng.normal(size=(batch, points, 3))
  normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
  arrays = dict(video=rng.normal(size=(batch, frames, grid[0] * grid[1], video_dim)),
                shape=rng.normal(size=(batch, shape_tokens, shape_dim)),
                points=rng.uniform(-0.5, 0.5, (batch, points, 3)), normals=normals)
  return {k: jnp.asarray(v.astype(np.float32)) for k, v in arrays.items()}


def _forward(model, grid, **kwargs):
  def apply(params, x):
    return model.apply(params, x["video"], grid, x["shape"], x["points"], x["normals"], **kwargs)
  return apply


@functools.lru_cache(maxsize=None)
def tiny_setup():
  """Model, inputs, random parameters and the jitted forward pass, shared by the tests.

  Random parameters (not the initializer's) make every layer, zero-initialized ones included, do something.
  The untrained network is checked end to end in test_system.py.
  """
  model = BLARM(CFG)
  x = make_inputs()
  shapes = jax.eval_shape(lambda k: model.init(k, x["video"], GRID, x["shape"], x["points"], x["normals"]),
                          jax.random.PRNGKey(0))
  return model, x, random_like(shapes, 1, scale=0.2), fast_jit(_forward(model, GRID))


def test_weights_lie_on_the_simplex():
  _, x, params, forward = tiny_setup()
  pred = forward(params, x)
  w = np.asarray(pred.weights)
  assert w.shape == (2, 40, CFG.num_components - 1)
  assert np.all(w >= 0.0)
  np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
  assert w.std(axis=1).max() > 1e-3  # the weights do depend on the point
  assert np.abs(np.asarray(pred.vertices) - np.asarray(x["points"])[:, None]).max() > 1e-2


def test_permuting_query_points_permutes_weights_and_vertices():
  _, x, moved, forward = tiny_setup()
  perm = np.random.default_rng(5).permutation(40)
  base = forward(moved, x)
  permuted = forward(moved, dict(x, points=x["points"][:, perm], normals=x["normals"][:, perm]))
  np.testing.assert_allclose(np.asarray(permuted.weights), np.asarray(base.weights)[:, perm], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(permuted.vertices), np.asarray(base.vertices)[:, :, perm], rtol=1e-5,
                             atol=1e-6)
  np.testing.assert_allclose(np.asarray(permuted.rotations), np.asarray(base.rotations), rtol=1e-5, atol=1e-6)


def test_single_non_root_component_moves_points_rigidly():
  # J - 1 = 1: every weight is 1, so x_hat = R_root (R_1 x + t_1) + t_root for every point, whatever the latents.
  cfg = ModelConfig.tiny(num_components=2, num_motion_blocks=1, skin_query_chunk=16)
  model = BLARM(cfg)
  x = make_inputs(points=9, seed=3)
  latents = jnp.asarray(np.random.default_rng(4).normal(size=(2, 3, 2, cfg.width)).astype(np.float32))
  skin = lambda p, z, x: model.apply(p, z, x["points"], x["normals"], method=BLARM.skin)  # noqa: E731
  shapes = jax.eval_shape(lambda k: model.init(k, latents, x["points"], x["normals"], method=BLARM.skin),
                          jax.random.PRNGKey(0))
  pred = fast_jit(skin)(random_like(shapes, 5), latents, x)
  rot = np.asarray(pred.rotations, np.float64)
  trans = np.asarray(pred.translations, np.float64)
  points = np.asarray(x["points"], np.float64)
  assert np.abs(rot - np.eye(3)).max() > 1e-2  # a real motion, not the identity
  want = np.zeros((2, 3, 9, 3))
  for b in range(2):
    for t in range(3):
      local = points[b] @ rot[b, t, 1].T + trans[b, t, 1]
      want[b, t] = local @ rot[b, t, 0].T + trans[b, t, 0]
  np.testing.assert_allclose(np.asarray(pred.vertices), want, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(pred.weights), 1.0, atol=1e-6)


class EncodeThenSkinTest(chex.TestCase):
  """Latents encoded once, skinning evaluated on another point set, jitted or not: same as the full call."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_skin_other_points_from_the_same_latents(self):
    model, x, moved, forward = tiny_setup()
    full = forward(moved, x)
    latents = full.latents  # what BLARM.encode returns (BLARM.__call__ is skin(encode(...)))
    subset = np.array([3, 17, 39, 0, 22])
    skin = self.variant(lambda p, z, q, n: model.apply(p, z, q, n, method=BLARM.skin))
    pred = skin(moved, latents, x["points"][:, subset], x["normals"][:, subset])
    np.testing.assert_allclose(np.asarray(pred.weights), np.asarray(full.weights)[:, subset], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pred.vertices), np.asarray(full.vertices)[:, :, subset], rtol=1e-5,
                               atol=1e-6)


@pytest.mark.parametrize("overrides,frames,points", [
    (dict(num_components=2), 1, 1),
    (dict(num_components=5, attention="full"), 4, 33),
    (dict(num_components=3, representation="vertex_offsets"), 2, 17),
    (dict(num_components=4, dtype="bfloat16", use_part_features=True), 5, 70),
])
def test_output_shapes(overrides, frames, points):
  cfg = ModelConfig.tiny(skin_query_chunk=16, **overrides)
  model = BLARM(cfg)
  x = make_inputs(batch=3, frames=frames, points=points)
  parts = jnp.zeros((3, points, cfg.part_feature_dim)) if cfg.use_part_features else None

  def run(key):
    params = model.init(key, x["video"], GRID, x["shape"], x["points"], x["normals"], parts)
    latents = model.apply(params, x["video"], GRID, x["shape"], method=BLARM.encode)
    return params, model.apply(params, x["video"], GRID, x["shape"], x["points"], x["normals"], parts), latents

  params, pred, latents = jax.eval_shape(run, jax.random.PRNGKey(0))
  assert latents.shape == pred.latents.shape
  J, D = cfg.num_components, cfg.width
  assert isinstance(pred, Prediction)
  assert pred.vertices.shape == (3, frames, points, 3) and pred.vertices.dtype == jnp.float32
  assert pred.latents.shape == (3, frames, J, D)
  if cfg.representation == "lbs":
    assert pred.rotations.shape == (3, frames, J, 3, 3)
    assert pred.translations.shape == (3, frames, J, 3)
    assert pred.weights.shape == (3, points, J - 1) and pred.weights.dtype == jnp.float32
  assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params))


def _paper_shapes():
  cfg = ModelConfig.paper()
  model = BLARM(cfg)
  video = jax.ShapeDtypeStruct((1, 16, 1024, 1024), jnp.float32)
  shape = jax.ShapeDtypeStruct((1, 2048, 64), jnp.float32)
  points = jax.ShapeDtypeStruct((1, 10000, 3), jnp.float32)
  return cfg, jax.eval_shape(lambda k, v, s, p: model.init(k, v, (32, 32), s, p, p), jax.random.PRNGKey(0),
                             video, shape, points)


def test_paper_size_network_builds():
  cfg, shapes = _paper_shapes()
  p = shapes["params"]
  blocks = [k for k in p["motion"] if k.startswith("block")]
  assert len(blocks) == 16 and cfg.num_components == 32 and cfg.width == 512
  assert p["motion"]["block0"]["visual"]["attn"]["key"]["kernel"].shape == (512, 512)
  assert p["motion"]["video_in"]["kernel"].shape == (1024, 512)
  assert p["motion"]["temporal_embedding"].shape == (16, 512)
  assert p["geometry"]["queries"].shape == (32, 512)
  assert p["skinning_head"]["points"]["logits"]["fc2"]["kernel"].shape == (512, 31)
  count = sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(shapes))
  # Each motion block: 3 attentions (4 D x D + biases) and 3 + 1 LayerNorm pairs of the sub-blocks + the
  # cross-attention's key/value norm, plus an MLP (D x 4D x D). That alone bounds the count from below.
  d = 512
  per_block = 3 * (4 * d * d + 4 * d) + (2 * d * 4 * d + 5 * d) + 2 * d * 5
  assert count > 16 * per_block
  if not RESULTS.exists():
    pytest.skip(f"{RESULTS} not written yet (python experiments/bench/model_speed.py)")
  report = json.loads(RESULTS.read_text())
  assert report["paper"]["param_count"] == count
