"""Helpers shared by the inference and demo tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import numpy as np

from blarm_jax.model.config import ModelConfig
from blarm_jax.system import SystemConfig, build_system

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_SIZE = 32


def tiny_system_config(max_frames: int = 8) -> SystemConfig:
  return SystemConfig(model=ModelConfig.tiny(dropout=0.0, max_frames=max_frames, skin_query_chunk=256),
                      video_width=32, video_depth=1, video_heads=4, patch_size=8, shape_width=32, shape_depth=1,
                      shape_heads=4, shape_num_latents=16, image_size=TINY_SIZE, num_points=128)


def tiny_params(cfg: SystemConfig, seed: int = 0):
  """Random parameters of the system's shapes, drawn in numpy (compiling `init` takes half a minute on a busy
  2-core machine): kernels N(0, 1/fan_in), LayerNorm scales near 1, small biases and embeddings. The rigid head's
  last layers get noticeable weights, so the transforms are far from identity and depend on the input (an
  untrained head outputs identities and would hide frame or coordinate mix-ups)."""
  system = build_system(cfg)
  s = cfg.image_size
  shapes = jax.eval_shape(lambda key: system.init(key, frames=np.zeros((1, 2, s, s, 3), np.uint8),
                                                  points=np.zeros((1, 16, 3), np.float32),
                                                  normals=np.zeros((1, 16, 3), np.float32))["params"],
                          jax.random.PRNGKey(seed))
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = path[-1].key
    if name == "kernel":
      value = rng.normal(0.0, 1.0 / np.sqrt(np.prod(leaf.shape[:-1])), leaf.shape)
    elif name == "scale":
      value = 1.0 + rng.normal(0.0, 0.05, leaf.shape)
    elif name == "bias":
      value = rng.normal(0.0, 0.05, leaf.shape)
    else:  # learned queries, latents, embeddings
      value = rng.normal(0.0, 0.5, leaf.shape)
    return value.astype(np.float32)

  params = jax.tree_util.tree_map_with_path(draw, shapes)
  head = params["network"]["rigid_head"]
  for name, scale in (("rotation", 0.15), ("translation", 0.03)):
    head[name]["fc2"]["kernel"] = rng.normal(0.0, scale, head[name]["fc2"]["kernel"].shape).astype(np.float32)
  return params


def make_tiny_bundle(folder: str, max_frames: int = 8, fps: float = 24.0, seed: int = 0) -> str:
  from blarm_jax.model_io import save_bundle
  from blarm_jax.typed_config import to_dict

  cfg = tiny_system_config(max_frames)
  save_bundle(folder, to_dict(cfg), tiny_params(cfg, seed), extra={"fps": fps})
  return folder


def synthetic_frames(num_frames: int, height: int, width: int, seed: int = 0) -> np.ndarray:
  """A moving colored disc on white: structured frames whose content changes over time."""
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[0:height, 0:width]
  color = rng.integers(0, 200, 3)
  frames = np.full((num_frames, height, width, 3), 255, np.uint8)
  for t in range(num_frames):
    cy = height * (0.5 + 0.25 * np.sin(0.4 * t))
    cx = width * (0.5 + 0.25 * np.cos(0.3 * t))
    disc = (yy - cy) ** 2 + (xx - cx) ** 2 < (0.2 * min(height, width)) ** 2
    frames[t][disc] = color
  return frames


def box_mesh() -> tuple[np.ndarray, np.ndarray]:
  """An elongated, subdivided box (every face split into 4) so that weights and normals vary over vertices."""
  import trimesh

  box = trimesh.creation.box(extents=(1.0, 0.5, 0.3))
  box = box.subdivide().subdivide()
  verts = np.asarray(box.vertices, np.float32) + np.float32([0.3, -0.2, 0.1])
  return verts, np.asarray(box.faces, np.int32)


def write_obj(path: str, verts: np.ndarray, faces: np.ndarray) -> str:
  with open(path, "w") as f:
    for v in verts:
      f.write(f"v {float(v[0])!r} {float(v[1])!r} {float(v[2])!r}\n")
    for face in faces:
      f.write(f"f {face[0] + 1} {face[1] + 1} {face[2] + 1}\n")
  return path


def run_cli(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu", **(env or {}))
  return subprocess.run([sys.executable, "-m", "blarm_jax.infer", *args], capture_output=True, text=True,
                        timeout=timeout, env=env, cwd=REPO)
