"""Legs that swing in depth, with everything known: what the fitting stage recovers, and what stops it.

A four-legged block (a body on four legs, built from voxels and rounded by Taubin smoothing, 874 vertices, so the
fit runs on the mesh itself, without a proxy) trots: each leg turns about its hip, about the axis across the body,
by `amplitude * sin(2 pi t / period + 0.7)`, diagonal pairs in phase, so that seen head-on the legs swing along the
line of sight. The input mesh is frame 0's pose (legs already swung) or, in the case "straight start", a pose with
straight legs (the swing measured from frame 0, so frame 0 tells nothing of which way each leg goes). It is
rendered by the project's renderer (the headlight, or in the "side light" cases a light from the upper left; smooth
shading, grey) at 256 px, and the stage fits it with the true camera from no motion (`stage.fit_animation`, every
candidate kept), under one of three weight sets:
- `parts`: the true parts (body and legs, blended over the hips as the motion is);
- `network`: the bundled model's weights, predicted from the video at its 64 px;
- `kmeans`: k-means parts of the rest pose (`static+fit`'s).

For each case and candidate: the mean vertex error in % of the box diagonal, and per leg (1 front left, 2 front
right, 3 hind left, 4 hind right; seen head-on, the hind legs stand behind the front ones) how far it moves in
depth (the mean absolute offset of its centroid from frame 0's along the camera's axis) against the truth's, the
fraction of frames where it moves the right way (of the frames where the truth moves it by more than 0.02), and
its vertices' error; and the image terms of every candidate and of the truth, as the stage's choice computes them
(`stage.fit_animation`'s `judged`), so whether the objective prefers the truth; and which components dominate
each part's vertices under the weights. `--sequential` adds the stage's frame-by-frame articulation to the
candidates. Results in `experiments/results/toy_swing.json`.

  python experiments/toy_swing.py                                # the cases of CASES, below
  python experiments/toy_swing.py --cases "base,network weights"  # some of them
  python experiments/toy_swing.py --set steps=600                # a field of the articulation's settings
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np
import trimesh

from blarm_jax.eval import fit_methods
from blarm_jax.fit import articulate, stage
from blarm_jax.fit.camera import FitCamera
from blarm_jax.geometry import unit_box_transform
from blarm_jax.render import camera as cam
from blarm_jax.render.renderer import Renderer

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import replaced, write_results  # noqa: E402

VOXEL = 0.05
SIZE = 256
FOV_DEG = 40.0
PHASE = 0.7
SIGNS = (1.0, -1.0, -1.0, 1.0)  # front left, front right, hind left, hind right: a trot

# A light from the upper left, in front (the camera's frame: x right, y up, z towards the camera), instead of the
# headlight, under which a face turned towards the camera and one turned as far away shade alike.
SIDE_LIGHT = (-0.6, 0.5, 0.62)
# name -> the options that differ from the base case
CASES = {
    "base": {},
    "straight start": {"start": "straight"},
    "network weights": {"weights": "network"},
    "k-means weights": {"weights": "kmeans"},
    "thin legs": {"leg_width": 0.05},
    "fast": {"period": 8.0},
    "wide swing": {"amplitude": 45.0},
    "oblique view": {"view": (30.0, 25.0)},
    "side view": {"view": (90.0, 10.0)},
    "flat shading": {"render": "flat"},
    "side light": {"light": SIDE_LIGHT},
    "side light straight start": {"light": SIDE_LIGHT, "start": "straight"},
    "side light network weights": {"light": SIDE_LIGHT, "weights": "network"},
    "side light side view": {"light": SIDE_LIGHT, "view": (90.0, 10.0)},
}
BASE = {"amplitude": 30.0, "period": 16.0, "frames": 16, "view": (0.0, 10.0), "start": "swung", "weights": "parts",
        "leg_width": 0.1, "light": None}


def voxel_surface(occupied_XxYxZ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The boundary of a set of voxels as a closed triangle mesh (voxel-corner coordinates), faces outwards."""
  quads = []
  padded = np.pad(occupied_XxYxZ, 1)
  for axis in range(3):
    for sign in (1, -1):
      neighbour = np.roll(padded, -sign, axis=axis)[1:-1, 1:-1, 1:-1]
      u, w = [a for a in range(3) if a != axis]
      e1, e2 = np.eye(3)[u], np.eye(3)[w]
      for index in zip(*np.nonzero(occupied_XxYxZ & ~neighbour)):
        o = np.array(index, float)
        o[axis] += sign > 0
        quad = [o, o + e1, o + e1 + e2, o + e2]
        quads.append(quad if np.dot(np.cross(e1, e2), np.eye(3)[axis] * sign) > 0 else quad[::-1])
  corners, inverse = np.unique(np.array(quads).reshape(-1, 3), axis=0, return_inverse=True)
  inverse = inverse.reshape(-1, 4)
  return corners, np.concatenate([inverse[:, [0, 1, 2]], inverse[:, [0, 2, 3]]])


