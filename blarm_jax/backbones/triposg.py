"""Frozen TripoSG VAE encoder in Flax, loading the released weights.

The encoder turns a surface point cloud with normals into a set of shape tokens:

1. Every point's position goes through a frequency embedding (frequencies 2^0 .. 2^(F-1), no pi, the position
   itself kept: 3 + 2*F*3 = 51 dims for F = 8) and is concatenated with its normal (54 dims); one linear layer
   (`proj_in`) lifts that to the encoder width.
2. `num_tokens` query points are chosen from the input: a seeded random subset of 4 x num_tokens points, then
   farthest point sampling from the subset's first point (`triposg_query_indices`).
3. Block 0 is cross-attention only: the queries attend to all input points (a LayerNorm `norm_cross` on the key and
   value side), then an exact-erf GELU feed-forward (x4). Blocks 1..L are self-attention blocks. All blocks are
   pre-norm residual with no bias on the q/k/v projections.
4. `norm_out`, then `quant`: a linear layer to 2 x latent_channels, the mean and log-variance of the latent.

The released weights split attention heads *after* concatenating the projections: self-attention reshapes
cat(q, k, v) to (B, L, heads, 3 * head_dim) and splits the last axis; cross-attention does the same with cat(k, v).
Splitting each projection into heads on its own gives a different (wrong) model with the same weights.

Which tensor the rest of BLARM reads as the "dense geometric features": by default the latent **mean**
(num_tokens x latent_channels, 2048 x 64 for the release; the deterministic `latent_dist.mode()`). It is the shape
code the rest of TripoSG consumes (the only tensor its decoder and its diffusion model read), so it is the
representation the VAE was trained to make complete and well-scaled (KL-regularised); the 512-wide tokens before
`quant` are an intermediate that only `quant` reads, and eight times wider for the cross-attention that consumes
them. `TripoSGShapeEncoder(features="tokens")` reads those pre-quant tokens (after `norm_out`) instead.

Positions are expected in TripoSG's frame, the cube [-1, 1]^3 (its decoder is queried on that cube);
`TripoSGShapeEncoder` scales BLARM's unit box into it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
from typing import Any, Literal, NamedTuple

import flax.linen as nn
from flax import traverse_util
import jax
import jax.numpy as jnp
import numpy as np
from safetensors import safe_open

from blarm_jax.backbones.sampling import farthest_point_sampling
from blarm_jax.errors import UserError

Features = Literal["latent_mean", "tokens"]

_CONFIG_NAME = "config.json"
_WEIGHTS_NAME = "diffusion_pytorch_model.safetensors"
_CLASS_NAME = "TripoSGVAEModel"


@dataclasses.dataclass(frozen=True)
class TripoSGConfig:
  """The encoder's share of a TripoSG VAE `config.json` (decoder fields are not needed)."""

  in_channels: int = 3
  latent_channels: int = 64
  num_attention_heads: int = 8
  width_encoder: int = 512
  num_layers_encoder: int = 8
  embed_frequency: int = 8
  embed_include_pi: bool = False
  # Every LayerNorm of the released encoder uses PyTorch's default epsilon.
  layer_norm_eps: float = 1e-5

  @property
  def embed_dim(self) -> int:
    """Width of the frequency embedding of a position (input kept)."""
    return self.in_channels * (2 * self.embed_frequency + 1)

  @property
  def head_dim(self) -> int:
    return self.width_encoder // self.num_attention_heads

  @classmethod
  def from_json(cls, path: str | os.PathLike) -> TripoSGConfig:
    """Reads a diffusers `config.json` of a `TripoSGVAEModel`; a file for another model is a UserError."""
    raw = _read_json(path)
    class_name = raw.get("_class_name", _CLASS_NAME)
    if class_name != _CLASS_NAME:
      raise UserError(f"_class_name is {class_name!r}, expected {_CLASS_NAME!r} (a TripoSG VAE)", path)
    embedding_type = raw.get("embedding_type", "frequency")
    if embedding_type != "frequency":
      raise UserError(f"embedding_type {embedding_type!r} is not supported (only 'frequency')", path)
    fields = {f.name for f in dataclasses.fields(cls)}
    kwargs = {k: v for k, v in raw.items() if k in fields}
    try:
      config = cls(**kwargs)
    except TypeError as e:
      raise UserError(f"bad TripoSG config: {e}", path) from e
    if config.width_encoder % config.num_attention_heads:
      raise UserError(
          f"width_encoder {config.width_encoder} is not a multiple of num_attention_heads "
          f"{config.num_attention_heads}", path)
    return config


