"""Small datasets written straight to shards (no rendering) and a tiny training config, for the training tests."""

from __future__ import annotations

import json
import os

import numpy as np
from array_record.python.array_record_module import ArrayRecordWriter

from blarm_jax.data import pipeline, prepare


def two_part_example(seed: int, num_frames: int = 4, num_points: int = 96, image: int = 32) -> dict[str, np.ndarray]:
  """Points in a box; the half with x > 0 turns about the z axis through the origin, the whole object translates.

  The frames are a fixed random image per frame (the network can tell frames apart); the geometry is exact.
  """
  rng = np.random.default_rng(seed)
  points = rng.uniform(-0.5, 0.5, size=(num_points, 3)).astype(np.float32)
  normals = rng.normal(size=(num_points, 3)).astype(np.float32)
  normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
  moving = points[:, 0] > 0
  traj = []
  for t in range(num_frames):
    angle = 0.6 * t / max(num_frames - 1, 1) * (1 if seed % 2 == 0 else -1)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
    frame = np.where(moving[:, None], points @ rot.T, points)
    # Frame 0 is shifted too: an exact zero error at the identity init would make the L1 gradient a coin toss.
    traj.append(frame + np.array([0.05 * (t + 1), 0.02, -0.03], np.float32))
  frames = rng.integers(0, 256, size=(num_frames, image, image, 3), dtype=np.uint8)
  return {"frames": frames, "points": points, "normals": normals, "trajectories": np.stack(traj).astype(np.float32),
          "part_labels": moving.astype(np.int32)}


def write_dataset(out_dir: str, examples_by_split: dict[str, list[dict[str, np.ndarray]]]) -> str:
  os.makedirs(out_dir, exist_ok=True)
  for split, examples in examples_by_split.items():
    name = prepare.shard_name(split, 0)
    writer = ArrayRecordWriter(os.path.join(out_dir, name), "group_size:1")
    for e in examples:
      writer.write(pipeline.encode_example(e))
    writer.close()
    meta = {"file": name, "split": split, "num_examples": len(examples),
            "sha256": prepare._file_sha256(os.path.join(out_dir, name)), "inputs": [], "skipped": []}
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
      json.dump(meta, f)
  prepare.write_manifest(out_dir, prepare.PrepareConfig())
  return out_dir


def tiny_config(train_dir: str, steps: int = 10, batch_size: int = 4, dropout: float = 0.05):
  """A network of a few thousand parameters on the two-part toy data (4 frames, 32 px, 64 points)."""
  from blarm_jax.train.defaults import base_config
  cfg = base_config()
  m = cfg.system.model
  m.num_components, m.width, m.head_dim, m.num_motion_blocks, m.num_geometry_blocks = 4, 32, 8, 1, 1
  m.mlp_ratio, m.dropout, m.max_frames, m.skin_query_chunk = 2.0, dropout, 4, 64
  m.pos_num_freqs, m.normal_num_freqs, m.visual_pos_dim = 4, 2, 8
  s = cfg.system
  s.video_width, s.video_depth, s.video_heads, s.patch_size, s.image_size = 32, 1, 2, 8, 32
  s.shape_width, s.shape_depth, s.shape_heads, s.shape_num_latents, s.num_points = 32, 1, 2, 8, 64
  cfg.data.train_dir = train_dir
  cfg.data.batch_size = batch_size
  cfg.data.num_points = 64
  cfg.data.eval_examples = 2
  cfg.loss.mining_points, cfg.loss.num_anchors, cfg.loss.num_negatives = 64, 16, 4
  cfg.optim.learning_rate = 3e-3
  cfg.steps, cfg.log_every, cfg.eval_every, cfg.checkpoint_every = steps, 1, 1000, 1000
  return cfg
