"""Time of scoring one 16-frame sequence with the ActionBench metrics (CD-3D, CD-4D, CD-Motion).

A bending, twisting tube (a few thousand faces) is the ground truth; the prediction is the same mesh with a
slightly different motion. Ground truth: 100,000 tracked points per frame; prediction: 100,000 samples per frame.
Scores both conventions (ActionBench raw and the paper's x100 unit box) with `CPU_PROTOCOL` (ICP on 256-point
subsets), cold (including JAX compilation) and warm; times one iteration of the protocol-size ICP (10,000-point
subsets, 24 starts) to show what the full protocol costs on this machine; and compares CD-3D on four frames with
256- and 1024-point ICP subsets, to show what the smaller subsets cost in accuracy.

  .venv/bin/python experiments/bench/eval_speed.py   # writes experiments/results/eval_speed.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import time

import jax
import numpy as np
import trimesh

from blarm_jax.eval import icp, metrics
from blarm_jax.io.atomic import write_text

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "eval_speed.json"


def tube_sequence(num_frames: int, bend_deg: float, twist_deg: float) -> tuple[np.ndarray, np.ndarray]:
  """A capped tube along z in [0, 1] whose upper part bends about x and twists about z over time: (TxVx3, Fx3).

  The tube is tapered, flattened and curved so that no rotation or reflection maps it onto itself (a symmetric
  shape would let the ICP pick any of its symmetries).
  """
  mesh = trimesh.creation.cylinder(radius=0.12, height=1.0, sections=48)
  mesh = mesh.subdivide().subdivide()
  rest_Vx3 = np.asarray(mesh.vertices) + np.array([0.0, 0.0, 0.5])
  z_V = rest_Vx3[:, 2]
  rest_Vx3[:, 0] = rest_Vx3[:, 0] * 1.5 * (1.0 - 0.5 * z_V) + 0.2 * z_V ** 2
  rest_Vx3[:, 1] = rest_Vx3[:, 1] * 0.7 * (1.0 + 0.3 * (rest_Vx3[:, 0] > 0)) + 0.1 * z_V ** 3
  frames = []
  for t in range(num_frames):
    phase = np.sin(np.pi * t / max(num_frames - 1, 1))
    weight_V = np.clip((rest_Vx3[:, 2] - 0.3) / 0.7, 0.0, 1.0)
    bend_V = np.deg2rad(bend_deg) * phase * weight_V
    twist_V = np.deg2rad(twist_deg) * phase * weight_V
    x, y, z = rest_Vx3.T
    x, y = x * np.cos(twist_V) - y * np.sin(twist_V), x * np.sin(twist_V) + y * np.cos(twist_V)
    pivot = 0.3
    y, z = (y * np.cos(bend_V) - (z - pivot) * np.sin(bend_V),
            y * np.sin(bend_V) + (z - pivot) * np.cos(bend_V) + pivot)
    frames.append(np.stack([x, y, z], axis=1))
  return np.stack(frames).astype(np.float32), np.asarray(mesh.faces, np.int32)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--frames", type=int, default=16)
  parser.add_argument("--points", type=int, default=100_000)
  parser.add_argument("--icp-points", type=int, default=metrics.CPU_PROTOCOL.icp_points)
  parser.add_argument("--out", type=pathlib.Path, default=RESULTS)
  args = parser.parse_args(argv)
  # Other work on the machine slows every number here; the load average says how busy it was.
  load_at_start = round(os.getloadavg()[0], 2)

  gt_TxVx3, faces_Fx3 = tube_sequence(args.frames, bend_deg=60.0, twist_deg=30.0)
  pred_TxVx3, _ = tube_sequence(args.frames, bend_deg=50.0, twist_deg=40.0)
  gt_TxMx6 = metrics.surfaces_from_mesh(gt_TxVx3, faces_Fx3, args.points, seed=0)
  protocol = metrics.Protocol(num_samples=args.points, icp_points=args.icp_points)

  timings = {}
  for run in ("cold", "warm"):
    start, cpu_start = time.perf_counter(), time.process_time()
    scores = metrics.score_sequence(pred_TxVx3, faces_Fx3, gt_TxMx6, protocol=protocol)
    timings[f"score_sequence_{run}_s"] = time.perf_counter() - start
    timings[f"score_sequence_{run}_cpu_s"] = time.process_time() - cpu_start
  start, cpu_start = time.perf_counter(), time.process_time()
  metrics.score_sequence(pred_TxVx3, faces_Fx3, gt_TxMx6, protocol=protocol, conventions=("actionbench",))
  timings["score_sequence_actionbench_only_warm_s"] = time.perf_counter() - start
  timings["score_sequence_actionbench_only_warm_cpu_s"] = time.process_time() - cpu_start

  # One protocol-size ICP iteration (10,000-point subsets, 24 starts): compile once, then time 2 iterations.
  sub = icp.subset_indices(args.points, 10_000, 44)
  pred_sub, gt_sub = metrics.sample_frames(pred_TxVx3[:1], faces_Fx3, args.points, 44)[0][sub], gt_TxMx6[0, sub, :3]
  jax.block_until_ready(icp.icp_align(pred_sub, gt_sub, num_iters=2))
  start = time.perf_counter()
  jax.block_until_ready(icp.icp_align(pred_sub, gt_sub, num_iters=2))
  per_iter = (time.perf_counter() - start) / 2
  timings["protocol_icp_10k_seconds_per_iteration"] = per_iter
  timings["protocol_icp_10k_estimated_sequence_s"] = per_iter * 200 * args.frames

  # What the ICP subset size does to CD-3D (raw convention) on four frames.
  frames = [0, args.frames // 3, 2 * args.frames // 3, args.frames - 1]
  pred_frames = metrics.sample_frames(pred_TxVx3[frames], faces_Fx3, args.points, 44)
  gt_frames = gt_TxMx6[frames, :, :3].astype(np.float64)
  accuracy = {"frames": frames}
  for icp_points in (args.icp_points, 1024):
    subset_protocol = dataclasses.replace(protocol, icp_points=icp_points)
    sims = metrics.frame_icps(pred_frames, gt_frames, subset_protocol)
    per_frame = [metrics.chamfer(np.asarray(icp.apply_similarity(sim, p), np.float64), g)
                 for sim, p, g in zip(sims, pred_frames, gt_frames)]
    accuracy[f"cd_3d_icp{icp_points}"] = round(float(np.mean(per_frame)), 6)
    accuracy[f"cd_3d_icp{icp_points}_per_frame"] = [round(float(v), 6) for v in per_frame]

  result = {
      "command": "python experiments/bench/eval_speed.py",
      "frames": args.frames, "points_per_frame": args.points, "gt_points_per_frame": args.points,
      "mesh_faces": int(len(faces_Fx3)), "icp_points": args.icp_points, "icp_iters": protocol.icp_iters,
      "conventions": ["actionbench", "paper"],
      "scores": {k: round(float(v), 6) for k, v in scores.items()},
      "icp_subset_accuracy": accuracy,
      "timings": {k: round(v, 3) for k, v in timings.items()},
      "target_s": 30.0,
      "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__,
                  "backend": jax.default_backend(), "load_average_1m_at_start": load_at_start,
                  "load_average_1m_at_end": round(os.getloadavg()[0], 2)},
  }
  text = json.dumps(result, indent=2) + "\n"
  print(text, end="")
  args.out.parent.mkdir(parents=True, exist_ok=True)
  write_text(args.out, text)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
