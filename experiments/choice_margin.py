"""The stage's choice with a margin for the turned start (`fit.stage.choose`), replayed on recorded candidates.

  python experiments/choice_margin.py RESULTS.json [RESULTS.json ...] [--margins 0,0.05,0.1,0.15,0.2]
      [--out experiments/results/choice_margin]

Each file is written by `experiments/fit_choice.py` (per window and camera: every candidate's vertex L2 and image
terms) or by `experiments/demo_views.py --candidates` (per view: every candidate's error in % of the diagonal and
image terms). For each margin, the choice is made again from the image terms alone, and printed and saved per file,
camera and group (real clips, synthetic objects, the demo's views): the mean error of what it keeps, the windows
where it keeps another candidate than with no margin, and how many of those are nearer the truth and how many
farther. A window's own fit is not rerun: the candidates are the ones its run recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from blarm_jax.fit import stage

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import write_results  # noqa: E402


def cases(path: str) -> dict[str, list[tuple[str, dict, dict]]]:
  """group -> [(window, error per candidate, image terms per candidate)] of one results file."""
  with open(path) as f:
    rows = json.load(f)["windows"]
  out: dict[str, list] = {}
  for uid, row in rows.items():
    if "candidates" in row:  # demo_views.py --candidates
      cands = row["candidates"]
      out.setdefault("demo views", []).append(
          (uid, {k: c["error"] for k, c in cands.items()}, {k: c["image_terms"] for k, c in cands.items()}))
      continue
    for camera, r in row.items():
      group = f"{camera}, {'synthetic' if uid.startswith('synthetic') else 'real'}"
      out.setdefault(group, []).append((uid, r["vertex_l2"], r["image_terms"]))
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("results", nargs="+")
  p.add_argument("--margins", default="0,0.05,0.1,0.15,0.2")
  p.add_argument("--out", default="experiments/results/choice_margin")
  args = p.parse_args(argv)
  margins = [float(m) for m in args.margins.split(",")]
  rows, summary = {}, {}
  for path in args.results:
    for group, picked in cases(path).items():
      key = f"{os.path.basename(path)}: {group}"
      base = {uid: stage.choose(cost, 0.0) for uid, _, cost in picked}
      summary[key] = {}
      for margin in margins:
        kept = {uid: stage.choose(cost, margin) for uid, _, cost in picked}
        err = {uid: e for uid, e, _ in picked}
        costs = {uid: cost for uid, _, cost in picked}
        changed = [uid for uid in kept if kept[uid] != base[uid]]
        summary[key][f"{margin:g}"] = {
            "mean": float(np.mean([err[uid][kept[uid]] for uid in kept])),
            "changed": len(changed),
            "nearer": sum(err[uid][kept[uid]] < err[uid][base[uid]] for uid in changed),
            "farther": sum(err[uid][kept[uid]] > err[uid][base[uid]] for uid in changed),
            "windows": len(kept)}
        for uid in changed:
          rows.setdefault(key, {}).setdefault(uid, {})[f"{margin:g}"] = {
              "kept": kept[uid], "error": err[uid][kept[uid]], "without margin": err[uid][base[uid]],
              "cost ratio": costs[uid]["fitted_from_static"] / costs[uid]["fitted"]}
      print(key + ": " + "; ".join(
          f"margin {m}: {s['mean']:.4g} ({s['changed']} changed, {s['nearer']} nearer, {s['farther']} farther)"
          for m, s in summary[key].items()), flush=True)
  write_results(args.out, "experiments/choice_margin.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
