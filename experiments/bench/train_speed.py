"""Training speed: examples/s and memory of one training step (forward, backward, clipping, Adam), demo and paper.

demo: `defaults.demo_config()` as it trains (small trainable encoders on 16 frames of 64 px, 512 points, batch 8).
paper: `defaults.paper_config()` fed as training on cached features feeds it, its encoders "precomputed": per
example 16 frames x 1024 DINOv3 ViT-L/16 patch tokens of width 1024, 2048 TripoSG latent tokens of width 64 and
10,000 points with 448 PartField channels; batch `--paper-batch` (a couple of steps at batch 1 is all that these
2 CPU cores afford: it measures the per-example cost, not the throughput of a full batch on a GPU).

The step is the training loop's own (`loop.init_state`, `loop.compile_train_step`: data-parallel over all local
devices, state donated); inputs are random (the cost does not depend on their values). Per configuration: the
compile time, each timed step's wall time after one warm-up step (median), examples/s = batch / median step time,
the compiled step's buffers from XLA's memory analysis (arguments = params + optimizer state + batch, outputs,
temporaries: the peak working memory of the step beyond its inputs), the device's own peak where the backend
reports one (GPUs), and the process's peak resident set (the CPU backend's memory is the process's). The machine is
shared: the load average before and after is recorded.

  .venv/bin/python experiments/bench/train_speed.py [--steps 5] [--paper-steps 2] [--paper-batch 1]
      # writes experiments/results/train_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import statistics
import time
from typing import Any

import jax
import numpy as np

from blarm_jax.io.atomic import write_text
from blarm_jax.system import build_system
from blarm_jax.train import loop, parallel
from blarm_jax.train.config import TrainConfig
from blarm_jax.train.defaults import demo_config, paper_config
from blarm_jax.train.state import make_optimizer
from blarm_jax.typed_config import from_config, to_dict

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "train_speed.json"
FRAMES = 16
PAPER_VIDEO_DIM = 1024  # DINOv3 ViT-L/16
PAPER_SHAPE_TOKENS, PAPER_SHAPE_DIM = 2048, 64  # TripoSG latent means


def random_batch(cfg: TrainConfig, cached: bool, seed: int = 0) -> dict[str, np.ndarray]:
  """A global batch of the shapes the pipeline delivers for `cfg` (random values)."""
  rng = np.random.default_rng(seed)
  b, n, s = cfg.data.batch_size, cfg.data.num_points, cfg.system
  points = rng.uniform(-0.5, 0.5, (b, n, 3)).astype(np.float32)
  normals = rng.normal(size=(b, n, 3)).astype(np.float32)
  normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
  drift = np.cumsum(rng.normal(0.0, 0.01, (b, FRAMES, 1, 3)), axis=1).astype(np.float32)
  batch = {"points": points, "normals": normals, "trajectories": points[:, None] + drift}
  if cached:
    grid_h, grid_w = s.video_grid_hw
    batch["video_tokens"] = rng.normal(size=(b, FRAMES, grid_h * grid_w, PAPER_VIDEO_DIM)).astype(np.float32)
    batch["shape_tokens"] = rng.normal(size=(b, PAPER_SHAPE_TOKENS, PAPER_SHAPE_DIM)).astype(np.float32)
  else:
    batch["frames"] = rng.integers(0, 256, (b, FRAMES, s.image_size, s.image_size, 3), dtype=np.uint8)
  if s.model.use_part_features:
    batch["part_features"] = rng.normal(size=(b, n, s.model.part_feature_dim)).astype(np.float32)
  return batch


def _mb(nbytes: float) -> float:
  return round(nbytes / 2**20, 1)


def measure(name: str, cfg: TrainConfig, cached: bool, steps: int) -> dict[str, Any]:
  mesh = parallel.data_mesh()
  system = build_system(cfg.system)
  optimizer = make_optimizer(cfg.optim, cfg.steps)
  host_batch = random_batch(cfg, cached)
  example = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in host_batch.items()}
  state = loop.init_state(system, optimizer, cfg, example, mesh)
  batch = parallel.global_batch(host_batch, mesh)
  start = time.perf_counter()
  compiled = loop.compile_train_step(system, optimizer, cfg, mesh).lower(state, batch).compile()
  compile_s = time.perf_counter() - start
  times = []
  for i in range(steps + 1):  # the first run is a warm-up
    start = time.perf_counter()
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    if i:
      times.append(time.perf_counter() - start)
  median = statistics.median(times)
  out: dict[str, Any] = {
      "batch_size": cfg.data.batch_size,
      "devices": mesh.devices.size,
      "param_count": int(sum(np.size(x) for x in jax.tree.leaves(state.params))),
      "compile_s": round(compile_s, 1),
      "step_s": {"median": round(median, 4), "min": round(min(times), 4), "runs": len(times)},
      "examples_per_s": round(cfg.data.batch_size / median, 3),
      "loss_finite": bool(np.isfinite(float(metrics["loss"]))),
  }
  memory = compiled.memory_analysis()
  if memory is not None:
    out["xla_memory_mb"] = {k: _mb(getattr(memory, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp")
                            if hasattr(memory, f"{k}_size_in_bytes")}
  stats = jax.local_devices()[0].memory_stats() or {}
  if "peak_bytes_in_use" in stats:
    out["device_peak_mb"] = _mb(stats["peak_bytes_in_use"])
  out["process_peak_rss_mb"] = _mb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
  print(f"{name}: {out['examples_per_s']} examples/s (step {median:.3f} s at batch {cfg.data.batch_size}), "
        f"compile {compile_s:.0f} s, XLA temporaries {out.get('xla_memory_mb', {}).get('temp')} MiB", flush=True)
  return out


def demo_train_config() -> TrainConfig:
  return from_config(TrainConfig, demo_config())


def paper_train_config(batch_size: int) -> TrainConfig:
  cfg = paper_config()
  cfg.system.video_encoder = "precomputed"
  cfg.system.shape_encoder = "precomputed"
  cfg.data.batch_size = batch_size
  return from_config(TrainConfig, cfg)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--steps", type=int, default=5, help="timed demo steps")
  p.add_argument("--paper-steps", type=int, default=2, help="timed paper steps")
  p.add_argument("--paper-batch", type=int, default=0, help="paper global batch (0: one per device)")
  p.add_argument("--skip-paper", action="store_true")
  args = p.parse_args()
  devices = jax.local_devices()
  result: dict[str, Any] = {
      "command": "python experiments/bench/train_speed.py",
      "machine": {"platform": devices[0].platform, "device_kind": devices[0].device_kind,
                  "devices": len(devices), "cpu_count": os.cpu_count(), "python": platform.python_version(),
                  "jax": jax.__version__, "load_average_at_start": [round(x, 2) for x in os.getloadavg()]},
  }
  demo = demo_train_config()
  result["demo"] = {"what": "demo_config(): small trainable encoders, 16 frames of 64 px, 512 points",
                    "model": to_dict(demo.system.model), **measure("demo", demo, cached=False, steps=args.steps)}
  if not args.skip_paper:
    paper = paper_train_config(args.paper_batch or len(devices))
    result["paper"] = {
        "what": (f"paper_config() on cached features: {FRAMES} frames x {paper.system.video_grid_hw[0] ** 2} "
                 f"visual tokens of width {PAPER_VIDEO_DIM}, {PAPER_SHAPE_TOKENS} shape tokens of width "
                 f"{PAPER_SHAPE_DIM}, {paper.data.num_points} points with {paper.system.model.part_feature_dim} "
                 "part-feature channels"),
        "model": to_dict(paper.system.model),
        **measure("paper", paper, cached=True, steps=args.paper_steps)}
  result["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
  write_text(RESULTS, json.dumps(result, indent=1) + "\n")
  print(f"wrote {RESULTS}")


if __name__ == "__main__":
  main()