def walker(leg_width: float):
  """The rest mesh (unit box), its parts' weights (V, 5: body, then the four legs) and the hips (4, 3)."""
  lo = np.array([-0.3, -0.2, -0.4])
  occupied = np.zeros((12, 13, 16), bool)

  def fill(a, b):
    i0, i1 = (np.round((np.asarray(x) - lo) / VOXEL).astype(int) for x in (a, b))
    occupied[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] = True
  fill((-0.3, 0.3, -0.4), (0.3, 0.45, 0.4))
  half = leg_width / 2
  legs = [((x - half, -0.2, z - half), (x + half, 0.3, z + half)) for x, z in
          ((0.15, 0.3), (-0.15, 0.3), (0.15, -0.3), (-0.15, -0.3))]
  for a, b in legs:
    fill(a, b)
  corners, faces = voxel_surface(occupied)
  mesh = trimesh.Trimesh(corners * VOXEL + lo, faces, process=False)
  trimesh.smoothing.filter_taubin(mesh, iterations=10)
  verts = np.asarray(mesh.vertices, np.float64)
  hips = np.array([[(a[0] + b[0]) / 2, 0.3, (a[2] + b[2]) / 2] for a, b in legs])
  weights = np.zeros((len(verts), 5))
  for k, (a, b) in enumerate(legs):
    under = ((verts[:, 0] >= a[0] - 0.02) & (verts[:, 0] <= b[0] + 0.02) & (verts[:, 2] >= a[2] - 0.02)
             & (verts[:, 2] <= b[2] + 0.02))
    weights[:, k + 1] = under * np.clip((0.32 - verts[:, 1]) / 0.06, 0.0, 1.0)
  weights[:, 0] = 1.0 - weights[:, 1:].sum(axis=1)
  center, scale = unit_box_transform(verts)
  return (verts - center) * scale, np.asarray(faces, np.int64), weights, (hips - center) * scale


def rot_x(angle: float) -> np.ndarray:
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def posed(rest_Vx3, weights_Vx5, hips_4x3, angles_4) -> np.ndarray:
  """The rest mesh with each leg turned about its hip by its angle (linear blend of the parts)."""
  out = weights_Vx5[:, :1] * rest_Vx3
  for k in range(4):
    r = rot_x(angles_4[k])
    out = out + weights_Vx5[:, k + 1:k + 2] * ((rest_Vx3 - hips_4x3[k]) @ r.T + hips_4x3[k])
  return out


