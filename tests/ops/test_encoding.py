"""Encodings against element-by-element numpy evaluations of their formulas, and finite differences."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from blarm_jax.ops import encoding


def _numpy_frequency_encoding(x: np.ndarray, num_freqs: int, include_input: bool, use_pi: bool) -> np.ndarray:
  """[x, sin(f_k x_d) for d, k, cos(f_k x_d) for d, k] with f_k = 2^k (times pi), dimension-major."""
  rows = []
  for point in x.reshape(-1, x.shape[-1]):
    sin, cos = [], []
    for d in range(x.shape[-1]):
      for k in range(num_freqs):
        f = 2.0**k * (math.pi if use_pi else 1.0)
        sin.append(math.sin(f * point[d]))
        cos.append(math.cos(f * point[d]))
    rows.append((list(point) if include_input else []) + sin + cos)
  return np.asarray(rows).reshape(*x.shape[:-1], -1)


@pytest.mark.parametrize("include_input,use_pi", [(True, True), (True, False), (False, True)])
def test_frequency_encoding_matches_formula(include_input, use_pi):
  x = np.random.default_rng(0).uniform(-0.5, 0.5, size=(2, 3, 3))
  fn = jax.jit(functools.partial(encoding.frequency_encoding, num_freqs=5, include_input=include_input,
                                 use_pi=use_pi))
  out = fn(jnp.asarray(x, jnp.float32))
  assert out.shape == (2, 3, 3 * (2 * 5 + int(include_input)))
  np.testing.assert_allclose(out, _numpy_frequency_encoding(x, 5, include_input, use_pi), atol=1e-5)


def test_frequency_encoding_triposg_size():
  """8 frequencies without pi and the input kept: 3 + 2 * 8 * 3 = 51 channels."""
  assert encoding.frequency_encoding(jnp.zeros((4, 3)), 8, use_pi=False).shape == (4, 51)


def _numpy_sinusoidal(p: np.ndarray, dim: int, max_period: float) -> np.ndarray:
  half = dim // 2
  out = np.zeros((*p.shape, dim))
  for idx in np.ndindex(p.shape):
    for k in range(half):
      freq = max_period ** (-k / half)
      out[idx + (k,)] = math.sin(p[idx] * freq)
      out[idx + (half + k,)] = math.cos(p[idx] * freq)
  return out


@pytest.mark.parametrize("dim", [8, 9])
def test_sinusoidal_embedding_matches_formula(dim):
  positions = np.array([[0.0, 1.0, 2.5], [7.0, 15.0, 100.25]])
  out = jax.jit(functools.partial(encoding.sinusoidal_embedding, dim=dim, max_period=1000.0))(
      jnp.asarray(positions, jnp.float32))
  assert out.shape == (2, 3, dim)
  np.testing.assert_allclose(out, _numpy_sinusoidal(positions, dim, 1000.0), atol=2e-5)


def test_sinusoidal_embedding_of_integer_positions_is_float():
  out = encoding.sinusoidal_embedding(jnp.arange(4), 6)
  assert out.dtype == jnp.float32
  np.testing.assert_allclose(out, _numpy_sinusoidal(np.arange(4.0), 6, 10000.0), atol=1e-6)


def test_gradients_match_finite_differences():
  rng = np.random.default_rng(1)
  with jax.enable_x64(True):
    x = jnp.asarray(rng.uniform(-0.5, 0.5, size=(3, 2)))
    check_grads(jax.jit(functools.partial(encoding.frequency_encoding, num_freqs=3)), (x,), order=1,
                modes=("rev",), eps=1e-6)
    p = jnp.asarray(rng.uniform(0, 10, size=(4,)))
    check_grads(jax.jit(functools.partial(encoding.sinusoidal_embedding, dim=6)), (p,), order=1, modes=("rev",),
                eps=1e-6)
