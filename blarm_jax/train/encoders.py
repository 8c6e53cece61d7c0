"""Which frozen encoders a training run builds for the examples at hand, and the checks of its weight paths and
cached tokens against the system config (the loading itself is `blarm_jax.backbones.frozen`)."""

from __future__ import annotations

from typing import Any, Mapping

import flax.linen as nn
import numpy as np

from blarm_jax.backbones.frozen import (DINOV3_VARIANTS, require_path, check_dinov3_variant, check_folder,
                                        config_sha256, load_frozen_encoders)
from blarm_jax.data import pipeline
from blarm_jax.errors import UserError
from blarm_jax.system import SystemConfig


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
      require_path("", "dinov3", "video_encoder")
  if s.shape_encoder == "triposg":
    if s.triposg_path:
      check_folder(s.triposg_path, "triposg")
    elif not use_cached_features:
      require_path("", "triposg", "shape_encoder")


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
