"""Attention blocks against a brute-force numpy transformer."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from blarm_jax.model import layers
from model_testing import fast_jit, random_params


def _np_layernorm(x, p, eps=1e-6):
  mean = x.mean(-1, keepdims=True)
  var = ((x - mean) ** 2).mean(-1, keepdims=True)
  return (x - mean) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _np_dense(x, p):
  bias = np.asarray(p["bias"]) if "bias" in p else 0.0  # keys have no bias
  return x @ np.asarray(p["kernel"]) + bias


def _np_attention(xq, xkv, p, num_heads, mask=None):
  """Loops over batch and heads; softmax(q k^T / sqrt(d)) v."""
  q, k, v = (_np_dense(x, p[n]) for x, n in ((xq, "query"), (xkv, "key"), (xkv, "value")))
  batch, length, inner = q.shape
  d = inner // num_heads
  out = np.zeros_like(q)
  for b in range(batch):
    for h in range(num_heads):
      sl = slice(h * d, (h + 1) * d)
      logits = q[b, :, sl] @ k[b, :, sl].T / np.sqrt(d)
      if mask is not None:
        logits = np.where(mask, logits, -np.inf)
      w = np.exp(logits - logits.max(-1, keepdims=True))
      w /= w.sum(-1, keepdims=True)
      out[b, :, sl] = w @ v[b, :, sl]
  return _np_dense(out, p["out"])


def _np_mlp(x, p):
  h = _np_dense(x, p["fc1"])
  h = 0.5 * h * (1 + np.tanh(np.sqrt(2 / np.pi) * (h + 0.044715 * h ** 3)))  # flax's default (tanh) GELU
  return _np_dense(h, p["fc2"])


def _params64(params):
  import jax
  return jax.tree.map(lambda a: np.asarray(a, np.float64), params)


def test_cross_attention_block_matches_numpy():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, 5, 16)).astype(np.float32)
  ctx = rng.normal(size=(2, 7, 12)).astype(np.float32)
  mask = rng.random((5, 7)) < 0.7
  mask[:, 0] = True  # every query keeps a key
  block = layers.CrossAttentionBlock(num_heads=4, head_dim=4, mlp_dim=24)
  variables = random_params(block, x, ctx, seed=1)
  got = fast_jit(block.apply)(variables, jnp.asarray(x), jnp.asarray(ctx), jnp.asarray(mask)[None, None])
  p = _params64(variables["params"])
  x64, c64 = x.astype(np.float64), ctx.astype(np.float64)
  h = x64 + _np_attention(_np_layernorm(x64, p["norm_q"]), _np_layernorm(c64, p["norm_kv"]), p["attn"], 4, mask)
  want = h + _np_mlp(_np_layernorm(h, p["norm_mlp"]), p["mlp"])
  np.testing.assert_allclose(np.asarray(got), want, rtol=2e-4, atol=2e-4)


def test_self_attention_block_matches_numpy_and_respects_leading_axes():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(2, 3, 6, 16)).astype(np.float32)  # two leading axes
  block = layers.SelfAttentionBlock(num_heads=2, head_dim=8)
  variables = random_params(block, x, seed=2)
  got = np.asarray(fast_jit(block.apply)(variables, jnp.asarray(x)))
  p = _params64(variables["params"])
  x64 = x.reshape(6, 6, 16).astype(np.float64)
  hx = _np_layernorm(x64, p["norm"])
  want = (x64 + _np_attention(hx, hx, p["attn"], 2)).reshape(x.shape)
  np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
  assert "mlp" not in variables["params"]  # mlp_dim=0 means attention only


def test_cross_attention_reads_only_its_own_leading_index():
  # Leading (B, T) axes: frame t's queries see only frame t's tokens (the motion encoder relies on it).
  rng = np.random.default_rng(2)
  x = rng.normal(size=(1, 3, 4, 8)).astype(np.float32)
  ctx = rng.normal(size=(1, 3, 5, 8)).astype(np.float32)
  block = layers.CrossAttentionBlock(num_heads=2, head_dim=4, mlp_dim=8)
  variables = random_params(block, x, ctx, seed=3)
  apply = fast_jit(block.apply)
  base = np.asarray(apply(variables, x, ctx))
  ctx2 = ctx.copy()
  ctx2[:, 2] = rng.normal(size=ctx2[:, 2].shape)  # (a constant shift would vanish in the LayerNorm)
  moved = np.asarray(apply(variables, x, ctx2))
  np.testing.assert_allclose(moved[:, :2], base[:, :2], rtol=1e-6, atol=1e-6)
  assert np.abs(moved[:, 2] - base[:, 2]).max() > 1e-3


def test_zero_init_mlp_outputs_zero():
  import jax
  mlp = layers.Mlp(hidden_dim=8, out_dim=3, zero_init_output=True)
  x = jnp.ones((4, 5))
  variables = mlp.init(jax.random.PRNGKey(0), x)
  assert np.all(np.asarray(mlp.apply(variables, x)) == 0.0)
  assert np.abs(np.asarray(variables["params"]["fc1"]["kernel"])).max() > 0
