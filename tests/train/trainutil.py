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
    traj.append(frame + np.array([0.05 * t, 0.0, 0.0], np.float32))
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
