"""Data preparation throughput: synthetic sequences per second into ArrayRecord shards, 1 and 2 workers.

Each run prepares `--sequences` procedural objects (16-frame windows, 128 px, 2,048 points, one window per
object unless `--max-windows` says otherwise) into a fresh temporary folder with `blarm_jax.data.prepare.prepare`,
end to end: worker start-up, generation, rendering, sampling, encoding, writing, checksums and the manifest. A
sequence is one source object; with one window per object it is also one training example. Each worker count
runs `--repeats` times (a fresh folder each time); the best and median rates are reported. A separate in-process
pass times the stages of one example (generate, render, sample + trajectories, encode) to show where the time
goes. The CPU load average is recorded because the cores are shared: rates fall when other work runs.

  .venv/bin/python experiments/bench/prepare_speed.py   # writes experiments/results/prepare_speed.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import shutil
import tempfile
import time

import numpy as np

from blarm_jax.data import pipeline, prepare, synthetic
from blarm_jax.io import mesh
from blarm_jax.io.atomic import write_text
from blarm_jax.render import camera as cam
from blarm_jax.render import renderer as render_mod

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "prepare_speed.json"


def run_prepare(items, cfg: prepare.PrepareConfig, workers: int, items_per_shard: int) -> float:
  """Seconds for one end-to-end `prepare` of `items` into a fresh folder."""
  out = tempfile.mkdtemp(prefix="prepare_speed_")
  try:
    start = time.perf_counter()
    manifest = prepare.prepare(out, items, cfg, items_per_shard=items_per_shard, workers=workers, progress=False)
    seconds = time.perf_counter() - start
    if manifest["num_examples"] < len(items):
      raise RuntimeError(f"expected at least {len(items)} examples, got {manifest['num_examples']}")
    return seconds
  finally:
    shutil.rmtree(out, ignore_errors=True)


def stage_times(cfg: prepare.PrepareConfig, seeds, renderer) -> dict[str, float]:
  """Median milliseconds per example of each stage of `make_example`, measured in this process."""
  times: dict[str, list[float]] = {"generate": [], "render": [], "sample_and_trajectories": [], "encode": []}
  for seed in seeds:
    t0 = time.perf_counter()
    seq = synthetic.generate(seed, num_frames=cfg.num_frames + 2 * cfg.stride, fps=cfg.fps)
    window = seq.window(0, cfg.num_frames).normalized()
    t1 = time.perf_counter()
    distance = cam.framing_distance(window.vertices.reshape(-1, 3), 30.0, 20.0, cfg.fov_deg)
    camera = cam.orbit(30.0, 20.0, distance, fov_deg=cfg.fov_deg)
    frames, _ = renderer.render_sequence(window.vertices, window.faces, camera, vertex_colors=window.vertex_colors,
                                         uv=window.uv, texture=window.texture)
    t2 = time.perf_counter()
    points, normals, face, bary = mesh.sample_surface(window.vertices[0], window.faces, cfg.num_points, seed=seed)
    traj = mesh.interpolate_barycentric(window.vertices, window.faces, face, bary)
    t3 = time.perf_counter()
    pipeline.encode_example({"frames": frames, "points": points, "normals": normals, "trajectories": traj,
                             "part_labels": window.part_labels[window.faces[face, 0]]})
    t4 = time.perf_counter()
    for key, (a, b) in zip(times, ((t0, t1), (t1, t2), (t2, t3), (t3, t4))):
      times[key].append(1000.0 * (b - a))
  return {k: round(float(np.median(v)), 2) for k, v in times.items()}


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--sequences", type=int, default=32, help="synthetic objects per timed run")
  parser.add_argument("--frames", type=int, default=16)
  parser.add_argument("--resolution", type=int, default=128)
  parser.add_argument("--points", type=int, default=2048)
  parser.add_argument("--max-windows", type=int, default=1, help="windows (examples) per object at most")
  parser.add_argument("--items-per-shard", type=int, default=4)
  parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--out", default=str(RESULTS), help="where to write the JSON results")
  args = parser.parse_args(argv)

  cfg = prepare.PrepareConfig(num_frames=args.frames, resolution=args.resolution, num_points=args.points,
                              max_windows_per_sequence=args.max_windows)
  items = prepare.discover([], args.sequences, 0)
  examples_per_sequence = len(prepare.window_starts(cfg.num_frames + 2 * cfg.stride, cfg))
  load_before = os.getloadavg()
  renderer = render_mod.Renderer(cfg.resolution, cfg.resolution)
  stages = stage_times(cfg, range(1000, 1008), renderer)
  print("stage medians (ms/example): " + ", ".join(f"{k} {v}" for k, v in stages.items()))
  results = {}
  for workers in args.workers:
    rates = []
    for _ in range(args.repeats):
      seconds = run_prepare(items, cfg, workers, args.items_per_shard)
      rates.append(len(items) / seconds)
    results[f"workers={workers}"] = {
        "sequences_per_s_best": round(max(rates), 2),
        "sequences_per_s_median": round(float(np.median(rates)), 2),
        "sequences_per_s_all": [round(r, 2) for r in rates],
        "examples_per_s_best": round(max(rates) * examples_per_sequence, 2),
    }
    r = results[f"workers={workers}"]
    print(f"workers={workers}: best {r['sequences_per_s_best']:.2f} sequences/s, "
          f"median {r['sequences_per_s_median']:.2f} ({examples_per_sequence} example(s) per sequence)")
  load_after = os.getloadavg()
  with renderer.ctx:  # the driver answers queries only while its context is current
    gl_renderer = renderer.ctx.info.get("GL_RENDERER", "?")
  report = {
      "benchmark": "prepare() end to end, synthetic objects -> ArrayRecord shards (worker start-up included)",
      "command": "python experiments/bench/prepare_speed.py " + " ".join(
          [f"--sequences {args.sequences}", f"--frames {args.frames}", f"--resolution {args.resolution}",
           f"--points {args.points}", f"--max-windows {args.max_windows}",
           f"--items-per-shard {args.items_per_shard}", f"--repeats {args.repeats}",
           "--workers " + " ".join(map(str, args.workers))]),
      "config": {**dataclasses.asdict(cfg), "sequences": args.sequences,
                 "examples_per_sequence": examples_per_sequence, "items_per_shard": args.items_per_shard},
      "results": results,
      "stage_ms_per_example_median_in_process": stages,
      "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                  "gl_renderer": gl_renderer,
                  "load_average_1_5_15_before": [round(x, 2) for x in load_before],
                  "load_average_1_5_15_after": [round(x, 2) for x in load_after]},
  }
  write_text(args.out, json.dumps(report, indent=2) + "\n")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