def _read_json(path: str | os.PathLike) -> dict[str, Any]:
  try:
    with open(path, encoding="utf-8") as f:
      raw = json.load(f)
  except FileNotFoundError as e:
    raise UserError("file not found", path) from e
  except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
    raise UserError(f"not a readable JSON file ({e})", path) from e
  if not isinstance(raw, dict):
    raise UserError("expected a JSON object", path)
  return raw


def frequency_embedding(x_BxNxC: jax.Array, num_freqs: int, include_pi: bool = False) -> jax.Array:
  """[x, sin(f_i x_c), cos(f_i x_c)] with f_i = 2^i; the sines run frequency-fastest within each coordinate."""
  freqs_F = 2.0 ** jnp.arange(num_freqs, dtype=jnp.float32)
  if include_pi:
    freqs_F = freqs_F * jnp.float32(np.pi)
  x_BxNxC = x_BxNxC.astype(jnp.float32)
  angles_BxNxCxF = x_BxNxC[..., None] * freqs_F.reshape((1,) * x_BxNxC.ndim + (num_freqs,))
  angles_BxNxCF = angles_BxNxCxF.reshape(x_BxNxC.shape[:-1] + (-1,))
  return jnp.concatenate([x_BxNxC, jnp.sin(angles_BxNxCF), jnp.cos(angles_BxNxCF)], axis=-1)


def triposg_query_indices(points_BxNx3: jax.Array, num_tokens: int, seed: int) -> jax.Array:
  """Indices (B, num_tokens) of the query points TripoSG's encoder picks (in eval mode, with a seed).

  The random subset of 4 x num_tokens candidates depends only on N and the seed (numpy's `default_rng(seed)`,
  with replacement only when N is smaller), is shared by the batch, and is computed at trace time; farthest point
  sampling then runs per point cloud from the subset's first point.
  """
  num_points = points_BxNx3.shape[-2]
  num_candidates = 4 * num_tokens
  rng = np.random.default_rng(seed)
  subset_S = rng.choice(num_points, num_candidates, replace=num_candidates > num_points).astype(np.int32)
  candidates_BxSx3 = jnp.take(points_BxNx3, jnp.asarray(subset_S), axis=-2)
  chosen_BxM = farthest_point_sampling(candidates_BxSx3, num_tokens)
  return jnp.asarray(subset_S)[chosen_BxM]


class TripoSGOutput(NamedTuple):
  """What the encoder computes: pre-quant tokens (after norm_out) and the latent's mean and log-variance."""

  tokens_BxMxW: jax.Array
  mean_BxMxL: jax.Array
  logvar_BxMxL: jax.Array


