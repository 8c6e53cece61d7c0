"""The frozen encoders of a system config: finding, checking and loading their weights, and checking cached tokens.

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
loop puts them into the train state after init and keeps the optimizer off them (`BLARMSystem.trainable_mask`).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
from typing import Any, Mapping

import flax.linen as nn
import numpy as np

from blarm_jax.errors import UserError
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

# Keys of an example that are bookkeeping of data preparation, not model inputs.
_NOT_MODEL_INPUTS = ("face_index", "barycentric", "source_item")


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
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from blarm_jax.backbones.dinov3 import load_dinov3_video_encoder  # pylint: disable=g-import-not-at-top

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
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from blarm_jax.backbones.triposg import load_triposg_shape_encoder  # pylint: disable=g-import-not-at-top

  folder = check_folder(folder, "triposg", field)
  encoder, variables = load_triposg_shape_encoder(folder, dtype=dtype or jnp.float32)
  return encoder, variables["params"]


def _need_path(path: str, kind: str, encoder_field: str) -> None:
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
    _need_path(system_cfg.dinov3_path, "dinov3", "video_encoder")
    video_encoder, params["video_encoder"] = open_dinov3(
        system_cfg.dinov3_path, image_size=system_cfg.image_size, variant=system_cfg.dinov3_variant,
        patch_size=system_cfg.patch_size, dtype=dtype)
  if shape and system_cfg.shape_encoder == "triposg":
    _need_path(system_cfg.triposg_path, "triposg", "shape_encoder")
    shape_encoder, params["shape_encoder"] = open_triposg(system_cfg.triposg_path, dtype=dtype)
  return video_encoder, shape_encoder, params


# ----------------------------------------------------------------------------------------------------------------
# Training: which encoders to build for the examples at hand.


def check_weight_paths(system_cfg: SystemConfig, use_cached_features: bool) -> None:
  """Config-file checks of every weight path the run uses, before any data is read or weights are loaded.

  A path that is set must hold the right model. An empty path is an error here only when no cached tokens can
  stand in for the encoder (`use_cached_features` off); otherwise the examples decide (`for_training`).
  """
  s = system_cfg
  if s.dinov3_variant and s.dinov3_variant not in DINOV3_VARIANTS:
    raise UserError(f"system.dinov3_variant {s.dinov3_variant!r} is not one of {sorted(DINOV3_VARIANTS)} "
                    "(or '' for any)")
  if s.video_encoder == "dinov3":
    if s.dinov3_path:
      check_folder(s.dinov3_path, "dinov3")
      check_dinov3_variant(s.dinov3_path, s.dinov3_variant)
    elif not use_cached_features:
      _need_path("", "dinov3", "video_encoder")
  if s.shape_encoder == "triposg":
    if s.triposg_path:
      check_folder(s.triposg_path, "triposg")
    elif not use_cached_features:
      _need_path("", "triposg", "shape_encoder")


def strip_unused(example: Mapping[str, Any], system_cfg: SystemConfig) -> dict[str, Any]:
  """The example without what the model does not read: preparation bookkeeping, and part features when the
  model does not use them (an ablation can then train on the same cached dataset)."""
  drop = set(_NOT_MODEL_INPUTS)
  if not system_cfg.model.use_part_features:
    drop.add("part_features")
  return {k: v for k, v in example.items() if k not in drop}


def _check_cached(system_cfg: SystemConfig, batch: Mapping[str, Any], record: Mapping[str, Any],
                  data_dir: str) -> None:
  s = system_cfg
  if "video_tokens" in batch:
    if s.video_encoder == "small":
      raise UserError("the examples hold cached video_tokens, which would bypass the trainable 'small' video "
                      "encoder: set system.video_encoder to 'dinov3' or 'precomputed', or data.use_cached_features "
                      "to False", data_dir)
    tokens_shape = tuple(batch["video_tokens"].shape)
    grid_h, grid_w = s.video_grid_hw
    if tokens_shape[-2] != grid_h * grid_w:
      raise UserError(f"cached video tokens have {tokens_shape[-2]} tokens per frame; system.image_size "
                      f"{s.image_size} with patch_size {s.patch_size} needs {grid_h}x{grid_w} = {grid_h * grid_w}",
                      data_dir)
    if s.dinov3_variant and tokens_shape[-1] != DINOV3_VARIANTS.get(s.dinov3_variant, (None,))[0]:
      raise UserError(f"cached video tokens are {tokens_shape[-1]} wide; system.dinov3_variant "
                      f"{s.dinov3_variant!r} makes {DINOV3_VARIANTS[s.dinov3_variant][0]}", data_dir)
    made_by = record.get("video")
    if s.video_encoder == "dinov3" and s.dinov3_path and made_by:
      if made_by.get("config_sha256") != config_sha256(s.dinov3_path, "dinov3"):
        raise UserError(f"the cached video tokens were made by the DINOv3 in {made_by.get('path')}, whose config "
                        f"differs from the one in system.dinov3_path={s.dinov3_path}", data_dir)
  if "shape_tokens" in batch:
    if s.shape_encoder == "small":
      raise UserError("the examples hold cached shape_tokens, which would bypass the trainable 'small' shape "
                      "encoder: set system.shape_encoder to 'triposg' or 'precomputed', or data.use_cached_features "
                      "to False", data_dir)
    made_by = record.get("shape")
    if s.shape_encoder == "triposg" and s.triposg_path and made_by:
      if made_by.get("config_sha256") != config_sha256(s.triposg_path, "triposg"):
        raise UserError(f"the cached shape tokens were made by the TripoSG in {made_by.get('path')}, whose config "
                        f"differs from the one in system.triposg_path={s.triposg_path}", data_dir)


def for_training(cfg: Any, batch: Mapping[str, Any]) -> tuple[nn.Module | None, nn.Module | None, dict[str, Any]]:
  """The frozen encoders a run needs for examples like `batch` (a `TrainConfig` and its first batch).

  An encoder is loaded only when its kind is frozen and its tokens are not in the batch. Raises a UserError (naming
  the dataset) when the examples cannot feed the configured system: no tokens for a "precomputed" encoder,
  cached tokens of another grid or encoder, or missing part features for a model that uses them.
  """
  from blarm_jax.data import pipeline  # pylint: disable=g-import-not-at-top

  s, data_dir = cfg.system, cfg.data.train_dir
  for folder in pipeline.data_dirs(data_dir):
    _check_cached(s, batch, pipeline.read_manifest(folder).get("features") or {}, folder)
  hint = "cache them with `python -m blarm_jax.features` and set data.use_cached_features=True"
  if "video_tokens" not in batch:
    if s.video_encoder == "precomputed":
      raise UserError(f"system.video_encoder is 'precomputed' but the examples hold no video_tokens: {hint}",
                      data_dir)
    if "frames" not in batch:
      raise UserError("the examples hold neither frames nor video_tokens (data.use_cached_features is "
                      f"{cfg.data.use_cached_features})", data_dir)
  if "shape_tokens" not in batch and s.shape_encoder == "precomputed":
    raise UserError(f"system.shape_encoder is 'precomputed' but the examples hold no shape_tokens: {hint}", data_dir)
  if s.model.use_part_features:
    if "part_features" not in batch:
      raise UserError("system.model.use_part_features is on but the examples hold no part_features: cache them "
                      "with `python -m blarm_jax.features --partfield DIR`", data_dir)
    width = np.shape(batch["part_features"])[-1]
    if width != s.model.part_feature_dim:
      raise UserError(f"the examples' part_features are {width} wide; system.model.part_feature_dim is "
                      f"{s.model.part_feature_dim}", data_dir)
  return load_frozen_encoders(s, video="video_tokens" not in batch, shape="shape_tokens" not in batch)
