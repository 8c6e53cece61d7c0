"""Building blocks: MLP, multi-head attention, pre-norm residual cross- and self-attention blocks.

Every block takes any number of leading batch axes (`x_NxLxD`, N standing for any leading axes); attention runs
over the second-to-last axis. Parameters are float32; `dtype` is the compute dtype. The residual stream keeps the
dtype it comes in with, so a float32 stream stays float32 even when the branches compute in bfloat16.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from blarm_jax.ops import attention as attention_ops

Dtype = Any


class Mlp(nn.Module):
  """Dense -> GELU -> dropout -> Dense; `zero_init_output` makes the untrained output exactly zero."""

  hidden_dim: int
  out_dim: int
  dropout: float = 0.0
  dtype: Dtype = jnp.float32
  zero_init_output: bool = False

  @nn.compact
  def __call__(self, x_NxC: jax.Array, deterministic: bool = True) -> jax.Array:
    h_NxH = nn.Dense(self.hidden_dim, dtype=self.dtype, name="fc1")(x_NxC)
    h_NxH = nn.Dropout(self.dropout)(nn.gelu(h_NxH), deterministic=deterministic)
    out_init = nn.initializers.zeros if self.zero_init_output else nn.linear.default_kernel_init
    return nn.Dense(self.out_dim, dtype=self.dtype, kernel_init=out_init, name="fc2")(h_NxH)


class MultiHeadAttention(nn.Module):
  """Project queries, keys and values, attend per head, merge heads and project back to `out_dim`.

  Attributes:
    num_heads: number of heads H.
    head_dim: per-head width d.
    out_dim: output width; None keeps the query width.
    dtype: compute dtype.
    attention_impl: passed to `jax.nn.dot_product_attention` (None, "xla" or "cudnn").
  """

  num_heads: int
  head_dim: int
  out_dim: int | None = None
  dtype: Dtype = jnp.float32
  attention_impl: str | None = None

  @nn.compact
  def __call__(self, x_NxLxD: jax.Array, context_NxSxC: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    inner = self.num_heads * self.head_dim
    dense = lambda name, bias=True: nn.Dense(inner, dtype=self.dtype, use_bias=bias, name=name)  # noqa: E731
    q_NxLxHxd = attention_ops.split_heads(dense("query")(x_NxLxD), self.num_heads)
    # No key bias: it adds the same score to every key of a query, which softmax cancels. Its gradient is pure
    # rounding noise, and Adam would turn that noise into full-size steps.
    k_NxSxHxd = attention_ops.split_heads(dense("key", bias=False)(context_NxSxC), self.num_heads)
    v_NxSxHxd = attention_ops.split_heads(dense("value")(context_NxSxC), self.num_heads)
    o_NxLxHxd = attention_ops.dot_product_attention(q_NxLxHxd, k_NxSxHxd, v_NxSxHxd, mask=mask,
                                                    implementation=self.attention_impl)
    out_dim = self.out_dim or x_NxLxD.shape[-1]
    return nn.Dense(out_dim, dtype=self.dtype, name="out")(attention_ops.merge_heads(o_NxLxHxd))


class CrossAttentionBlock(nn.Module):
  """x + Attn(LN(x), LN(context)), then x + MLP(LN(x)) when `mlp_dim` > 0 (pre-norm, residual, dropout).

  `mask` is broadcastable to NxHxLxS with True where a query may attend.
  """

  num_heads: int
  head_dim: int
  mlp_dim: int = 0
  dropout: float = 0.0
  dtype: Dtype = jnp.float32
  attention_impl: str | None = None

  @nn.compact
  def __call__(self, x_NxLxD: jax.Array, context_NxSxC: jax.Array, mask: jax.Array | None = None,
               deterministic: bool = True) -> jax.Array:
    q_NxLxD = nn.LayerNorm(dtype=self.dtype, name="norm_q")(x_NxLxD)
    c_NxSxC = nn.LayerNorm(dtype=self.dtype, name="norm_kv")(context_NxSxC)
    attended = MultiHeadAttention(self.num_heads, self.head_dim, dtype=self.dtype,
                                  attention_impl=self.attention_impl, name="attn")(q_NxLxD, c_NxSxC, mask)
    x_NxLxD = x_NxLxD + nn.Dropout(self.dropout)(attended, deterministic=deterministic)
    return _mlp_branch(self, x_NxLxD, deterministic)


class SelfAttentionBlock(nn.Module):
  """x + Attn(LN(x), LN(x)), then x + MLP(LN(x)) when `mlp_dim` > 0 (pre-norm, residual, dropout)."""

  num_heads: int
  head_dim: int
  mlp_dim: int = 0
  dropout: float = 0.0
  dtype: Dtype = jnp.float32
  attention_impl: str | None = None

  @nn.compact
  def __call__(self, x_NxLxD: jax.Array, mask: jax.Array | None = None, deterministic: bool = True) -> jax.Array:
    h_NxLxD = nn.LayerNorm(dtype=self.dtype, name="norm")(x_NxLxD)
    attended = MultiHeadAttention(self.num_heads, self.head_dim, dtype=self.dtype,
                                  attention_impl=self.attention_impl, name="attn")(h_NxLxD, h_NxLxD, mask)
    x_NxLxD = x_NxLxD + nn.Dropout(self.dropout)(attended, deterministic=deterministic)
    return _mlp_branch(self, x_NxLxD, deterministic)


class MlpBlock(nn.Module):
  """x + MLP(LN(x)) (pre-norm, residual, dropout on the hidden units and the branch)."""

  mlp_dim: int
  dropout: float = 0.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_NxD: jax.Array, deterministic: bool = True) -> jax.Array:
    return _mlp_branch(self, x_NxD, deterministic)


def _mlp_branch(block: nn.Module, x_NxD: jax.Array, deterministic: bool) -> jax.Array:
  """The MLP half of a transformer block, created inside `block`'s compact scope."""
  if not block.mlp_dim:
    return x_NxD
  h_NxD = nn.LayerNorm(dtype=block.dtype, name="norm_mlp")(x_NxD)
  h_NxD = Mlp(block.mlp_dim, x_NxD.shape[-1], dropout=block.dropout, dtype=block.dtype, name="mlp")(
      h_NxD, deterministic=deterministic)
  return x_NxD + nn.Dropout(block.dropout)(h_NxD, deterministic=deterministic)
