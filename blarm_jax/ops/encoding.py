"""Fixed sinusoidal encodings of positions, normals and frame indices."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def frequency_encoding(x: jax.Array, num_freqs: int, include_input: bool = True, use_pi: bool = True) -> jax.Array:
  """NeRF-style frequency encoding of the last axis: ...xD -> ...x(D * (2 * num_freqs + include_input)).

  Frequencies are f_k = 2^k for k = 0..num_freqs-1, times pi if `use_pi`. The output is
  [x, sin(f x), cos(f x)], where each sin/cos block is laid out dimension-major: for D = 3 and F frequencies,
  sin block = [sin(f_0 x_0) .. sin(f_{F-1} x_0), sin(f_0 x_1) .., sin(f_{F-1} x_2)]. This is the layout of the
  common PyTorch `FrequencyPositionalEmbedding` (as in TripoSG with F = 8, no pi: 3 + 48 = 51 dims), so linear
  layers trained on that layout load unchanged.
  """
  freqs = 2.0 ** jnp.arange(num_freqs, dtype=x.dtype)
  if use_pi:
    freqs = freqs * jnp.asarray(math.pi, x.dtype)
  scaled = (x[..., None] * freqs.reshape((1,) * x.ndim + (num_freqs,))).reshape(*x.shape[:-1], x.shape[-1] * num_freqs)
  parts = [x] if include_input else []
  return jnp.concatenate(parts + [jnp.sin(scaled), jnp.cos(scaled)], axis=-1)


def sinusoidal_embedding(positions: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
  """Transformer-style embedding of (float) positions ... -> ...xdim.

  Uses dim // 2 frequencies max_period^(-k / (dim // 2)), k = 0..dim//2 - 1 (geometric from 1 down to nearly
  1 / max_period) and returns [sin(p f), cos(p f)] concatenated (not interleaved); an odd `dim` gets a zero last
  channel. Positions may be fractional (e.g. frame times).
  """
  half = dim // 2
  dtype = positions.dtype if jnp.issubdtype(positions.dtype, jnp.floating) else jnp.float32
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=dtype) / max(half, 1))
  args = positions.astype(dtype)[..., None] * freqs.reshape((1,) * positions.ndim + (half,))
  parts = [jnp.sin(args), jnp.cos(args)]
  if dim % 2:
    parts.append(jnp.zeros((*positions.shape, 1), dtype))
  return jnp.concatenate(parts, axis=-1)
