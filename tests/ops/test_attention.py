"""Attention against a brute-force numpy softmax attention, with and without masks, and finite differences."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from blarm_jax.ops import attention


def _numpy_attention(q, k, v, mask=None):
  """Per batch element and head: softmax over keys of q.k / sqrt(d), masked logits set to -inf."""
  lead = q.shape[:-3]
  num_q, num_heads, dim = q.shape[-3:]
  num_k = k.shape[-3]
  if mask is None:
    mask = np.ones((num_heads, num_q, num_k), bool)
  mask = np.broadcast_to(mask, (*lead, num_heads, num_q, num_k))
  out = np.zeros(q.shape)
  for idx in np.ndindex(lead):
    for h in range(num_heads):
      for i in range(num_q):
        logits = np.array([q[idx][i, h] @ k[idx][j, h] / np.sqrt(dim) for j in range(num_k)])
        logits = np.where(mask[idx][h, i], logits, -np.inf)
        p = np.exp(logits - logits.max())
        p /= p.sum()
        out[idx][i, h] = sum(p[j] * v[idx][j, h] for j in range(num_k))
  return out


def _qkv(lead, num_q, num_k, heads, dim, seed):
  rng = np.random.default_rng(seed)
  return (rng.normal(size=(*lead, num_q, heads, dim)), rng.normal(size=(*lead, num_k, heads, dim)),
          rng.normal(size=(*lead, num_k, heads, dim)))


_attend = jax.jit(attention.dot_product_attention)


def test_matches_brute_force_without_mask():
  q, k, v = _qkv((2, 3), 4, 5, 2, 8, seed=0)
  out = _attend(*(jnp.asarray(a, jnp.float32) for a in (q, k, v)))
  assert out.shape == (2, 3, 4, 2, 8)
  np.testing.assert_allclose(out, _numpy_attention(q, k, v), atol=2e-5)


@pytest.mark.parametrize("mask_shape", [(4, 5), (2, 4, 5), (2, 1, 2, 4, 5), (3, 1, 1, 5)])
def test_matches_brute_force_with_broadcast_masks(mask_shape):
  q, k, v = _qkv((2, 3), 4, 5, 2, 8, seed=1)
  mask = np.random.default_rng(2).uniform(size=mask_shape) < 0.6
  mask[..., 0] = True  # every query keeps at least one key
  out = _attend(*(jnp.asarray(a, jnp.float32) for a in (q, k, v)), jnp.asarray(mask))
  np.testing.assert_allclose(out, _numpy_attention(q, k, v, mask), atol=2e-5)


def test_no_leading_axes_and_fully_masked_query():
  q, k, v = _qkv((), 3, 4, 2, 4, seed=3)
  mask = np.ones((2, 3, 4), bool)
  mask[:, 1] = False  # query 1 sees nothing: it gets the plain mean of the values
  out = np.asarray(_attend(*(jnp.asarray(a, jnp.float32) for a in (q, k, v)), jnp.asarray(mask)))
  np.testing.assert_allclose(out[1], v.mean(axis=0), atol=2e-5)
  np.testing.assert_allclose(out[[0, 2]], _numpy_attention(q, k, v)[[0, 2]], atol=2e-5)


def test_keeps_the_input_dtype():
  q, k, v = _qkv((2,), 4, 4, 2, 8, seed=4)
  out = _attend(*(jnp.asarray(a, jnp.bfloat16) for a in (q, k, v)))
  assert out.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(out, np.float32), _numpy_attention(q, k, v), atol=5e-2)


def test_split_and_merge_heads():
  x = np.arange(2 * 3 * 12, dtype=np.float32).reshape(2, 3, 12)
  split = np.asarray(attention.split_heads(jnp.asarray(x), 4))
  assert split.shape == (2, 3, 4, 3)
  for h in range(4):  # head h is the h-th block of 3 consecutive channels
    np.testing.assert_array_equal(split[..., h, :], x[..., 3 * h:3 * h + 3])
  np.testing.assert_array_equal(attention.merge_heads(jnp.asarray(split)), x)
  with pytest.raises(ValueError, match="divisible"):
    attention.split_heads(jnp.asarray(x), 5)


def test_gradients_match_finite_differences():
  q, k, v = _qkv((2,), 3, 4, 2, 4, seed=5)
  mask = np.random.default_rng(6).uniform(size=(2, 3, 4)) < 0.7
  mask[..., 0] = True
  with jax.enable_x64(True):
    fn = jax.jit(functools.partial(attention.dot_product_attention, mask=jnp.asarray(mask)))
    # jax.nn.dot_product_attention takes the softmax in float32 even for float64 inputs: a wider step and
    # tolerance keep the float32 rounding (~1e-7 / eps) out of the comparison.
    check_grads(fn, tuple(jnp.asarray(a) for a in (q, k, v)), order=1, modes=("rev",), eps=1e-3, atol=2e-3,
                rtol=2e-3)
