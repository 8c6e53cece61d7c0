"""The base ConfigDict that experiment files start from: every field of `TrainConfig`, at its default."""

from __future__ import annotations

import ml_collections

from blarm_jax.system import SystemConfig
from blarm_jax.train.config import DataConfig, LossConfig, OptimConfig, TrainConfig
from blarm_jax.train.typed_config import to_dict


def base_config() -> ml_collections.ConfigDict:
  """All fields present, so a command-line override of any of them works and a typo is an error."""
  cfg = TrainConfig(system=SystemConfig(), data=DataConfig(train_dir="data/train"), optim=OptimConfig(),
                    loss=LossConfig())
  return ml_collections.ConfigDict(to_dict(cfg))


def demo_config() -> ml_collections.ConfigDict:
  """The bundled model's recipe: small trainable encoders, sized to train on 2 CPU cores in about an hour."""
  cfg = base_config()
  m = cfg.system.model
  m.num_components = 12  # root + 11: the synthetic objects have 2-10 parts
  m.width = 96
  m.head_dim = 24
  m.num_motion_blocks = 3
  m.num_geometry_blocks = 1
  m.mlp_ratio = 2.0
  m.dropout = 0.0
  m.max_frames = 16
  m.skin_query_chunk = 2048
  m.pos_num_freqs = 6
  m.normal_num_freqs = 3
  m.visual_pos_dim = 16
  s = cfg.system
  s.video_encoder = "small"
  s.video_width = 96
  s.video_depth = 2
  s.video_heads = 4
  s.patch_size = 8
  s.image_size = 64
  s.shape_encoder = "small"
  s.shape_width = 96
  s.shape_depth = 1
  s.shape_heads = 4
  s.shape_num_latents = 32
  s.num_points = 512
  d = cfg.data
  d.train_dir = "data/demo"
  d.batch_size = 8
  d.num_points = 512
  d.eval_examples = 32
  cfg.loss.mining_points = 512
  cfg.loss.num_anchors = 128
  cfg.optim.learning_rate = 1e-3
  cfg.optim.schedule = "cosine"
  cfg.optim.warmup_steps = 100
  cfg.steps = 4000
  cfg.log_every = 25
  cfg.eval_every = 500
  cfg.checkpoint_every = 250
  return cfg
