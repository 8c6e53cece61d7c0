"""Which way does each part move in depth? How often the network, the fit and the articulation oracle get it right.

  python experiments/depth_sign.py [--synthetic 12] [--only UIDS] [--no-fit] [--out experiments/results/depth_sign]

The windows, videos, model predictions and cameras are the benchmark's (as in `experiments/fit_choice.py`). Each
animation is taken relative to its own whole-object motion: every frame moved back by the best rigid motion of
frame 0's vertices onto it (least squares). The parts are the network's components (each vertex belongs to its
heaviest; parts of fewer than 10 vertices left out). Per part and frame, its depth motion is the mean offset of its
vertices from frame 0 along the true camera's viewing axis. Where the truth's part moves by more than a threshold
in depth (0.01 and 0.03 of the unit box), a method agrees if its own depth motion of that part has the same sign.
Methods: the network alone (`model`), the fit with the true camera (`fit`, the stage as the benchmark runs it;
`--no-fit` leaves it out) and the articulation oracle (the network's weights, each component's motion fitted to
the true vertices by least squares). Printed and saved per window and per group (real clips, synthetic objects):
agreements out of the parts and frames counted, and the mean absolute depth motion of those parts, the method's
against the truth's.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from blarm_jax.eval import fit_methods
from blarm_jax.fit import stage
from blarm_jax.geometry import blend_world, refit_bone_transforms, rigid_fit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import by_group, fit_windows, write_results  # noqa: E402

THRESHOLDS = (0.01, 0.03)
MIN_PART = 10


def part_depths(verts_TxVx3: np.ndarray, owner_V: np.ndarray, axis_3: np.ndarray) -> np.ndarray:
  """(T-1, P) each part's mean depth offset from frame 0 once the whole object's motion is taken out."""
  verts = np.asarray(verts_TxVx3, np.float64)
  rest = verts[0]
  parts = [k for k in np.unique(owner_V) if (owner_V == k).sum() >= MIN_PART]
  rot, trans = rigid_fit(rest, verts[1:])
  back = np.einsum("tvj,tji->tvi", verts[1:] - trans[:, None], rot)  # each frame moved back: R^T (x - t)
  offset = (back - rest) @ axis_3
  return np.stack([offset[:, owner_V == k].mean(axis=1) for k in parts], axis=1) if parts else offset[:, :0]


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--gltf-dir", default="../shared/data/gltf")
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--only", default=None, help="comma-separated window uids")
  p.add_argument("--no-fit", action="store_true", help="the network and the oracle only")
  p.add_argument("--out", default="experiments/results/depth_sign")
  args = p.parse_args(argv)
  rows: dict[str, dict] = {}
  for win in fit_windows(args.gltf_dir, args.synthetic, args.only):
    pred = win.prediction
    rest = win.norm[0].astype(np.float64)
    weights = np.asarray(pred.weights, np.float64)
    owner = weights.argmax(axis=1)
    axis = np.asarray(win.camera.view_4x4, np.float64)[2, :3]  # world direction of the camera's +z (towards it)
    methods = {"model": np.asarray(pred.vertices, np.float64),
               "articulation oracle": blend_world(*refit_bone_transforms(rest, weights, win.norm), weights, rest)}
    if not args.no_fit:
      methods["fit"] = stage.fit_animation(win.norm[0], win.faces, win.frames, win.masks, pred.rotations,
                                           pred.translations, pred.weights, camera=win.camera, views=win.views,
                                           settings=fit_methods.fit_settings(False)).vertices
    truth = part_depths(win.norm, owner, axis)
    row = {"truth depth": {str(th): float(np.abs(truth)[np.abs(truth) > th].sum()) for th in THRESHOLDS}}
    for name, verts in methods.items():
      depth = part_depths(verts, owner, axis)
      row[name] = {str(th): [int((np.sign(depth) == np.sign(truth))[np.abs(truth) > th].sum()),
                             int((np.abs(truth) > th).sum())] for th in THRESHOLDS}
      row[f"{name} depth"] = {str(th): float(np.abs(depth)[np.abs(truth) > th].sum()) for th in THRESHOLDS}
    rows[win.uid] = row
    print(f"{win.uid}: " + "; ".join(f"{name} " + ", ".join(f"{a}/{n} (>{th})" for th, (a, n) in row[name].items())
                                     for name in methods), flush=True)
  summary = {}
  for group, picked in by_group(rows):
    summary[group] = {}
    for name in (n for n in picked[0] if not n.endswith(" depth")):
      summary[group][name] = {}
      for th in picked[0][name]:
        agree, count = (int(sum(r[name][th][i] for r in picked)) for i in (0, 1))
        # How far the method moves those parts in depth, against the truth's (mean absolute, unit box).
        size = sum(r[f"{name} depth"][th] for r in picked) / max(count, 1)
        summary[group][name][th] = {"agree": agree, "count": count, "mean_depth": size,
                                    "truth_mean_depth": sum(r["truth depth"][th] for r in picked) / max(count, 1)}
    print(f"{group}: " + "; ".join(
        f"{name} " + ", ".join(f"{v['agree']}/{v['count']} = {v['agree'] / max(v['count'], 1):.2f} (>{th}; "
                               f"depth {v['mean_depth']:.4f} against {v['truth_mean_depth']:.4f})"
                               for th, v in r.items()) for name, r in summary[group].items()))
  write_results(args.out, "experiments/depth_sign.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