class _Attention(nn.Module):
  """Multi-head attention with the released weights' head layout (heads split after concatenation)."""

  width: int
  num_heads: int
  cross: bool
  eps: float
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxW: jax.Array, context_BxSxW: jax.Array | None = None) -> jax.Array:
    dense = lambda name, bias=False: nn.Dense(self.width, use_bias=bias, dtype=self.dtype, name=name)
    batch, length = x_BxLxW.shape[:2]
    head_dim = self.width // self.num_heads
    q_BxLxW = dense("to_q")(x_BxLxW)
    if self.cross:
      context_BxSxW = nn.LayerNorm(self.eps, dtype=self.dtype, use_fast_variance=False, name="norm_cross")(
          context_BxSxW)
      k_BxSxW, v_BxSxW = dense("to_k")(context_BxSxW), dense("to_v")(context_BxSxW)
      kv_BxSxHx2d = jnp.concatenate([k_BxSxW, v_BxSxW], -1).reshape(batch, -1, self.num_heads, 2 * head_dim)
      k_BxSxHxd, v_BxSxHxd = jnp.split(kv_BxSxHx2d, 2, axis=-1)
      q_BxLxHxd = q_BxLxW.reshape(batch, length, self.num_heads, head_dim)
    else:
      k_BxLxW, v_BxLxW = dense("to_k")(x_BxLxW), dense("to_v")(x_BxLxW)
      qkv_BxLxHx3d = jnp.concatenate([q_BxLxW, k_BxLxW, v_BxLxW], -1).reshape(
          batch, length, self.num_heads, 3 * head_dim)
      q_BxLxHxd, k_BxSxHxd, v_BxSxHxd = jnp.split(qkv_BxLxHx3d, 3, axis=-1)
    out_BxLxHxd = jax.nn.dot_product_attention(q_BxLxHxd, k_BxSxHxd, v_BxSxHxd)
    return dense("to_out_0", bias=True)(out_BxLxHxd.reshape(batch, length, self.width))


class _FeedForward(nn.Module):
  width: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxW: jax.Array) -> jax.Array:
    h_BxLx4W = nn.Dense(4 * self.width, dtype=self.dtype, name="net_0_proj")(x_BxLxW)
    h_BxLx4W = jax.nn.gelu(h_BxLx4W, approximate=False)
    return nn.Dense(self.width, dtype=self.dtype, name="net_2")(h_BxLx4W)


class _Block(nn.Module):
  """Pre-norm residual block: cross-attention (block 0) or self-attention, then the feed-forward."""

  width: int
  num_heads: int
  cross: bool
  eps: float
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxW: jax.Array, context_BxSxW: jax.Array | None = None) -> jax.Array:
    norm = lambda name: nn.LayerNorm(self.eps, dtype=self.dtype, use_fast_variance=False, name=name)
    attn = _Attention(self.width, self.num_heads, self.cross, self.eps, self.dtype,
                      name="attn2" if self.cross else "attn1")
    if self.cross:
      x_BxLxW = x_BxLxW + attn(norm("norm2")(x_BxLxW), context_BxSxW)
    else:
      x_BxLxW = x_BxLxW + attn(norm("norm1")(x_BxLxW))
    return x_BxLxW + _FeedForward(self.width, self.dtype, name="ff")(norm("norm3")(x_BxLxW))


