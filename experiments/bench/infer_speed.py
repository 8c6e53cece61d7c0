"""End-to-end inference time for a 16-frame video, split into stages, at demo size and at paper size.

What runs is `blarm_jax.infer.run` itself (every stage the command runs, nothing skipped): decode the video file
and crop/resize its frames, load the mesh and sample its surface, the encoders (video + shape), the motion model
(geometry + motion encoders), skinning (rigid head, skinning weights at every vertex, blending) and the exports
(skinned GLB, morph GLB, 16 per-frame GLBs, npz; the preview, which renders, is timed apart).

- demo: the bundled model's recipe (`train.defaults.demo_config`: small trainable encoders, 64 px frames, 512
  points, J = 12, width 96, 3 motion blocks).
- paper: `ModelConfig.paper()` (J = 32, width 512, 16 motion blocks) with the paper's frozen encoders as
  architectures: DINOv3 ViT-L/16 (width 1024, 24 layers, 16 heads, 4 registers) at 512 x 512 (1024 patch tokens
  per frame) and the TripoSG VAE encoder (width 512, 8 layers, 2048 query tokens, latent mean of width 64) on
  10,000 surface points. Their weights are not needed for timing: every parameter is random (no encoder is
  swapped for a smaller one).
The input is the bundled Fox (1728 vertices), its "Walk" clip rendered at each model's frame size for 16 frames.
Each configuration runs twice: the first run includes compilation (`cold`), the second is the steady state
(`warm`). Wall seconds and CPU seconds (all threads of the process) per stage are reported with the CPU load
average: the cores are shared, so wall time depends on other load; on 2 cores, CPU seconds / 2 is about what an
otherwise idle machine would take for the compute-bound stages. The paper reports 3.13 s for a 16-frame video on an RTX 4080.

  .venv/bin/python experiments/bench/infer_speed.py [--only demo|paper]   # writes experiments/results/infer_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import tempfile
import time
from typing import Any

import jax
import numpy as np

from blarm_jax import demo, infer
from blarm_jax.backbones.dinov3 import DINOv3Config, DINOv3VideoEncoder
from blarm_jax.backbones.triposg import TripoSGConfig, TripoSGShapeEncoder
from blarm_jax.data.sequence import load_sequence
from blarm_jax.geometry import pad_frames
from blarm_jax.io import export, video as video_io
from blarm_jax.io.atomic import write_text
from blarm_jax.model.config import ModelConfig
from blarm_jax.runner import Runner
from blarm_jax.system import SystemConfig, build_system
from blarm_jax.train.config import TrainConfig
from blarm_jax.train.defaults import demo_config
from blarm_jax.typed_config import from_config

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "infer_speed.json"
FRAMES = 16
FPS = 24.0
STAGES = {  # reported stage -> the timings of `infer.run` it sums
    "video_decode": ("video_decode", "video_preprocess"),
    "mesh": ("mesh_load", "mesh_sampling"),
    "video_encoder": ("video_encoder",),
    "shape_encoder": ("shape_encoder",),
    "motion_model": ("motion_model",),
    "skinning": ("skinning",),
    "export": ("export_skinned", "export_morph", "export_frames", "export_npz"),
    "preview": ("export_preview",),
}


def random_params(shapes: Any, seed: int = 0) -> Any:
  """Random parameters of sensible scale: kernels N(0, 1/fan_in), norm scales 1, small biases and embeddings."""
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = getattr(path[-1], "key", "")
    if name == "kernel":
      std = 1.0 / np.sqrt(max(1, int(np.prod(leaf.shape[:-1]))))
    elif name == "scale":
      return np.ones(leaf.shape, leaf.dtype)
    else:
      std = 0.02
    return (rng.standard_normal(leaf.shape, dtype=np.float32) * np.float32(std)).astype(leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, shapes)


def count_params(tree: Any) -> int:
  return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(tree)))


def demo_setup() -> tuple[SystemConfig, Any, dict[str, Any]]:
  cfg = demo_config()
  cfg.data.train_dir = "unused"
  system_cfg = from_config(TrainConfig, cfg).system
  system = build_system(system_cfg)
  info = {"what": "demo recipe: small trainable encoders, 64 px frames, 512 points", "encoders": "small"}
  return system_cfg, system, info


def paper_setup() -> tuple[SystemConfig, Any, dict[str, Any]]:
  system_cfg = SystemConfig(model=ModelConfig.paper(), video_encoder="dinov3", shape_encoder="triposg",
                            patch_size=16, image_size=512, num_points=10_000)
  vit = DINOv3Config(patch_size=16, hidden_size=1024, intermediate_size=4096, num_hidden_layers=24,
                     num_attention_heads=16, num_register_tokens=4)
  video_encoder = DINOv3VideoEncoder(vit, image_size=512, frames_per_batch=FRAMES)
  shape_encoder = TripoSGShapeEncoder(TripoSGConfig(), features="latent_mean", num_tokens=2048)
  system = build_system(system_cfg, video_encoder=video_encoder, shape_encoder=shape_encoder)
  info = {"what": "paper network (ModelConfig.paper) with DINOv3 ViT-L/16 at 512 px and the TripoSG VAE encoder "
                  "on 10,000 points, all parameters random",
          "encoders": {"video": "dinov3 ViT-L/16 (width 1024, 24 layers), 512 px", "shape": "TripoSG encoder "
                       "(width 512, 8 layers, 2048 tokens)"}}
  return system_cfg, system, info


def make_runner(system_cfg: SystemConfig, system, info: dict[str, Any]) -> Runner:
  size = system_cfg.image_size
  n = system_cfg.num_points
  shapes = jax.eval_shape(lambda key: system.init(key, frames=np.zeros((1, 2, size, size, 3), np.uint8),
                                                  points=np.zeros((1, n, 3), np.float32),
                                                  normals=np.zeros((1, n, 3), np.float32))["params"],
                          jax.random.PRNGKey(0))
  info["param_count"] = count_params(shapes)
  info["param_count_by_part"] = {k: count_params(v) for k, v in shapes.items()}
  return Runner(system_cfg, random_params(shapes), fps=FPS, system=system)


def write_inputs(folder: str, size: int) -> tuple[str, str]:
  seq = load_sequence(demo.EXAMPLE, clip="Walk", fps=FPS).window(0, FRAMES)
  frames, _ = demo.render_input_video(seq, size, demo.demo_view())
  frames = pad_frames(frames, FRAMES)  # hold the last pose: the timings are for exactly 16 frames
  video = os.path.join(folder, f"walk_{size}.mp4")
  video_io.write_mp4(video, frames, FPS)
  mesh = os.path.join(folder, "fox.glb")
  export.write_morph_glb(mesh, seq.vertices[:1], seq.faces, FPS, uv=seq.uv, texture=seq.texture, name="fox")
  return mesh, video


def time_config(name: str, setup, folder: str) -> dict[str, Any]:
  system_cfg, system, info = setup()
  runner = make_runner(system_cfg, system, info)
  mesh, video = write_inputs(folder, system_cfg.image_size)
  runs = {}
  for label in ("cold", "warm"):
    load_before = os.getloadavg()[0]
    cpu0, t0 = time.process_time(), time.perf_counter()
    report = infer.run(mesh, video, os.path.join(folder, f"{name}_{label}"), runner=runner,
                       log=lambda s: None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    stages = {stage: round(sum(report["seconds"].get(k, 0.0) for k in keys), 3) for stage, keys in STAGES.items()}
    cpu_stages = {stage: round(sum(report["cpu_seconds"].get(k, 0.0) for k in keys), 3)
                  for stage, keys in STAGES.items()}
    runs[label] = {"total_s": round(wall, 3), "total_without_preview_s": round(wall - stages["preview"], 3),
                   "stages_s": stages, "cpu_s": round(cpu, 2), "stages_cpu_s": cpu_stages,
                   "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
                   "num_frames": report["num_frames"], "num_vertices": report["num_vertices"]}
    print(f"{name} {label}: {wall:.2f} s wall, {cpu:.1f} s CPU "
          f"({', '.join(f'{k} {v:.2f}' for k, v in stages.items())})", flush=True)
  return dict(info, model={k: v for k, v in vars(system_cfg.model).items()}, image_size=system_cfg.image_size,
              num_points=system_cfg.num_points, runs=runs)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--only", choices=("demo", "paper"), default=None)
  parser.add_argument("--out", type=pathlib.Path, default=RESULTS)
  args = parser.parse_args(argv)
  device = jax.devices()[0]
  report: dict[str, Any] = {
      "command": "python experiments/bench/infer_speed.py" + (f" --only {args.only}" if args.only else ""),
      "machine": {"platform": device.platform, "device_kind": device.device_kind, "cpu_count": os.cpu_count(),
                  "python": platform.python_version(), "jax": jax.__version__,
                  "load_average_at_start": [round(x, 2) for x in os.getloadavg()]},
      "frames": FRAMES, "fps": FPS, "dtype": "float32",
      "paper_reference": "3.13 s for a 16-frame video on an RTX 4080 (paper, runtime table)",
  }
  with tempfile.TemporaryDirectory(prefix="infer_speed.") as folder:
    for name, setup in (("demo", demo_setup), ("paper", paper_setup)):
      if args.only in (None, name):
        report[name] = time_config(name, setup, folder)
  report["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
  report["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
  write_text(args.out, json.dumps(report, indent=1) + "\n")
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
