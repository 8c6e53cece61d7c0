"""The typed training configuration that an experiment file's ConfigDict is turned into."""

from __future__ import annotations

import dataclasses
from typing import Literal

from blarm_jax.system import SystemConfig


@dataclasses.dataclass(frozen=True)
class DataConfig:
  # a prepared dataset (python -m blarm_jax.data.prepare), or several separated by commas: their 'train' splits
  train_dir: str = ""
  eval_dir: str = ""  # dataset(s) as train_dir whose 'eval' split is scored periodically ("" = train_dir)
  batch_size: int = 8  # global, over all devices and hosts
  num_points: int = 1024  # sampled surface points per example (<= stored); queries and supervision
  num_workers: int = 0
  use_cached_features: bool = False  # read cached frozen-encoder tokens instead of frames / points
  brightness: float = 0.1
  contrast: float = 0.1
  eval_examples: int = 16

  def validate(self):
    if not self.train_dir:
      raise ValueError("data.train_dir must name a prepared dataset")
    if self.batch_size < 1 or self.num_points < 8:
      raise ValueError("data.batch_size must be >= 1 and data.num_points >= 8")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  learning_rate: float = 2e-3  # the paper: Adam, 2e-3, gradient clipping
  schedule: Literal["constant", "cosine"] = "constant"
  warmup_steps: int = 0
  end_learning_rate_factor: float = 0.01  # cosine decays to this fraction of the peak
  clip_norm: float = 1.0
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8
  weight_decay: float = 0.0


@dataclasses.dataclass(frozen=True)
class LossConfig:
  rec_weight: float = 3.0  # lambda_rec
  ent_weight: float = 1e-3  # lambda_ent
  con_weight: float = 0.3  # lambda_con
  theta_pos: float = 0.9
  theta_neg: float = 0.5
  tau: float = 1.0
  static_threshold: float = 1e-3  # delta of the static indicator, in unit-box units per frame
  mining_points: int = 512  # points per example among which contrastive pairs are mined (an NxN similarity)
  num_anchors: int = 128
  num_negatives: int = 16
  hard_fraction: float = 0.5


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  system: SystemConfig
  data: DataConfig
  optim: OptimConfig
  loss: LossConfig
  steps: int = 1000
  seed: int = 0
  log_every: int = 10
  eval_every: int = 200
  checkpoint_every: int = 200
  keep_checkpoints: int = 3

  def validate(self):
    for name in ("steps", "log_every", "eval_every", "checkpoint_every", "keep_checkpoints"):
      if getattr(self, name) < 1:
        raise ValueError(f"{name} must be >= 1")
