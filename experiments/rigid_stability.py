"""The global tracking alone, with the true camera, and how much its result moves under a negligible perturbation.

  python experiments/rigid_stability.py [--synthetic 12] [--jitters 3] [--out experiments/results/rigid_stability]
      [--set FIELD=VALUE ...]  (a field of `fit.rigid.RigidSettings`)

Windows: the demo's Fox "Walk" (16 frames, the demo's camera), synthetic test objects (seeds from 2000000, a camera
drawn in the bundled model's band of views, as `fit_probe.py` draws them), both with masks found from the plain
background, and CesiumMan's walk as the benchmark renders it (its window camera, the render's masks). Each window is
tracked (`fit.rigid.track_rigid`, default settings or those `--set` gives) from frame 0's exact pose, and again from
that pose turned by 1e-4 rad about a random axis and moved by 1e-5 of the box per jitter: far below anything the
frames can show, about what float32 rounding changes. A tracker whose figures move with that is choosing between
near-ties, and a benchmark figure of one run carries the spread. Printed and saved: per window and start, the mean
vertex L2 in the unit box of frame 0, beside the global bound (the L2-optimal rigid motion per frame), and the mean
over windows per start.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cv2
import numpy as np

from blarm_jax import demo
from blarm_jax.data import synthetic
from blarm_jax.data.sequence import load_sequence
from blarm_jax.eval import fit_methods
from blarm_jax.eval.oracle import rigid_fit
from blarm_jax.fit import observe, rigid
from blarm_jax.fit.camera import FitCamera
from blarm_jax.geometry import unit_box_transform
from blarm_jax.io import atomic
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_probe import mean_l2, scene_of  # noqa: E402  (the same scenes as the probe)
from fit_windows import replaced  # noqa: E402

SIZE = 256
CESIUM = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "gltf",
                      "CesiumMan.glb")


def jittered(index: int):
  """Frame 0's pose for start `index`: exact for 0, else turned by 1e-4 rad and moved by 1e-5 (seeded)."""
  if index == 0:
    return None
  rng = np.random.default_rng(index)
  axis = rng.normal(size=3)
  return cv2.Rodrigues(1e-4 * axis / np.linalg.norm(axis))[0], rng.normal(size=3) * 1e-5


def scenes(num_synthetic: int, cesium: str | None):
  runner = Runner.from_checkpoint(None)
  renderer = Renderer(SIZE, SIZE)
  out = [("fox_walk", load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps).window(0, 16),
          demo.demo_view(demo.VIEW_SEED, runner.views))]
  rng = np.random.default_rng(0)
  for k in range(num_synthetic):
    out.append((f"synthetic_{2000000 + k}", synthetic.generate(2000000 + k, num_frames=16, fps=runner.fps),
                (float(rng.uniform(*runner.views["azimuth_deg"])), float(rng.uniform(*runner.views["elevation_deg"])))))
  for name, seq, view in out:
    seq, camera, frames, _ = scene_of(seq, view, SIZE, renderer)
    yield name, seq.vertices.astype(np.float64), seq.faces, camera, observe.observe(frames, None)
  if cesium and os.path.exists(cesium):
    seq = load_sequence(cesium, clip=0, fps=runner.fps).window(0, 16)
    center, scale = unit_box_transform(seq.vertices[0])
    norm = ((seq.vertices.astype(np.float64) - center) * scale).astype(np.float32)
    view = fit_methods.window_camera("CesiumMan.animation_0", norm, 0, runner.views)
    frames, coverage = renderer.render_sequence(norm, seq.faces, view, width=SIZE, height=SIZE)
    yield ("CesiumMan.animation_0", norm.astype(np.float64), seq.faces,
           FitCamera(view.view_4x4, view.fov_deg, SIZE, SIZE),
           observe.observe(np.asarray(frames), np.asarray(coverage) > 0.5))


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--jitters", type=int, default=3, help="starts per window: the exact one and jitters - 1 more")
  p.add_argument("--cesium", default=CESIUM, help="CesiumMan.glb ('' to leave it out)")
  p.add_argument("--out", default="experiments/results/rigid_stability")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a field of rigid.RigidSettings")
  args = p.parse_args(argv)
  settings = replaced(rigid.RigidSettings(), args.set)
  rows, seconds = {}, 0.0
  for name, gt, faces, camera, obs in scenes(args.synthetic, args.cesium):
    rest = gt[0]
    rot, trans = rigid_fit(rest, gt)
    row = {"global_bound": mean_l2(np.einsum("tij,vj->tvi", rot, rest) + trans[:, None], gt), "tracked": []}
    for j in range(args.jitters):
      t0 = time.perf_counter()
      track = rigid.track_rigid(rest, faces, camera, obs, settings, initial=jittered(j))
      seconds += time.perf_counter() - t0
      row["tracked"].append(mean_l2(np.einsum("tij,vj->tvi", track.rotations, rest) + track.translations[:, None],
                                    gt))
    rows[name] = row
    print(f"{name}: tracked {' '.join(f'{v:.4f}' for v in row['tracked'])}, bound {row['global_bound']:.4f}",
          flush=True)
  per_start = [float(np.mean([r["tracked"][j] for r in rows.values()])) for j in range(args.jitters)]
  bound = float(np.mean([r["global_bound"] for r in rows.values()]))
  print(f"mean over {len(rows)} windows, per start: {' '.join(f'{v:.4f}' for v in per_start)}; bound {bound:.4f}; "
        f"{seconds:.0f} s of tracking")
  result = {"command": "python experiments/rigid_stability.py " + " ".join(argv or sys.argv[1:]),
            "settings": settings.__dict__, "windows": rows, "mean_per_start": per_start,
            "mean_bound": bound, "tracking_seconds": seconds}
  atomic.write_text(args.out + ".json", json.dumps(result, indent=1, default=str))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