class TripoSGEncoder(nn.Module):
  """TripoSG's VAE encoder and `quant` layer.

  Attributes:
    config: the architecture.
    dtype: compute dtype (parameters stay float32); the embedding and the output moments are float32.
  """

  config: TripoSGConfig
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, points_BxNx3: jax.Array, normals_BxNx3: jax.Array,
               query_indices_BxM: jax.Array) -> TripoSGOutput:
    """Encodes point clouds; `query_indices_BxM` (e.g. from `triposg_query_indices`) picks the query points."""
    cfg = self.config
    if points_BxNx3.shape[-1] != cfg.in_channels or normals_BxNx3.shape != points_BxNx3.shape:
      raise ValueError(f"expected points and normals of shape (B, N, {cfg.in_channels}), got "
                       f"{points_BxNx3.shape} and {normals_BxNx3.shape}")
    inputs_BxNxE = jnp.concatenate([
        frequency_embedding(points_BxNx3, cfg.embed_frequency, cfg.embed_include_pi),
        normals_BxNx3.astype(jnp.float32)], axis=-1)
    queries_BxMxE = jnp.take_along_axis(inputs_BxNxE, query_indices_BxM[..., None], axis=1)
    proj_in = nn.Dense(cfg.width_encoder, dtype=self.dtype, name="proj_in")
    context_BxNxW = proj_in(inputs_BxNxE)
    x_BxMxW = proj_in(queries_BxMxE)
    for i in range(cfg.num_layers_encoder + 1):
      block = _Block(cfg.width_encoder, cfg.num_attention_heads, cross=i == 0, eps=cfg.layer_norm_eps,
                     dtype=self.dtype, name=f"blocks_{i}")
      x_BxMxW = block(x_BxMxW, context_BxNxW) if i == 0 else block(x_BxMxW)
    tokens_BxMxW = nn.LayerNorm(cfg.layer_norm_eps, dtype=self.dtype, use_fast_variance=False,
                                name="norm_out")(x_BxMxW)
    moments_BxMx2L = nn.Dense(2 * cfg.latent_channels, dtype=self.dtype, name="quant")(tokens_BxMxW)
    mean_BxMxL, logvar_BxMxL = jnp.split(moments_BxMx2L.astype(jnp.float32), 2, axis=-1)
    # The same clamp as the reference's diagonal Gaussian, so logvar means the same thing.
    return TripoSGOutput(tokens_BxMxW, mean_BxMxL, jnp.clip(logvar_BxMxL, -30.0, 20.0))


# ----------------------------------------------------------------------------------------------------------------
# Loading the released weights.


def _torch_key(flax_path: tuple[str, ...]) -> tuple[str, bool]:
  """Official state-dict key of a Flax parameter, and whether it is a Linear weight to transpose."""
  *modules, leaf = flax_path
  name = ".".join(modules)
  name = re.sub(r"blocks_(\d+)", r"blocks.\1", name)
  name = name.replace("to_out_0", "to_out.0").replace("net_0_proj", "net.0.proj").replace("net_2", "net.2")
  if modules[0] != "quant":
    name = "encoder." + name
  if leaf == "kernel":
    return name + ".weight", True
  if leaf == "scale":
    return name + ".weight", False
  return name + "." + leaf, False


def load_triposg_encoder(folder: str | os.PathLike, dtype: Any = jnp.float32
                         ) -> tuple[TripoSGEncoder, dict[str, Any]]:
  """Loads the encoder of a TripoSG VAE checkpoint.

  Args:
    folder: the model folder holding `vae/config.json` and `vae/diffusion_pytorch_model.safetensors` (the
      official layout), or that `vae` folder itself.
    dtype: compute dtype of the returned module.

  Returns:
    `(module, variables)`; `module.apply(variables, points, normals, query_indices)` runs it. Decoder and
    `post_quant` weights are not read.

  Raises:
    UserError: a missing file, a config of another model, or a missing, unexpected or mis-shaped encoder weight
      (the message names the file and the key).
  """
  folder = pathlib.Path(folder)
  if not folder.is_dir():
    raise UserError("not a folder", folder)
  vae = folder / "vae" if (folder / "vae" / _CONFIG_NAME).is_file() else folder
  config_path, weights_path = vae / _CONFIG_NAME, vae / _WEIGHTS_NAME
  config = TripoSGConfig.from_json(config_path)
  if not weights_path.is_file():
    raise UserError("file not found (expected the VAE weights here)", weights_path)
  module = TripoSGEncoder(config, dtype=dtype)
  shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), jnp.zeros((1, 4, 3)), jnp.zeros((1, 4, 3)),
                          jnp.zeros((1, 1), jnp.int32))["params"]
  expected = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
    flax_path = tuple(p.key for p in path)
    key, transpose = _torch_key(flax_path)
    expected[key] = (flax_path, transpose, leaf.shape[::-1] if transpose else leaf.shape)
  flat = {}
  try:
    with safe_open(os.fspath(weights_path), framework="numpy") as f:
      file_keys = set(f.keys())
      for key, (flax_path, transpose, file_shape) in expected.items():
        if key not in file_keys:
          raise UserError(f"missing weight {key!r}", weights_path)
        array = np.asarray(f.get_tensor(key), dtype=np.float32)
        if array.shape != file_shape:
          raise UserError(f"weight {key!r} has shape {array.shape}, expected {file_shape} for config.json",
                          weights_path)
        flat[flax_path] = jnp.asarray(array.T if transpose else array)
  except UserError:
    raise
  except Exception as e:  # safetensors raises its own error types for damaged files.
    raise UserError(f"cannot read safetensors weights ({e})", weights_path) from e
  unexpected = sorted(k for k in file_keys if k.startswith(("encoder.", "quant.")) and k not in expected)
  if unexpected:
    raise UserError(f"unexpected weight {unexpected[0]!r}: the checkpoint does not match config.json",
                    weights_path)
  return module, {"params": traverse_util.unflatten_dict(flat)}


