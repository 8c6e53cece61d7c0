"""What the stage's choice costs: every candidate's error beside the one the image terms keep, per window.

  python experiments/fit_choice.py [--synthetic 12] [--synthetic-seed 2000000] [--no-real] [--all-windows]
      [--cameras known,estimated] [--sequential] [--restarts N] [--out experiments/results/fit_choice]

The windows, videos, model predictions and cameras are the benchmark's (`python -m blarm_jax.eval run --fit` on
the four real assets and 12 synthetic test objects: the first window of each clip, 16 frames, the model's video
at its size, the fit's at 256 px with the render's masks). For each window and each camera (the true one, and
estimated from the video, as `model+fit` and `model+fit known camera` run), the fit keeps every candidate of its
choice (`fit.stage.CHOICES`: no motion, the model alone, the tracked rigid motion, the articulation from the turns,
from no motion, with `--sequential` frame by frame, with `--restarts N` N more from the turns with other
seeds); printed and saved: each one's mean vertex L2 in the unit box of frame 0 (the benchmark's `Vtx L2 box`),
its image terms (what the choice minimizes; `terms`: each of them), the one kept and the one nearest the truth,
and the truth's own image terms (`stage.fit_animation`'s `judged`): where they are below the kept candidate's,
the objective prefers the truth.
`--synthetic-seed` and `--no-real` fit other synthetic test objects than the benchmark's, alone, and
`--all-windows` up to 4 windows of each clip (its first, the benchmark's, and later ones): checks of a choice rule
on windows it was not read from. The means over windows: the choice, each candidate always, and the best
candidate per window (a choice that knew the truth: the bound of any choice among these candidates).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from blarm_jax.eval import benchmark, fit_methods
from blarm_jax.fit import stage

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import by_group, fit_windows, write_results  # noqa: E402  (the benchmark's windows)


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--gltf-dir", default="../shared/data/gltf")
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--synthetic-seed", type=int, default=benchmark.SYNTHETIC_TEST_SEED,
                 help="the first synthetic test object's seed (others than the benchmark's: objects it never saw)")
  p.add_argument("--no-real", action="store_true", help="the synthetic objects only")
  p.add_argument("--all-windows", action="store_true", help="up to 4 windows of each clip, not only the first")
  p.add_argument("--out", default="experiments/results/fit_choice")
  p.add_argument("--only", default=None, help="comma-separated window uids")
  p.add_argument("--cameras", default="known,estimated", help="which of the two cameras to fit with")
  p.add_argument("--sequential", action="store_true", help="the articulation frame by frame among the candidates")
  p.add_argument("--restarts", type=int, default=0,
                 help="more articulations from the turns with other seeds among the candidates")
  args = p.parse_args(argv)
  cameras = [f"{c.strip()} camera" for c in args.cameras.split(",")]
  rows: dict[str, dict] = {}
  for win in fit_windows(args.gltf_dir, args.synthetic, args.only, args.synthetic_seed, not args.no_real,
                         args.all_windows):
    rows[win.uid] = {}
    for label, camera in (("known camera", win.camera), ("estimated camera", None)):
      if label not in cameras:
        continue
      pred = win.prediction
      settings = fit_methods.fit_settings(args.sequential, restarts=args.restarts)
      fitted = stage.fit_animation(win.norm[0], win.faces, win.frames, win.masks, pred.rotations,
                                   pred.translations, pred.weights, camera=camera, views=win.views,
                                   keep_candidates=True, settings=settings, judged={"truth": win.norm})
      l2 = {name: float(np.linalg.norm(fitted.candidate_vertices(name) - win.norm, axis=-1).mean())
            for name in fitted.candidates}
      cost = {name: fitted.costs[name]["total"] for name in fitted.candidates}
      rows[win.uid][label] = {"vertex_l2": l2, "image_terms": cost, "terms": fitted.costs, "choice": fitted.choice,
                              "nearest": min(l2, key=l2.get), "truth_image_terms": fitted.costs["truth"]["total"]}
      print(f"{win.uid} ({label}): kept {fitted.choice} {l2[fitted.choice]:.4f}, nearest "
            f"{rows[win.uid][label]['nearest']} {min(l2.values()):.4f}; "
            + " ".join(f"{name} {value:.4f}" for name, value in l2.items()), flush=True)
  summary = {}
  for label in cameras:
    for group, picked in by_group({uid: r[label] for uid, r in rows.items()}):
      summary[f"{label}, {group}"] = {
          "chosen": float(np.mean([r["vertex_l2"][r["choice"]] for r in picked])),
          "nearest": float(np.mean([min(r["vertex_l2"].values()) for r in picked])),
          **{f"always {name}": float(np.mean([r["vertex_l2"][name] for r in picked]))
             for name in picked[0]["vertex_l2"]},
          "chose the nearest": int(sum(r["choice"] == r["nearest"] for r in picked)),
          # Windows where the objective prefers the truth: its image terms below the kept candidate's.
          "truth below the kept": int(sum(r["truth_image_terms"] < r["image_terms"][r["choice"]] for r in picked)),
          "truth over the kept": float(np.mean([r["truth_image_terms"] / r["image_terms"][r["choice"]]
                                                for r in picked])),
          "windows": len(picked)}
      print(f"{label}, {group}: " + ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                                             for k, v in summary[f"{label}, {group}"].items()))
  write_results(args.out, "experiments/fit_choice.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
