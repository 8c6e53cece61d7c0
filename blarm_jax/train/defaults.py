"""The base ConfigDict that experiment files start from: every field of `TrainConfig`, at its default."""

from __future__ import annotations

import ml_collections

from blarm_jax.model.config import ModelConfig
from blarm_jax.system import SystemConfig
from blarm_jax.train.config import DataConfig, LossConfig, OptimConfig, TrainConfig
from blarm_jax.typed_config import to_dict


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
  # Each frame's change since the clip's first frame as three more input channels: the small encoder learns
  # motion from it within this budget (without it the recipe stayed at the static mesh's error).
  s.video_frame_difference = True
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
  cfg.steps = 2400
  cfg.log_every = 25
  cfg.eval_every = 500
  cfg.checkpoint_every = 250
  return cfg


# The weights the paper's configuration expects, relative to the working directory (gated downloads: the user
# brings the files). Override with --config.system.dinov3_path=... / --config.system.triposg_path=...
PAPER_DINOV3_PATH = "weights/dinov3-vitl16-pretrain-lvd1689m"
PAPER_TRIPOSG_PATH = "weights/TripoSG"


def paper_config(arg: str = "") -> ml_collections.ConfigDict:
  """The paper's recipe (sec. 3 and appendix C), for experiments/configs/paper.py and its ablations.

  Network: `ModelConfig.paper(use_part_features=True)` (J = 32, width 512, 16 motion blocks, head dim 64, dropout
  0.05, PartField features in the skinning descriptors). Frozen encoders: DINOv3 ViT-L/16,
  `facebook/dinov3-vitl16-pretrain-lvd1689m` (the paper names no size: this is a choice, held in the config field
  `system.dinov3_variant`), on 512 x 512 frames (32 x 32 patch tokens), TripoSG's VAE encoder on 10,000 surface
  points. Adam at 2e-3 with gradient clipping (norm 1: the paper gives no value), lambda_rec / ent / con = 3 /
  0.001 / 0.3, 16-frame windows. Not in the paper, chosen here: a global batch of 64 (8 per GPU on 8 GPUs), a
  constant learning rate, no colour jitter (cached features cannot have it), and 156,250 steps = 1000 epochs of
  ~10k windows.

  `arg`, comma-separated: "" trains on cached features (`python -m blarm_jax.features`) in data/paper_features;
  "online" runs the frozen encoders inside the step on the frames of data/paper; "quick" makes it a 20-step run.
  """
  flags = {a.strip() for a in arg.split(",") if a.strip()}
  unknown = flags - {"online", "quick"}
  if unknown:
    raise ValueError(f"unknown paper config variant(s) {sorted(unknown)}: use 'online' and/or 'quick'")
  cfg = base_config()
  cfg.system.model.update(to_dict(ModelConfig.paper(use_part_features=True)))
  s = cfg.system
  s.video_encoder = "dinov3"
  s.dinov3_path = PAPER_DINOV3_PATH
  s.dinov3_variant = "vitl16"
  s.patch_size = 16
  s.image_size = 512
  s.shape_encoder = "triposg"
  s.triposg_path = PAPER_TRIPOSG_PATH
  s.num_points = 10_000
  d = cfg.data
  d.train_dir = "data/paper" if "online" in flags else "data/paper_features"
  d.use_cached_features = "online" not in flags
  d.batch_size = 64
  d.num_points = 10_000  # every stored point: the shape encoder's input, the skinning queries and the supervision
  d.brightness = 0.0
  d.contrast = 0.0
  d.num_workers = 8
  d.eval_examples = 64
  o = cfg.optim
  o.learning_rate = 2e-3
  o.schedule = "constant"
  o.clip_norm = 1.0
  loss = cfg.loss
  loss.rec_weight, loss.ent_weight, loss.con_weight = 3.0, 1e-3, 0.3
  loss.theta_pos, loss.theta_neg, loss.tau = 0.9, 0.5, 1.0
  cfg.steps = 156_250
  cfg.log_every = 50
  cfg.eval_every = 2000
  cfg.checkpoint_every = 1000
  if "quick" in flags:
    cfg.steps, cfg.log_every, cfg.eval_every, cfg.checkpoint_every = 20, 1, 10, 10
  return cfg