def run_case(options: dict, fit_set: list, runner_cache: dict, sequential: bool = False) -> dict:
  rest, faces, parts, hips = walker(options["leg_width"])
  num_t = options["frames"]
  angle = np.deg2rad(options["amplitude"]) * np.sin(2 * np.pi * np.arange(num_t) / options["period"] + PHASE)
  if options["start"] == "straight":
    angle = angle - angle[0]
  truth = np.stack([posed(rest, parts, hips, [s * a for s in SIGNS]) for a in angle])
  mesh = truth[0]
  owner = np.argmax(parts, axis=1)  # 0 body, k the k-th leg
  center = (mesh.min(axis=0) + mesh.max(axis=0)) / 2
  az, el = options["view"]
  view = cam.orbit(az, el, 3.2, target=tuple(center), fov_deg=FOV_DEG)
  # The renderer takes the light's direction in the world; the case gives it in the camera's frame.
  light = None if options["light"] is None else np.asarray(view.view_4x4)[:3, :3].T @ np.asarray(options["light"])
  renderer = Renderer(SIZE, SIZE)
  frames, coverage = renderer.render_sequence(truth.astype(np.float32), faces, view, width=SIZE, height=SIZE,
                                              shading=options.get("render", "smooth"), light_dir=light)
  frames, masks = np.asarray(frames), np.asarray(coverage) > 0.5
  camera = FitCamera(view.view_4x4, FOV_DEG, SIZE, SIZE)
  if options["weights"] == "parts":
    weights = parts
  elif options["weights"] == "kmeans":
    weights = fit_methods.kmeans_weights(mesh.astype(np.float32), faces, 11).astype(np.float64)
  else:
    from blarm_jax.runner import Runner
    runner = runner_cache.setdefault("runner", Runner.from_checkpoint(None))
    size = runner.config.image_size
    small, _ = Renderer(size, size).render_sequence(truth.astype(np.float32), faces, view, width=size, height=size,
                                                    light_dir=light)
    c, s = unit_box_transform(mesh)
    weights = runner.predict_window(np.asarray(small)[:runner.max_frames], ((mesh - c) * s).astype(np.float32),
                                    faces).weights.astype(np.float64)
  num_k = weights.shape[1] + 1
  # Which components dominate each part's vertices (the true parts: one each).
  heaviest = np.argmax(weights, axis=1)
  dominant = {part: {int(k): int(n) for k, n in enumerate(np.bincount(heaviest[owner == i], minlength=num_k - 1)) if n}
              for i, part in enumerate(("body", "leg 1", "leg 2", "leg 3", "leg 4"))}
  identity = np.broadcast_to(np.eye(3), (num_t, num_k, 3, 3)).copy()
  settings = dataclasses.replace(stage.FitSettings(), articulation=replaced(stage.FitSettings().articulation, fit_set),
                                 sequential=articulate.SequentialSettings() if sequential else None)
  t0 = time.perf_counter()
  fit = stage.fit_animation(mesh, faces, frames, masks, identity, np.zeros((num_t, num_k, 3)), weights,
                            camera=camera, settings=settings, keep_candidates=True,
                            judged={"truth": truth, "static, judged": np.repeat(mesh[None], num_t, axis=0)})
  seconds = time.perf_counter() - t0
  diagonal = float(np.linalg.norm(mesh.max(axis=0) - mesh.min(axis=0)))
  axis = -np.asarray(view.view_4x4)[2, :3]  # the camera's viewing direction in the world

  def scored(verts):
    out = {"error %": round(float(np.linalg.norm(verts - truth, axis=-1).mean() / diagonal * 100), 3), "legs": []}
    for k in range(1, 5):
      on = owner == k
      depth = (verts[:, on].mean(axis=1) - verts[0, on].mean(axis=0)) @ axis
      true_depth = (truth[:, on].mean(axis=1) - truth[0, on].mean(axis=0)) @ axis
      moving = np.abs(true_depth) > 0.02
      out["legs"].append({
          "depth": round(float(np.abs(depth).mean()), 4), "true depth": round(float(np.abs(true_depth).mean()), 4),
          "right way": round(float(np.mean(np.sign(depth[moving]) == np.sign(true_depth[moving]))), 2),
          "error %": round(float(np.linalg.norm(verts[:, on] - truth[:, on], axis=-1).mean() / diagonal * 100), 2)})
    return out
  # The judged animations go through the same terms as the candidates (a check of the mapping).
  assert abs(fit.costs["static, judged"]["total"] - fit.costs["static"]["total"]) <= 1e-3 * fit.costs["static"]["total"]
  rows = {"static": scored(np.repeat(mesh[None], num_t, axis=0))}
  for name in fit.candidates:
    if name not in ("static", "model"):
      rows[name] = scored(fit.candidate_vertices(name))
      rows[name]["image terms"] = {k: round(v, 1) for k, v in fit.costs[name].items()}
  rows["static"]["image terms"] = {k: round(v, 1) for k, v in fit.costs["static"].items()}
  return {"options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
          "choice": fit.choice, "chosen error %": rows[fit.choice]["error %"] if fit.choice in rows else None,
          "dominant components": dominant, "truth image terms": {k: round(v, 1) for k, v in fit.costs["truth"].items()}, "candidates": rows,
          "seconds": round(seconds, 1)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--cases", default=",".join(CASES), help="comma-separated names of CASES")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                 help="a field of the articulation's settings (fit.articulate.ArticulationSettings)")
  p.add_argument("--sequential", action="store_true",
                 help="the stage's frame-by-frame articulation among the candidates (`FitSettings.sequential`)")
  p.add_argument("--out", default="experiments/results/toy_swing")
  args = p.parse_args(argv)
  unknown = [name for name in args.cases.split(",") if name not in CASES]
  if unknown:
    p.error(f"unknown case(s) {', '.join(map(repr, unknown))}; the cases are {', '.join(map(repr, CASES))}")
  rows, cache = {}, {}
  for name in args.cases.split(","):
    rows[name] = run_case({**BASE, **CASES[name]}, args.set, cache, args.sequential)
    r = rows[name]
    legs = " ".join(f"{leg['error %']:.1f}" for leg in r["candidates"][r["choice"]]["legs"])
    print(f"{name:16s} static {r['candidates']['static']['error %']:.2f}%  kept {r['choice']} "
          f"{r['chosen error %']:.2f}% (legs {legs})  image terms: truth {r['truth image terms']['total']:.0f}, kept "
          f"{r['candidates'][r['choice']]['image terms']['total']:.0f}, static "
          f"{r['candidates']['static']['image terms']['total']:.0f}"
          f"  {r['seconds']:.0f} s", flush=True)
  write_results(args.out, "experiments/toy_swing.py", argv if argv is not None else sys.argv[1:], rows, {})
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
