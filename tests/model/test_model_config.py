"""ModelConfig: presets hold the paper's numbers; validate() names the bad field."""

from __future__ import annotations

import dataclasses

import pytest

from blarm_jax.model.config import ModelConfig


def test_paper_preset_has_the_papers_numbers():
  cfg = ModelConfig.paper()
  assert (cfg.num_components, cfg.width, cfg.num_motion_blocks, cfg.head_dim, cfg.dropout) == (32, 512, 16, 64, 0.05)
  assert cfg.num_heads == 8 and cfg.num_bones == 31 and cfg.skinning_temperature == 1.0
  assert ModelConfig.paper(use_part_features=True).part_feature_dim == 448
  assert ModelConfig.tiny().width < 64


@pytest.mark.parametrize("field,value", [
    ("num_components", 1), ("width", 0), ("head_dim", 7), ("num_motion_blocks", -1), ("dropout", 1.0),
    ("dropout", -0.1), ("skinning_temperature", 0.0), ("dtype", "float16"), ("attention", "axial"),
    ("representation", "mesh"), ("skin_query_chunk", 0), ("pos_num_freqs", -1), ("visual_pos_dim", 5),
    ("attention_impl", "flash"), ("mlp_ratio", 0.0), ("max_frames", 2.5), ("use_part_features", 1),
])
def test_validate_names_the_bad_field(field, value):
  cfg = dataclasses.replace(ModelConfig.tiny(), **{field: value})
  with pytest.raises(ValueError, match=f"ModelConfig.{field}="):
    cfg.validate()


def test_config_is_frozen_and_hashable():
  cfg = ModelConfig.tiny()
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.width = 8  # type: ignore[misc]
  assert hash(cfg) == hash(ModelConfig.tiny())
