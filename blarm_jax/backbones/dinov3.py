"""Frozen DINOv3 ViT in Flax, loading Hugging Face checkpoints (`facebook/dinov3-vit*16-*`).

The forward pass of `transformers`' `DINOv3ViTModel`:

- a patch-embedding convolution (kernel = stride = patch size), then the token sequence [CLS, registers, patches];
- per layer, pre-norm attention with 2D rotary position embedding on the patch tokens of q and k only, LayerScale,
  then a pre-norm MLP (plain, or gated SwiGLU-style) with LayerScale;
- a final LayerNorm over all tokens.

RoPE is computed for the actual input size: patch centres in [-1, 1] as (y, x), inverse frequencies
1 / theta^(arange(0, 1, 4 / head_dim)), angles 2 pi coord inv_freq, flattened over (y, x) and tiled twice, applied
with the rotate-half convention. So one set of weights serves any input whose sides are multiples of the patch size.

`DINOv3VideoEncoder` wraps it as a frozen video encoder: uint8 frames -> ImageNet-normalised pixels resized to a
multiple of the patch size -> ViT per frame -> patch tokens on their (h, w) grid.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
from typing import Any, Callable

import flax.linen as nn
from flax import traverse_util
import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file

from blarm_jax.backbones.video import VideoFeatures
from blarm_jax.errors import UserError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MODEL_TYPE = "dinov3_vit"
_CONFIG_NAME = "config.json"
_WEIGHTS_NAME = "model.safetensors"
_WEIGHTS_INDEX_NAME = "model.safetensors.index.json"
# Saved by transformers but not used at inference (masked-patch pre-training).
_UNUSED_KEYS = frozenset({"embeddings.mask_token"})

_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
    "relu": jax.nn.relu,
}


@dataclasses.dataclass(frozen=True)
class DINOv3Config:
  """Architecture of a DINOv3 ViT (the fields of a `DINOv3ViTConfig` that inference needs)."""

  patch_size: int = 16
  hidden_size: int = 384
  intermediate_size: int = 1536
  num_hidden_layers: int = 12
  num_attention_heads: int = 6
  hidden_act: str = "gelu"
  layer_norm_eps: float = 1e-5
  rope_theta: float = 100.0
  num_channels: int = 3
  query_bias: bool = True
  key_bias: bool = False
  value_bias: bool = True
  proj_bias: bool = True
  mlp_bias: bool = True
  use_gated_mlp: bool = False
  num_register_tokens: int = 0

  @property
  def head_dim(self) -> int:
    return self.hidden_size // self.num_attention_heads

  @property
  def num_prefix_tokens(self) -> int:
    """CLS plus register tokens, ahead of the patch tokens."""
    return 1 + self.num_register_tokens

  @classmethod
  def from_hf_json(cls, path: str | os.PathLike) -> DINOv3Config:
    """Reads a transformers `config.json`; one of another model type is a UserError."""
    try:
      with open(path, encoding="utf-8") as f:
        raw = json.load(f)
    except FileNotFoundError as e:
      raise UserError("file not found", path) from e
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
      raise UserError(f"not a readable JSON file ({e})", path) from e
    if not isinstance(raw, dict):
      raise UserError("expected a JSON object", path)
    model_type = raw.get("model_type")
    if model_type != MODEL_TYPE:
      raise UserError(f"model_type is {model_type!r}, expected {MODEL_TYPE!r} (a DINOv3 ViT checkpoint)", path)
    kwargs = {f.name: raw[f.name] for f in dataclasses.fields(cls) if f.name in raw}
    patch = kwargs.get("patch_size", 16)
    if isinstance(patch, (list, tuple)):
      if len(patch) != 2 or patch[0] != patch[1]:
        raise UserError(f"only square patches are supported, got patch_size {patch}", path)
      kwargs["patch_size"] = int(patch[0])
    try:
      config = cls(**kwargs)
    except TypeError as e:
      raise UserError(f"bad DINOv3 config: {e}", path) from e
    if config.hidden_act not in _ACTIVATIONS:
      raise UserError(f"hidden_act {config.hidden_act!r} is not supported (one of {sorted(_ACTIVATIONS)})", path)
    if config.hidden_size % config.num_attention_heads or config.head_dim % 4:
      raise UserError(f"hidden_size {config.hidden_size} must split into {config.num_attention_heads} heads of a "
                      "multiple of 4 channels (2D rotary embedding)", path)
    return config


# ----------------------------------------------------------------------------------------------------------------
# Rotary position embedding.


def patch_center_coordinates(grid_h: int, grid_w: int) -> jax.Array:
  """(h*w, 2) patch centres as (y, x) in [-1, 1], row-major over the grid."""
  ys_H = (jnp.arange(grid_h, dtype=jnp.float32) + 0.5) / grid_h
  xs_W = (jnp.arange(grid_w, dtype=jnp.float32) + 0.5) / grid_w
  yy_HxW, xx_HxW = jnp.meshgrid(ys_H, xs_W, indexing="ij")
  coords_Kx2 = jnp.stack([yy_HxW, xx_HxW], axis=-1).reshape(-1, 2)
  return 2.0 * coords_Kx2 - 1.0


def rope_cos_sin(grid_h: int, grid_w: int, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
  """cos and sin tables (h*w, head_dim) for the patch grid."""
  inv_freq_D4 = 1.0 / theta ** jnp.arange(0, 1, 4 / head_dim, dtype=jnp.float32)
  coords_Kx2 = patch_center_coordinates(grid_h, grid_w)
  angles_Kx2xD4 = 2 * jnp.pi * coords_Kx2[:, :, None] * inv_freq_D4[None, None, :]
  angles_KxD2 = angles_Kx2xD4.reshape(coords_Kx2.shape[0], -1)
  angles_KxD = jnp.concatenate([angles_KxD2, angles_KxD2], axis=-1)
  return jnp.cos(angles_KxD), jnp.sin(angles_KxD)


def _rotate_half(x: jax.Array) -> jax.Array:
  x1, x2 = jnp.split(x, 2, axis=-1)
  return jnp.concatenate([-x2, x1], axis=-1)


def apply_rope_to_patches(x_BxLxHxD: jax.Array, cos_KxD: jax.Array, sin_KxD: jax.Array) -> jax.Array:
  """Rotates the last K tokens (the patches); the prefix tokens (CLS, registers) pass unchanged."""
  num_patches = cos_KxD.shape[0]
  prefix_BxPxHxD, patches_BxKxHxD = x_BxLxHxD[:, :-num_patches], x_BxLxHxD[:, -num_patches:]
  cos_1xKx1xD = cos_KxD[None, :, None, :].astype(x_BxLxHxD.dtype)
  sin_1xKx1xD = sin_KxD[None, :, None, :].astype(x_BxLxHxD.dtype)
  rotated_BxKxHxD = patches_BxKxHxD * cos_1xKx1xD + _rotate_half(patches_BxKxHxD) * sin_1xKx1xD
  return jnp.concatenate([prefix_BxPxHxD, rotated_BxKxHxD], axis=1)


# ----------------------------------------------------------------------------------------------------------------
# The network.


class _Attention(nn.Module):
  config: DINOv3Config
  dtype: Any

  @nn.compact
  def __call__(self, x_BxLxC: jax.Array, cos_KxD: jax.Array, sin_KxD: jax.Array) -> jax.Array:
    cfg = self.config
    dense = lambda name, bias: nn.Dense(cfg.hidden_size, use_bias=bias, dtype=self.dtype, name=name)
    batch, length = x_BxLxC.shape[:2]
    split = lambda t: t.reshape(batch, length, cfg.num_attention_heads, cfg.head_dim)
    q_BxLxHxD = split(dense("q_proj", cfg.query_bias)(x_BxLxC))
    k_BxLxHxD = split(dense("k_proj", cfg.key_bias)(x_BxLxC))
    v_BxLxHxD = split(dense("v_proj", cfg.value_bias)(x_BxLxC))
    q_BxLxHxD = apply_rope_to_patches(q_BxLxHxD, cos_KxD, sin_KxD)
    k_BxLxHxD = apply_rope_to_patches(k_BxLxHxD, cos_KxD, sin_KxD)
    out_BxLxHxD = jax.nn.dot_product_attention(q_BxLxHxD, k_BxLxHxD, v_BxLxHxD)
    return dense("o_proj", cfg.proj_bias)(out_BxLxHxD.reshape(batch, length, cfg.hidden_size))


class _MLP(nn.Module):
  config: DINOv3Config
  dtype: Any

  @nn.compact
  def __call__(self, x_BxLxC: jax.Array) -> jax.Array:
    cfg = self.config
    act = _ACTIVATIONS[cfg.hidden_act]
    dense = lambda width, name: nn.Dense(width, use_bias=cfg.mlp_bias, dtype=self.dtype, name=name)
    up_BxLxI = dense(cfg.intermediate_size, "up_proj")(x_BxLxC)
    if cfg.use_gated_mlp:
      hidden_BxLxI = act(dense(cfg.intermediate_size, "gate_proj")(x_BxLxC)) * up_BxLxI
    else:
      hidden_BxLxI = act(up_BxLxI)
    return dense(cfg.hidden_size, "down_proj")(hidden_BxLxI)


class _LayerScale(nn.Module):
  hidden_size: int

  @nn.compact
  def __call__(self, x_BxLxC: jax.Array) -> jax.Array:
    lambda1_C = self.param("lambda1", nn.initializers.ones, (self.hidden_size,), jnp.float32)
    return x_BxLxC * lambda1_C.astype(x_BxLxC.dtype)[None, None, :]


class _Layer(nn.Module):
  config: DINOv3Config
  dtype: Any

  @nn.compact
  def __call__(self, x_BxLxC: jax.Array, cos_KxD: jax.Array, sin_KxD: jax.Array) -> jax.Array:
    cfg = self.config
    norm = lambda name: nn.LayerNorm(cfg.layer_norm_eps, dtype=self.dtype, use_fast_variance=False, name=name)
    h_BxLxC = _Attention(cfg, self.dtype, name="attention")(norm("norm1")(x_BxLxC), cos_KxD, sin_KxD)
    x_BxLxC = x_BxLxC + _LayerScale(cfg.hidden_size, name="layer_scale1")(h_BxLxC)
    h_BxLxC = _MLP(cfg, self.dtype, name="mlp")(norm("norm2")(x_BxLxC))
    return x_BxLxC + _LayerScale(cfg.hidden_size, name="layer_scale2")(h_BxLxC)


class DINOv3ViT(nn.Module):
  """DINOv3 ViT: normalised pixels (B, H, W, 3) -> all tokens after the final norm (B, 1 + R + h*w, C).

  H and W are cropped down to multiples of the patch size by the patch convolution (as in the reference).

  Attributes:
    config: the architecture.
    dtype: compute dtype (e.g. jnp.bfloat16); parameters stay float32, RoPE tables are computed in float32.
  """

  config: DINOv3Config
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, pixels_BxHxWx3: jax.Array) -> jax.Array:
    cfg = self.config
    batch = pixels_BxHxWx3.shape[0]
    patches_BxhxwxC = nn.Conv(cfg.hidden_size, (cfg.patch_size, cfg.patch_size), strides=cfg.patch_size,
                              padding="VALID", dtype=self.dtype, name="patch_embeddings")(pixels_BxHxWx3)
    grid_h, grid_w = patches_BxhxwxC.shape[1:3]
    patches_BxKxC = patches_BxhxwxC.reshape(batch, grid_h * grid_w, cfg.hidden_size)
    init = nn.initializers.normal(0.02)
    cls_1x1xC = self.param("cls_token", init, (1, 1, cfg.hidden_size), jnp.float32)
    prefix = [cls_1x1xC]
    if cfg.num_register_tokens:
      prefix.append(self.param("register_tokens", init, (1, cfg.num_register_tokens, cfg.hidden_size),
                               jnp.float32))
    prefix_1xPxC = jnp.concatenate(prefix, axis=1).astype(patches_BxKxC.dtype)
    prefix_BxPxC = jnp.broadcast_to(prefix_1xPxC, (batch,) + prefix_1xPxC.shape[1:])
    x_BxLxC = jnp.concatenate([prefix_BxPxC, patches_BxKxC], axis=1)
    cos_KxD, sin_KxD = rope_cos_sin(grid_h, grid_w, cfg.head_dim, cfg.rope_theta)
    for i in range(cfg.num_hidden_layers):
      x_BxLxC = _Layer(cfg, self.dtype, name=f"layer_{i}")(x_BxLxC, cos_KxD, sin_KxD)
    return nn.LayerNorm(cfg.layer_norm_eps, dtype=self.dtype, use_fast_variance=False, name="norm")(x_BxLxC)


# ----------------------------------------------------------------------------------------------------------------
# Image preprocessing.


def target_size(height: int, width: int, patch_size: int, image_size: int | tuple[int, int] | None
                ) -> tuple[int, int]:
  """The (H, W) frames are resized to: `image_size` (an int means square), or the input size when None, each
  side rounded to the nearest multiple of the patch size (at least one patch)."""
  if image_size is None:
    h, w = height, width
  elif isinstance(image_size, int):
    h = w = image_size
  else:
    h, w = image_size
  # Halves round up (not to even), so that the size that comes out does not depend on the parity of the count.
  round_to_patch = lambda s: max(patch_size, int(np.floor(s / patch_size + 0.5)) * patch_size)
  return round_to_patch(h), round_to_patch(w)


def preprocess_frames(frames_NxHxWx3: jax.Array, size_hw: tuple[int, int]) -> jax.Array:
  """uint8 RGB frames -> float32 ImageNet-normalised pixels at `size_hw`.

  Same order as the checkpoints' image processor: scale to [0, 1], resize (bilinear, antialiased when shrinking),
  then normalise with the ImageNet mean and std.
  """
  if frames_NxHxWx3.shape[-1] != 3:
    raise ValueError(f"expected RGB frames (..., H, W, 3), got shape {frames_NxHxWx3.shape}")
  pixels = jnp.asarray(frames_NxHxWx3).astype(jnp.float32) / 255.0
  if tuple(pixels.shape[-3:-1]) != tuple(size_hw):
    out_shape = pixels.shape[:-3] + tuple(size_hw) + (3,)
    pixels = jax.image.resize(pixels, out_shape, method="linear", antialias=True)
  channel_shape = (1,) * (pixels.ndim - 1) + (3,)
  mean = jnp.asarray(IMAGENET_MEAN, jnp.float32).reshape(channel_shape)
  std = jnp.asarray(IMAGENET_STD, jnp.float32).reshape(channel_shape)
  return (pixels - mean) / std


# ----------------------------------------------------------------------------------------------------------------
# Loading a Hugging Face checkpoint folder.


def _hf_key(flax_path: tuple[str, ...]) -> tuple[str, str]:
  """transformers state-dict key of a Flax parameter and how to convert it ('linear', 'conv' or 'copy')."""
  *modules, leaf = flax_path
  name = re.sub(r"layer_(\d+)", r"layer.\1", ".".join(modules))
  if modules == ["patch_embeddings"]:
    name = "embeddings.patch_embeddings"
  if not modules:  # cls_token, register_tokens: parameters of the top module.
    return f"embeddings.{leaf}", "copy"
  if leaf == "kernel":
    return f"{name}.weight", "conv" if modules == ["patch_embeddings"] else "linear"
  if leaf == "scale":
    return f"{name}.weight", "copy"
  return f"{name}.{leaf}", "copy"


def _to_flax(array: np.ndarray, kind: str) -> np.ndarray:
  if kind == "linear":  # (out, in) -> (in, out)
    return array.T
  if kind == "conv":  # OIHW -> HWIO
    return array.transpose(2, 3, 1, 0)
  return array


def _read_state_dict(folder: pathlib.Path) -> tuple[dict[str, np.ndarray], pathlib.Path]:
  single, index = folder / _WEIGHTS_NAME, folder / _WEIGHTS_INDEX_NAME
  if single.is_file():
    files = [single]
  elif index.is_file():
    try:
      weight_map = json.loads(index.read_text(encoding="utf-8"))["weight_map"]
      files = [folder / name for name in sorted(set(weight_map.values()))]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
      raise UserError(f"not a readable safetensors index ({e})", index) from e
  else:
    raise UserError(f"file not found (expected {_WEIGHTS_NAME} here)", single)
  state: dict[str, np.ndarray] = {}
  for path in files:
    if not path.is_file():
      raise UserError("file not found (named by the safetensors index)", path)
    try:
      state.update(load_file(os.fspath(path)))
    except Exception as e:  # safetensors raises its own error types for damaged files.
      raise UserError(f"cannot read safetensors weights ({e})", path) from e
  return state, files[0] if len(files) == 1 else index


def load_dinov3(folder: str | os.PathLike, dtype: Any = jnp.float32) -> tuple[DINOv3ViT, dict[str, Any]]:
  """Loads a Hugging Face DINOv3 ViT checkpoint folder (config.json + model.safetensors).

  Args:
    folder: the checkpoint folder, e.g. a download of `facebook/dinov3-vitb16-pretrain-lvd1689m`.
    dtype: compute dtype of the returned module (parameters are float32 whatever the file holds).

  Returns:
    `(module, variables)`; `module.apply(variables, pixels_BxHxWx3)` runs it.

  Raises:
    UserError: no such folder or file, a config of another model type, or a weight that is missing, unexpected
      or of the wrong shape for the config (the message names the file and the key).
  """
  folder = pathlib.Path(folder)
  if not folder.is_dir():
    raise UserError("not a folder", folder)
  config = DINOv3Config.from_hf_json(folder / _CONFIG_NAME)
  state, weights_path = _read_state_dict(folder)
  module = DINOv3ViT(config, dtype=dtype)
  p = config.patch_size
  shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), jnp.zeros((1, p, p, config.num_channels)))
  used = set()
  flat: dict[tuple[str, ...], jax.Array] = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(shapes["params"])[0]:
    flax_path = tuple(k.key for k in path)
    key, kind = _hf_key(flax_path)
    if key not in state:
      raise UserError(f"missing weight {key!r}", weights_path)
    array = _to_flax(np.asarray(state[key], dtype=np.float32), kind)
    if array.shape != leaf.shape:
      raise UserError(f"weight {key!r} has shape {tuple(state[key].shape)}, which does not fit config.json",
                      weights_path)
    flat[flax_path] = jnp.asarray(array)
    used.add(key)
  unexpected = sorted(set(state) - used - _UNUSED_KEYS)
  if unexpected:
    raise UserError(f"unexpected weight {unexpected[0]!r}: the checkpoint does not match config.json",
                    weights_path)
  return module, {"params": traverse_util.unflatten_dict(flat)}


# ----------------------------------------------------------------------------------------------------------------
# The video encoder.


class DINOv3VideoEncoder(nn.Module):
  """Frozen DINOv3 as a `VideoEncoder`: uint8 frames (B, T, H, W, 3) -> `VideoFeatures` of patch tokens.

  Frames are resized to `image_size` (the paper uses 512 x 512: 32 x 32 = 1024 tokens per frame), normalised
  and encoded frame by frame, `frames_per_batch` frames per ViT call (bounds memory; None: all at once); CLS and
  register tokens are dropped. Tokens come back in the compute dtype, outside the gradient. The ViT's parameters
  sit under `vit`; `load_dinov3_video_encoder` fills them from a checkpoint.

  Attributes:
    config: the ViT architecture.
    image_size: frame size fed to the ViT (int: square; None: the input size), rounded to the patch size.
    frames_per_batch: frames per ViT call.
    dtype: compute dtype (parameters stay float32).
  """

  config: DINOv3Config
  image_size: int | tuple[int, int] | None = 512
  frames_per_batch: int | None = 16
  dtype: Any = jnp.float32

  @property
  def embed_dim(self) -> int:
    return self.config.hidden_size

  @property
  def patch_size(self) -> int:
    return self.config.patch_size

  def setup(self):
    self.vit = DINOv3ViT(self.config, dtype=self.dtype)

  def grid_hw(self, height: int, width: int) -> tuple[int, int]:
    """Token grid (h, w) for input frames of the given size."""
    h, w = target_size(height, width, self.config.patch_size, self.image_size)
    return h // self.config.patch_size, w // self.config.patch_size

  def __call__(self, frames_BxTxHxWx3: jax.Array) -> VideoFeatures:
    if frames_BxTxHxWx3.ndim != 5 or frames_BxTxHxWx3.shape[-1] != 3:
      raise ValueError(f"expected frames (B, T, H, W, 3), got shape {frames_BxTxHxWx3.shape}")
    batch, time, height, width = frames_BxTxHxWx3.shape[:4]
    size_hw = target_size(height, width, self.config.patch_size, self.image_size)
    grid_hw = (size_hw[0] // self.config.patch_size, size_hw[1] // self.config.patch_size)
    num_frames = batch * time
    pixels_NxHxWx3 = preprocess_frames(frames_BxTxHxWx3.reshape(num_frames, height, width, 3), size_hw)
    pixels_NxHxWx3 = pixels_NxHxWx3.astype(self.dtype)
    chunk = self.frames_per_batch or num_frames
    if chunk >= num_frames or self.is_initializing():
      tokens_NxLxC = self.vit(pixels_NxHxWx3)
    else:
      num_chunks = -(-num_frames // chunk)
      pad = num_chunks * chunk - num_frames
      padded = jnp.pad(pixels_NxHxWx3, ((0, pad), (0, 0), (0, 0), (0, 0)))
      chunks_GxCxHxWx3 = padded.reshape((num_chunks, chunk) + padded.shape[1:])

      def body(mdl, carry, pixels_CxHxWx3):
        return carry, mdl.vit(pixels_CxHxWx3)

      scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False})
      _, tokens_GxCxLxC = scan(self, None, chunks_GxCxHxWx3)
      tokens_NxLxC = tokens_GxCxLxC.reshape((num_chunks * chunk,) + tokens_GxCxLxC.shape[2:])[:num_frames]
    patches_NxKxC = tokens_NxLxC[:, self.config.num_prefix_tokens:]
    tokens_BxTxKxC = patches_NxKxC.reshape(batch, time, grid_hw[0] * grid_hw[1], self.config.hidden_size)
    return VideoFeatures(tokens=jax.lax.stop_gradient(tokens_BxTxKxC), grid_hw=grid_hw)


def load_dinov3_video_encoder(folder: str | os.PathLike, image_size: int | tuple[int, int] | None = 512,
                              frames_per_batch: int | None = 16, dtype: Any = jnp.float32
                              ) -> tuple[DINOv3VideoEncoder, dict[str, Any]]:
  """`load_dinov3`, wrapped as a `DINOv3VideoEncoder` and its variables (`{"params": {"vit": ...}}`)."""
  vit, variables = load_dinov3(folder, dtype=dtype)
  encoder = DINOv3VideoEncoder(vit.config, image_size=image_size, frames_per_batch=frames_per_batch, dtype=dtype)
  return encoder, {"params": {"vit": variables["params"]}}
