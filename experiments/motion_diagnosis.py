"""Where a model's error on a held-out split lies: in its skinning weights, or in its motions, and which motions.

  .venv/bin/python experiments/motion_diagnosis.py --data data/demo_front --name demo_motion_diagnosis \
      bundled=blarm_jax/assets/demo_model

For each model (a bundle or a training workdir; `name=path`), on the first `--limit` examples of the split and
their first `--points` points (what periodic evaluation sees), in the unit box of each window's first frame:

- `model`: the model's mean vertex L2 error over all frames; `static`: the first frame held still.
- `weights + best motions`: the model's own skinning weights with, per frame, the best affine map per component
  (`eval.oracle.affine_motion_fit`, closed form). What is left is the weights' share of the error; the gap up to
  `model` is the share of the predicted motions.
- `best single motion`: one best affine map of the whole object per frame: how far the global motion alone gets;
  `best single translation`: the same with a translation only (the mean displacement), so the gap between the
  two is what the global rotation (and scale and shear, which the data does not have) is worth.
- global motion, per frame t >= 1 (Kabsch fits of the whole point set, `geometry.rigid_fit`): the ground
  truth's rotation angle since frame 0 and translation, and the angle between the model's global rotation and the
  ground truth's, and the distance between their translations.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from blarm_jax import geometry, model_io
from blarm_jax.data import pipeline
from blarm_jax.eval import oracle
from blarm_jax.errors import run_cli
from blarm_jax.system import build_system
from blarm_jax.train import step as train_step
from tables import command_line, parse_runs, write_table


def _angle_deg(rot_Tx3x3: np.ndarray) -> np.ndarray:
  cos = (np.trace(rot_Tx3x3, axis1=-2, axis2=-1) - 1.0) / 2.0
  return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def diagnose(model_path: str, examples: list[dict[str, np.ndarray]], batch_size: int = 8) -> dict[str, float]:
  system_cfg, params, _ = model_io.load_model(model_path)
  system = build_system(system_cfg)
  forward = jax.jit(lambda p, b: system.apply({"params": p}, **train_step.model_inputs(b), deterministic=True))
  rows = []
  for start in range(0, len(examples), batch_size):
    chunk = examples[start:start + batch_size]
    batch = {k: np.stack([e[k] for e in chunk]) for k in ("frames", "points", "normals", "trajectories")}
    pred = forward(params, batch)
    verts = np.asarray(pred.vertices, np.float64)
    weights = None if pred.weights is None else np.asarray(pred.weights, np.float64)
    for b in range(len(chunk)):
      gt_TxNx3 = batch["trajectories"][b].astype(np.float64)
      rest_Nx3 = gt_TxNx3[0]
      err = lambda p: float(np.linalg.norm(p - gt_TxNx3, axis=-1).mean())  # noqa: E731
      row = {"model": err(verts[b]), "static": err(np.broadcast_to(rest_Nx3, gt_TxNx3.shape)),
             "best_single_motion": err(oracle.affine_motion_fit(np.ones((len(rest_Nx3), 1)), rest_Nx3, gt_TxNx3)),
             "best_single_translation": err(rest_Nx3 + (gt_TxNx3 - rest_Nx3).mean(axis=1, keepdims=True))}
      if weights is not None:
        row["weights_best_motions"] = err(oracle.affine_motion_fit(weights[b], rest_Nx3, gt_TxNx3))
      rot_gt, trans_gt = geometry.rigid_fit(rest_Nx3, gt_TxNx3[1:])
      rot_pred, trans_pred = geometry.rigid_fit(rest_Nx3, verts[b, 1:])
      row["gt_rotation_deg"] = float(_angle_deg(rot_gt).mean())
      row["rotation_error_deg"] = float(_angle_deg(np.swapaxes(rot_pred, -1, -2) @ rot_gt).mean())
      row["gt_translation"] = float(np.linalg.norm(trans_gt, axis=-1).mean())
      row["translation_error"] = float(np.linalg.norm(trans_pred - trans_gt, axis=-1).mean())
      rows.append(row)
  out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
  out["rotation_error_vs_gt_rotation_corr"] = float(np.corrcoef([r["gt_rotation_deg"] for r in rows],
                                                                [r["rotation_error_deg"] for r in rows])[0, 1])
  out["examples"] = len(rows)
  return out


COLUMNS = (("model", "model Vtx L2"), ("static", "static Vtx L2"), ("weights_best_motions", "weights + best motions"),
           ("best_single_motion", "best single motion"), ("best_single_translation", "best single translation"),
           ("gt_rotation_deg", "GT global rotation (deg)"),
           ("rotation_error_deg", "global rotation error (deg)"), ("gt_translation", "GT global translation"),
           ("translation_error", "global translation error"))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("runs", nargs="+", help="name=bundle or workdir")
  p.add_argument("--data", required=True, help="a prepared dataset (blarm_jax.data.prepare)")
  p.add_argument("--split", default="eval")
  p.add_argument("--limit", type=int, default=64)
  p.add_argument("--points", type=int, default=512)
  p.add_argument("--name", default="motion_diagnosis")
  p.add_argument("--results-dir", default=os.path.join("experiments", "results"))
  args = p.parse_args(argv)
  examples = [pipeline.evaluation_view(e, args.points, False)
              for e in pipeline.load_split(args.data, args.split, limit=args.limit)]
  runs = {}
  for name, path in parse_runs(args.runs):
    runs[name] = {"path": path, "metrics": diagnose(path, examples)}
    print(name, json.dumps(runs[name]["metrics"]), flush=True)
  command = command_line("experiments/motion_diagnosis.py", argv)
  results = {"data": args.data, "split": args.split, "examples": len(examples), "points": args.points,
             "command": command, "runs": runs}
  lines = [f"# {args.name}", "", f"{len(examples)} examples of the `{args.split}` split of `{args.data}`, "
           f"{args.points} points each, unit box of each window's first frame; global rotations and translations "
           f"are per-frame means over frames 1-{examples[0]['trajectories'].shape[0] - 1}. Made by `{command}`.", "",
           "| run | " + " | ".join(c for _, c in COLUMNS) + " |", "|---|" + "---|" * len(COLUMNS)]
  for name, run in runs.items():
    m = run["metrics"]
    lines.append(f"| {name} | " + " | ".join(f"{m[k]:.4g}" if k in m else "-" for k, _ in COLUMNS) + " |")
  write_table(args.results_dir, args.name, results, lines)
  return 0


if __name__ == "__main__":
  run_cli(main)