class TripoSGShapeEncoder(nn.Module):
  """Frozen TripoSG encoder as a `ShapeEncoder`: points + normals (B, N, 3) -> tokens (B, num_tokens, embed_dim).

  Points come in BLARM's unit box (longest side 1, centred); `input_scale` (2) maps that onto TripoSG's [-1, 1]
  frame. Query points are picked as in TripoSG's eval mode with `seed`. The encoder's parameters sit under
  `encoder`; `load_triposg_shape_encoder` fills them from a checkpoint.

  Attributes:
    config: the encoder architecture.
    features: "latent_mean" (default; the latent mean, latent_channels wide: the shape code TripoSG's decoder and
      diffusion model read) or "tokens" (the width_encoder-wide tokens after norm_out, before quant).
    num_tokens: tokens per shape (2048 in TripoSG).
    seed: seed of the random candidate subset for farthest point sampling.
    input_scale: factor from the caller's point frame to TripoSG's.
    dtype: compute dtype (parameters stay float32).
  """

  config: TripoSGConfig
  features: Features = "latent_mean"
  num_tokens: int = 2048
  seed: int = 0
  input_scale: float = 2.0
  dtype: Any = jnp.float32

  @property
  def embed_dim(self) -> int:
    return self.config.latent_channels if self.features == "latent_mean" else self.config.width_encoder

  def setup(self):
    if self.features not in ("latent_mean", "tokens"):
      raise ValueError(f"features must be 'latent_mean' or 'tokens', got {self.features!r}")
    self.encoder = TripoSGEncoder(self.config, dtype=self.dtype)

  def __call__(self, points_BxNx3: jax.Array, normals_BxNx3: jax.Array) -> jax.Array:
    points_BxNx3 = points_BxNx3.astype(jnp.float32) * self.input_scale
    query_BxM = triposg_query_indices(points_BxNx3, self.num_tokens, self.seed)
    out = self.encoder(points_BxNx3, normals_BxNx3, query_BxM)
    tokens = out.mean_BxMxL if self.features == "latent_mean" else out.tokens_BxMxW
    return jax.lax.stop_gradient(tokens)


def load_triposg_shape_encoder(folder: str | os.PathLike, features: Features = "latent_mean",
                               num_tokens: int = 2048, seed: int = 0, input_scale: float = 2.0,
                               dtype: Any = jnp.float32) -> tuple[TripoSGShapeEncoder, dict[str, Any]]:
  """`load_triposg_encoder`, wrapped as a `TripoSGShapeEncoder` and its variables (`{"params": {"encoder": ...}}`)."""
  encoder, variables = load_triposg_encoder(folder, dtype=dtype)
  shape_encoder = TripoSGShapeEncoder(encoder.config, features=features, num_tokens=num_tokens, seed=seed,
                                      input_scale=input_scale, dtype=dtype)
  return shape_encoder, {"params": {"encoder": variables["params"]}}
