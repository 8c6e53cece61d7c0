"""The frozen encoders of a system config: finding, checking and loading their weights.

A `SystemConfig` names a frozen encoder by kind ("dinov3", "triposg") and its weights by folder (`dinov3_path`,
`triposg_path`). Training needs the weights only for an input that is not cached: when the examples hold
`video_tokens` / `shape_tokens` (written by `python -m blarm_jax.features`), the encoder is not built at all, and a
weight folder that is set is only compared with the one the cache was made with (its config hash, in the cached
dataset's manifest).

Every check reads config files only, so a wrong folder is reported before any weights are read or anything is
compiled:

- a weight path that is set must be a folder holding the right model: a DINOv3 ViT in the Hugging Face layout
  (`config.json` with model_type "dinov3_vit" + `model.safetensors`), or a TripoSG VAE in the official layout
  (`vae/config.json` with _class_name "TripoSGVAEModel" + `vae/diffusion_pytorch_model.safetensors`);
- `dinov3_variant` (e.g. "vitl16") pins the DINOv3 size: a checkpoint, or cached tokens, of another width is refused;
- the DINOv3 patch size must be `SystemConfig.patch_size`, and cached video tokens must lie on the config's grid.

The loaded parameters go under the system's `video_encoder` / `shape_encoder` (`params_to_insert`); the training
loop puts them into the train state after init and keeps the optimizer off them (`BLARMSystem.trainable_mask`), the
runner merges them with a bundle's own parameters.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax.numpy as jnp

from blarm_jax.backbones.dinov3 import load_dinov3_video_encoder
from blarm_jax.backbones.triposg import load_triposg_shape_encoder
from blarm_jax.errors import UserError

if TYPE_CHECKING:  # blarm_jax.system builds its encoders from this package: a runtime import would be a circle
  from blarm_jax.system import SystemConfig

# DINOv3 sizes by the name part of the released checkpoints (`facebook/dinov3-<variant>-pretrain-lvd1689m`):
# (hidden_size, num_hidden_layers). The paper's 512 x 512 frames give 32 x 32 patch tokens with any of them.
DINOV3_VARIANTS: dict[str, tuple[int, int]] = {
    "vits16": (384, 12),
    "vits16plus": (384, 12),
    "vitb16": (768, 12),
    "vitl16": (1024, 24),
    "vith16plus": (1280, 32),
    "vit7b16": (4096, 40),
}
DINOV3_MODEL_TYPE = "dinov3_vit"
TRIPOSG_CLASS_NAME = "TripoSGVAEModel"


# ----------------------------------------------------------------------------------------------------------------
# What a folder holds.


def _read_json(path: pathlib.Path) -> dict[str, Any] | None:
  try:
    raw = json.loads(path.read_text(encoding="utf-8"))
  except (OSError, ValueError):
    return None
  return raw if isinstance(raw, dict) else None


def triposg_config_path(folder: str | os.PathLike) -> pathlib.Path:
  """The VAE config of a TripoSG folder: `vae/config.json` (official layout) or `config.json` (the vae folder)."""
  folder = pathlib.Path(folder)
  nested = folder / "vae" / "config.json"
  return nested if nested.is_file() else folder / "config.json"


def describe_folder(folder: str | os.PathLike) -> str:
  """"dinov3", "triposg", or words saying what else the folder holds (for error messages)."""
  folder = pathlib.Path(folder)
  for path in (folder / "config.json", folder / "vae" / "config.json"):
    raw = _read_json(path)
    if raw is None:
      continue
    if raw.get("model_type") == DINOV3_MODEL_TYPE:
      return "dinov3"
    if raw.get("_class_name") == TRIPOSG_CLASS_NAME:
      return "triposg"
    if "model_type" in raw:
      return f"a transformers model of type {raw['model_type']!r}"
    if "_class_name" in raw:
      return f"a diffusers {raw['_class_name']!r}"
  if (folder / "model_index.json").is_file():
    return "a diffusers pipeline without a TripoSG VAE"
  return "no model config (no config.json or vae/config.json)"


_WHAT = {"dinov3": "a DINOv3 ViT checkpoint", "triposg": "a TripoSG VAE"}
_LAYOUT = {"dinov3": "config.json + model.safetensors, e.g. a download of facebook/dinov3-vitl16-pretrain-lvd1689m",
           "triposg": "vae/config.json + vae/diffusion_pytorch_model.safetensors, e.g. a download of VAST-AI/TripoSG"}
_FIELD = {"dinov3": "system.dinov3_path", "triposg": "system.triposg_path"}


def check_folder(folder: str | os.PathLike, kind: str, field: str | None = None) -> pathlib.Path:
  """Raises a UserError unless `folder` holds a model of `kind` ("dinov3" or "triposg"); returns it as a Path.

  `field` names the setting that gave the folder in the message (default: the SystemConfig field).
  """
  folder, field = pathlib.Path(folder), field or _FIELD[kind]
  if not folder.is_dir():
    raise UserError(f"not a folder: {field} must name {_WHAT[kind]} ({_LAYOUT[kind]})", folder)
  found = describe_folder(folder)
  if found != kind:
    found_words = _WHAT.get(found, found)
    raise UserError(f"holds {found_words}, not {_WHAT[kind]} ({_LAYOUT[kind]}): check {field}", folder)
  return folder


def check_dinov3_variant(folder: str | os.PathLike, variant: str) -> None:
  """The checkpoint in `folder` has the size of `variant` ("" accepts any)."""
  if not variant:
    return
  if variant not in DINOV3_VARIANTS:
    raise UserError(f"system.dinov3_variant {variant!r} is not one of {sorted(DINOV3_VARIANTS)} (or '' for any)")
  raw = _read_json(pathlib.Path(folder) / "config.json") or {}
  got = (raw.get("hidden_size"), raw.get("num_hidden_layers"))
  want = DINOV3_VARIANTS[variant]
  if got != want:
    raise UserError(f"holds a DINOv3 with hidden_size {got[0]} and {got[1]} layers; system.dinov3_variant "
                    f"{variant!r} needs {want[0]} and {want[1]}", pathlib.Path(folder) / "config.json")


def config_sha256(folder: str | os.PathLike, kind: str) -> str:
  """Hash of the model's config file: what the cached features' manifest records to name the encoder."""
  path = pathlib.Path(folder) / "config.json" if kind == "dinov3" else triposg_config_path(folder)
  return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------------------------------------
# Loading.


def open_dinov3(folder: str | os.PathLike, *, image_size: int, variant: str = "", patch_size: int | None = None,
                dtype: Any = None, field: str | None = None) -> tuple[nn.Module, dict[str, Any]]:
  """A checked, loaded `DINOv3VideoEncoder` for `image_size` frames and its params (`{"vit": ...}`)."""
  folder = check_folder(folder, "dinov3", field)
  check_dinov3_variant(folder, variant)
  raw = _read_json(folder / "config.json") or {}
  got_patch = raw.get("patch_size", 16)
  if patch_size is not None and got_patch != patch_size:
    raise UserError(f"holds a DINOv3 with patch size {got_patch}; system.patch_size is {patch_size}",
                    folder / "config.json")
  encoder, variables = load_dinov3_video_encoder(folder, image_size=image_size, dtype=dtype or jnp.float32)
  return encoder, variables["params"]


def open_triposg(folder: str | os.PathLike, *, dtype: Any = None, field: str | None = None
                 ) -> tuple[nn.Module, dict[str, Any]]:
  """A checked, loaded `TripoSGShapeEncoder` (latent-mean features, TripoSG's 2048 tokens) and its params."""
  folder = check_folder(folder, "triposg", field)
  encoder, variables = load_triposg_shape_encoder(folder, dtype=dtype or jnp.float32)
  return encoder, variables["params"]


def require_path(path: str, kind: str, encoder_field: str) -> None:
  if not path:
    raise UserError(f"{_FIELD[kind]} is empty, but system.{encoder_field} is {kind!r} and the examples hold no "
                    f"cached tokens for it: set it to the folder of {_WHAT[kind]}, or cache the features with "
                    "`python -m blarm_jax.features` and train with data.use_cached_features=True")


def load_frozen_encoders(system_cfg: SystemConfig, *, video: bool = True, shape: bool = True
                         ) -> tuple[nn.Module | None, nn.Module | None, dict[str, Any]]:
  """The frozen encoders `system_cfg` names, loaded from its weight paths.

  Args:
    system_cfg: the system; only kinds "dinov3" / "triposg" load anything.
    video / shape: False skips that encoder (its tokens are cached).

  Returns:
    `(video_encoder or None, shape_encoder or None, params_to_insert)`: the modules for `build_system` and
    `{"video_encoder": ..., "shape_encoder": ...}` (the loaded ones only) for the system's params.

  Raises:
    UserError: a needed path that is empty, not a folder, or holds another model (or another DINOv3 size).
  """
  video_encoder = shape_encoder = None
  params: dict[str, Any] = {}
  dtype = system_cfg.model.compute_dtype
  if video and system_cfg.video_encoder == "dinov3":
    require_path(system_cfg.dinov3_path, "dinov3", "video_encoder")
    video_encoder, params["video_encoder"] = open_dinov3(
        system_cfg.dinov3_path, image_size=system_cfg.image_size, variant=system_cfg.dinov3_variant,
        patch_size=system_cfg.patch_size, dtype=dtype)
  if shape and system_cfg.shape_encoder == "triposg":
    require_path(system_cfg.triposg_path, "triposg", "shape_encoder")
    shape_encoder, params["shape_encoder"] = open_triposg(system_cfg.triposg_path, dtype=dtype)
  return video_encoder, shape_encoder, params
