"""Multi-head attention math on jax.nn.dot_product_attention (fused kernels where the backend has them)."""

from __future__ import annotations

import math
from typing import Literal

import jax
import jax.numpy as jnp


def split_heads(x: jax.Array, num_heads: int) -> jax.Array:
  """...xLxD -> ...xLxHxd with d = D / H (the channel axis read as H consecutive blocks of d)."""
  dim = x.shape[-1]
  if dim % num_heads:
    raise ValueError(f"channel dimension {dim} is not divisible by {num_heads} heads")
  return x.reshape(*x.shape[:-1], num_heads, dim // num_heads)


def merge_heads(x: jax.Array) -> jax.Array:
  """...xLxHxd -> ...xLx(H*d), the inverse of `split_heads`."""
  return x.reshape(*x.shape[:-2], x.shape[-2] * x.shape[-1])


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None = None,
                          implementation: Literal["xla", "cudnn"] | None = None) -> jax.Array:
  """softmax(q k^T / sqrt(d)) v per head.

  Args:
    q: ...xLxHxd queries.
    k: ...xSxHxd keys (same leading axes as q, or broadcastable to them).
    v: ...xSxHxd values.
    mask: optional boolean, broadcastable to ...xHxLxS; True = attend. A query whose keys are all masked gets
      the plain average of the values (every logit is replaced by the same large negative number).
    implementation: passed to jax.nn.dot_product_attention (None lets JAX choose, "cudnn" forces the fused GPU
      kernel, which requires float16/bfloat16 inputs).

  Returns:
    ...xLxHxd, in the inputs' (common) dtype. jax.nn.dot_product_attention accumulates the logits in at least
    float32 and always takes the softmax in float32, so bfloat16 inputs are safe and float64 inputs are only as
    accurate as float32 in the softmax.
  """
  dtype = jnp.result_type(q, k, v)
  q, k, v = (t.astype(dtype) for t in (q, k, v))
  lead = jnp.broadcast_shapes(q.shape[:-3], k.shape[:-3], v.shape[:-3])
  q = jnp.broadcast_to(q, (*lead, *q.shape[-3:]))
  k = jnp.broadcast_to(k, (*lead, *k.shape[-3:]))
  v = jnp.broadcast_to(v, (*lead, *v.shape[-3:]))
  batch = math.prod(lead)
  # jax.nn.dot_product_attention takes exactly one batch axis (BxLxHxd); flatten the leading axes into it.
  flat = [t.reshape(batch, *t.shape[-3:]) for t in (q, k, v)]
  flat_mask = None
  if mask is not None:
    mask = jnp.asarray(mask, dtype=bool)
    if mask.ndim > len(lead) + 3:
      raise ValueError(f"mask of shape {mask.shape} has more axes than ...xHxLxS with ... = {lead}")
    mask = mask.reshape((1,) * (len(lead) + 3 - mask.ndim) + mask.shape)
    mask_lead, mask_tail = mask.shape[:len(lead)], mask.shape[len(lead):]
    if all(n == 1 for n in mask_lead):
      # Keep a batch axis of 1: the mask is shared, no need to materialize one copy per batch element.
      flat_mask = mask.reshape(1, *mask_tail)
    else:
      flat_mask = jnp.broadcast_to(mask, (*lead, *mask_tail)).reshape(batch, *mask_tail)
  out = jax.nn.dot_product_attention(*flat, mask=flat_mask, implementation=implementation)
  return out.reshape(*lead, *q.shape[-3:])
