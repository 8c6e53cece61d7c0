"""How much the fit's result moves with its seed alone: the noise floor that a change to the fit must clear.

  python experiments/fit_spread.py [--seeds 0,1,2] [--camera known|estimated] [--synthetic 12] [--only UIDS]
      [--out experiments/results/fit_spread] [--set FIELD=VALUE ...]
  (`--set`: a field of `fit.stage.FitSettings` other than the seed, e.g. `--set second_start=turned_static`)

The windows, videos, model predictions and cameras are the benchmark's (as in `experiments/fit_choice.py`). Each
window is fitted once per seed (`fit.stage.FitSettings.seed`: the surface samples of the camera search, the
tracking and the articulation, nothing else), with the true camera or the estimated one. Printed and saved per
window: the kept result's mean vertex L2 in the unit box of frame 0 (the benchmark's `Vtx L2 box`) and the
candidate kept, per seed; their mean, spread (max - min) and standard deviation. Per group (real clips, synthetic
objects): each seed's mean over the windows, and the spread of those means, which is what a comparison of two
versions of the fit on this benchmark, one run each, cannot tell apart from a change.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

from blarm_jax.fit import stage

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import by_group, fit_windows, replaced, write_results  # noqa: E402


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--gltf-dir", default="../shared/data/gltf")
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--seeds", default="0,1,2")
  p.add_argument("--camera", choices=("known", "estimated"), default="known")
  p.add_argument("--only", default=None, help="comma-separated window uids")
  p.add_argument("--out", default="experiments/results/fit_spread")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
  args = p.parse_args(argv)
  settings = replaced(stage.FitSettings(), args.set)
  seeds = [int(s) for s in args.seeds.split(",")]
  rows: dict[str, dict] = {}
  for win in fit_windows(args.gltf_dir, args.synthetic, args.only):
    pred = win.prediction
    l2, kept = [], []
    for seed in seeds:
      fitted = stage.fit_animation(win.norm[0], win.faces, win.frames, win.masks, pred.rotations,
                                   pred.translations, pred.weights,
                                   camera=win.camera if args.camera == "known" else None, views=win.views,
                                   settings=dataclasses.replace(settings, seed=seed))
      l2.append(float(np.linalg.norm(fitted.vertices - win.norm, axis=-1).mean()))
      kept.append(fitted.choice)
    rows[win.uid] = {"seeds": seeds, "vertex_l2": l2, "kept": kept, "mean": float(np.mean(l2)),
                     "spread": float(np.ptp(l2)), "std": float(np.std(l2))}
    print(f"{win.uid}: " + ", ".join(f"seed {s} {v:.4f} ({k})" for s, v, k in zip(seeds, l2, kept))
          + f"; spread {rows[win.uid]['spread']:.4f}", flush=True)
  summary = {}
  for group, picked in by_group(rows):
    per_seed = np.mean([r["vertex_l2"] for r in picked], axis=0)
    summary[group] = {"mean per seed": [float(v) for v in per_seed], "spread of the means": float(np.ptp(per_seed)),
                      "mean spread per window": float(np.mean([r["spread"] for r in picked])),
                      "largest spread": float(max(r["spread"] for r in picked)), "windows": len(picked)}
    print(f"{group}: mean per seed " + ", ".join(f"{v:.4f}" for v in per_seed)
          + f"; spread of the means {summary[group]['spread of the means']:.4f}; per window, mean spread "
          f"{summary[group]['mean spread per window']:.4f}, largest {summary[group]['largest spread']:.4f}",
          flush=True)
  write_results(args.out, "experiments/fit_spread.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
