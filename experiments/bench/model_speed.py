"""Forward latency, FLOP/s and memory of the BLARM network for one 16-frame video, demo size and paper size.

Demo size: the bundled demo system (small trainable encoders, 64 px frames, 512 points; `train.defaults`),
frames in, everything included. Paper size (appendix C): J = 32, width 512, 16 motion blocks, head dim 64, on
precomputed frozen-encoder tokens: 32 x 32 = 1024 DINOv3 patch tokens per frame of width 1024 (ViT-L/16 at
512 px), 2048 TripoSG latent tokens of width 64, skinning evaluated at 10,000 query points. The frozen encoders
themselves are not timed. Factorized and full attention are timed at paper size in the same run.

Achieved FLOP/s is the compiled program's FLOP count (XLA cost analysis) over the measured time, set against
the float32 matmul throughput of the same machine measured here (a large jnp.dot). Memory: the compiled
program's buffers (XLA memory analysis) and the process's peak resident set. Parameter counts come from
jax.eval_shape (nothing is initialized); the timed parameters are random.

  .venv/bin/python experiments/bench/model_speed.py [--quick]   # writes experiments/results/model_speed.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import resource
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.io.atomic import write_text
from blarm_jax.model.blarm import BLARM
from blarm_jax.model.config import ModelConfig
from blarm_jax.system import SystemConfig, build_system

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "model_speed.json"
FRAMES = 16
PAPER_GRID = (32, 32)
PAPER_VIDEO_DIM = 1024
PAPER_SHAPE_TOKENS, PAPER_SHAPE_DIM = 2048, 64
PAPER_POINTS = 10_000


def count_params(tree: Any) -> int:
  return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(tree)))


def random_params(shapes: Any, seed: int = 0) -> Any:
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.02, s.shape).astype(s.dtype)), shapes)


def _first(analysis: Any) -> Any:
  return analysis[0] if isinstance(analysis, (list, tuple)) else analysis


def compile_program(fn: Callable, args: tuple) -> dict[str, Any]:
  """Compiles `fn` for `args` and runs it once; FLOPs and buffer sizes from XLA."""
  start = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - start
  cost = _first(compiled.cost_analysis()) or {}
  memory = compiled.memory_analysis()
  jax.block_until_ready(compiled(*args))
  out = {"compiled": compiled, "args": args, "times": [], "compile_s": round(compile_s, 2),
         "flops": float(cost.get("flops", float("nan")))}
  if memory is not None:
    out["memory_mb"] = {name: round(getattr(memory, f"{name}_size_in_bytes") / 2**20, 1)
                        for name in ("argument", "output", "temp", "generated_code")
                        if hasattr(memory, f"{name}_size_in_bytes")}
  return out


def time_interleaved(programs: list[dict[str, Any]], repeats: int) -> None:
  """Times the programs in turn, `repeats` rounds, so that a change of machine load hits all of them alike."""
  for _ in range(repeats):
    for program in programs:
      start = time.perf_counter()
      jax.block_until_ready(program["compiled"](*program["args"]))
      program["times"].append(time.perf_counter() - start)


def summary(program: dict[str, Any]) -> dict[str, Any]:
  times = program["times"]
  best = min(times)
  out = {"compile_s": program["compile_s"],
         "latency_s": {"min": round(best, 4), "median": round(float(np.median(times)), 4), "runs": len(times)},
         "gflop": round(program["flops"] / 1e9, 2),
         "achieved_gflop_per_s": round(program["flops"] / best / 1e9, 1)}
  if "memory_mb" in program:
    out["memory_mb"] = program["memory_mb"]
  return out


def matmul_peak(size: int, repeats: int) -> dict[str, Any]:
  """float32 throughput of one large square matmul, the best of `repeats`."""
  a = jnp.asarray(np.random.default_rng(0).normal(size=(size, size)).astype(np.float32))
  b = jnp.asarray(np.random.default_rng(1).normal(size=(size, size)).astype(np.float32))
  dot = jax.jit(jnp.dot).lower(a, b).compile()
  jax.block_until_ready(dot(a, b))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(dot(a, b))
    times.append(time.perf_counter() - start)
  flops = 2.0 * size ** 3
  return {"size": size, "seconds": round(min(times), 4), "gflop_per_s": round(flops / min(times) / 1e9, 1)}


def demo_system_config() -> SystemConfig:
  from blarm_jax.train.config import TrainConfig
  from blarm_jax.train.defaults import demo_config
  from blarm_jax.typed_config import from_config
  cfg = demo_config()
  cfg.data.train_dir = "unused"
  return from_config(TrainConfig, cfg).system


def demo_program() -> tuple[dict[str, Any], dict[str, Any]]:
  cfg = demo_system_config()
  system = build_system(cfg)
  rng = np.random.default_rng(0)
  frames = jnp.asarray(rng.integers(0, 256, (1, FRAMES, cfg.image_size, cfg.image_size, 3), dtype=np.uint8))
  points = jnp.asarray(rng.uniform(-0.5, 0.5, (1, cfg.num_points, 3)).astype(np.float32))
  normals = jnp.asarray(rng.normal(size=(1, cfg.num_points, 3)).astype(np.float32))
  shapes = jax.eval_shape(lambda k: system.init(k, frames=frames, points=points, normals=normals),
                          jax.random.PRNGKey(0))
  params = random_params(shapes)
  def forward(params, frames, points, normals):
    return system.apply(params, frames=frames, points=points, normals=normals).vertices
  info = {"what": f"whole demo system (small encoders), {FRAMES} frames of {cfg.image_size} px, "
                  f"{cfg.num_points} points", "model": dataclasses.asdict(cfg.model),
          "param_count": count_params(shapes)}
  return info, compile_program(forward, (params, frames, points, normals))


def paper_inputs(seed: int = 0) -> tuple[jax.Array, ...]:
  rng = np.random.default_rng(seed)
  video = rng.normal(size=(1, FRAMES, PAPER_GRID[0] * PAPER_GRID[1], PAPER_VIDEO_DIM)).astype(np.float32)
  shape = rng.normal(size=(1, PAPER_SHAPE_TOKENS, PAPER_SHAPE_DIM)).astype(np.float32)
  points = rng.uniform(-0.5, 0.5, (1, PAPER_POINTS, 3)).astype(np.float32)
  normals = rng.normal(size=(1, PAPER_POINTS, 3)).astype(np.float32)
  normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
  return tuple(jnp.asarray(a) for a in (video, shape, points, normals))


def paper_program(attention: str) -> tuple[dict[str, Any], dict[str, Any]]:
  cfg = ModelConfig.paper(attention=attention)
  model = BLARM(cfg)
  video, shape, points, normals = paper_inputs()
  shapes = jax.eval_shape(lambda k: model.init(k, video, PAPER_GRID, shape, points, normals), jax.random.PRNGKey(0))
  params = random_params(shapes)
  def forward(params, video, shape, points, normals):
    return model.apply(params, video, PAPER_GRID, shape, points, normals).vertices
  info = {"what": f"BLARM network on precomputed tokens: {FRAMES} frames x {video.shape[2]} visual tokens of "
                  f"width {PAPER_VIDEO_DIM}, {PAPER_SHAPE_TOKENS} shape tokens of width {PAPER_SHAPE_DIM}, "
                  f"{PAPER_POINTS} query points, {attention} attention",
          "model": dataclasses.asdict(cfg), "param_count": count_params(shapes)}
  return info, compile_program(forward, (params, video, shape, points, normals))


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--quick", action="store_true", help="fewer repeats (one timed paper-size forward)")
  parser.add_argument("--out", type=pathlib.Path, default=RESULTS)
  args = parser.parse_args(argv)
  paper_repeats, demo_repeats = (1, 3) if args.quick else (5, 20)
  device = jax.devices()[0]
  report: dict[str, Any] = {
      "command": "python experiments/bench/model_speed.py" + (" --quick" if args.quick else ""),
      "machine": {"platform": device.platform, "device_kind": device.device_kind, "cpu_count": os.cpu_count(),
                  "python": platform.python_version(), "jax": jax.__version__,
                  "load_average_at_start": [round(x, 2) for x in os.getloadavg()]},
      "dtype": "float32",
  }
  peak_size = 8192 if device.platform == "gpu" else 2048
  report["matmul_peak"] = matmul_peak(peak_size, 5)
  print(f"float32 matmul peak: {report['matmul_peak']['gflop_per_s']} GFLOP/s", flush=True)
  demo_info, demo = demo_program()
  time_interleaved([demo], demo_repeats)
  results = {"demo": (demo_info, demo)}
  # Both paper-size programs stay compiled and are timed in alternation: same run, same load.
  paper_info, paper = paper_program("factorized")
  full_info, full = paper_program("full")
  time_interleaved([paper, full], paper_repeats)
  results.update(paper=(paper_info, paper), paper_full_attention=(full_info, full))
  # The matmul peak again after the timings; the better of the two is the reference (load changes meanwhile).
  again = matmul_peak(peak_size, 5)
  if again["gflop_per_s"] > report["matmul_peak"]["gflop_per_s"]:
    report["matmul_peak"] = again
  peak = report["matmul_peak"]["gflop_per_s"]
  for name, (info, program) in results.items():
    result = dict(info, **summary(program))
    result["fraction_of_matmul_peak"] = round(result["achieved_gflop_per_s"] / peak, 3)
    report[name] = result
    print(f"{name}: {result['param_count'] / 1e6:.2f}M params, {result['latency_s']['min']:.3f} s per forward, "
          f"{result['gflop']} GFLOP, {result['achieved_gflop_per_s']} GFLOP/s "
          f"({100 * result['fraction_of_matmul_peak']:.0f}% of matmul peak), compile {result['compile_s']} s",
          flush=True)
  report["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
  report["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
  text = json.dumps(report, indent=2)
  print(text)
  args.out.parent.mkdir(parents=True, exist_ok=True)
  write_text(args.out, text + "\n")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
