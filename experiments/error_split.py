"""Where the fit's error lies: in the image plane or in depth, and how much of it the network's weights bound.

  python experiments/error_split.py [--synthetic 12] [--only UID,UID] [--out experiments/results/error_split]
      [--rigid-set depth_weight=10 ...] [--search-set margin=0.004 ...] [--translation-free-prior] [--mirrored]
      [--from-oracle] [--sequential]
      [--fill-components | --fill-after-turns]

Windows, videos and cameras are the benchmark's (`fit_windows.py`), with the true camera; on the welded mesh in its
unit box. Per window, mean vertex L2 in the unit box against the true vertices:

- The articulation oracle (each component's rigid motion per frame fitted to the true vertices by least squares,
  `geometry.refit_bone_transforms`) under other weight sets of the same number of components: the network's, its
  softmax temperature changed (its log-weights times 0.5, 2, and 50: nearly one-hot), the network's with its
  unused components filled (`filled`: while a component dominates under 1% of the vertices, the largest part is
  split in two by 2-means of its vertices' positions and one half handed to it, the network's blend kept
  elsewhere), and k-means parts of the welded positions (`eval.fit_methods.kmeans_weights`, as `static+fit`
  takes them), and the weights the articulation from the turns ends with (the articulation's own). Beside them,
  how many components dominate at least 1% of the vertices in each.
- The stage's own steps from the tracked pose (`fit.rigid`, with `--rigid-set`), the turns (`fit.pose_search`, with
  `--search-set`) and
  the articulation from the turns (`fit.articulate`, default settings), each error split in the camera's frame:
  the mean absolute offset across the line of sight (x, y) and along it (depth); the whole object's depth drift
  (the mean over vertices of the signed depth offset, per frame, its absolute value averaged over frames) and the
  error once that drift is taken out.

`--translation-free-prior`: the articulation's closeness to its start measured on each frame's vertex
displacements less their mean, so that a move of the whole object (in depth, among others) is free of it and the
image terms alone decide it. `--fill-components`: the stages run with the filled weights instead of the
network's; `--fill-after-turns`: the turns with the network's weights, then the articulation with the filled
ones, each new component started at the turns' motion of the one it took its part from. `--mirrored`: also the
articulation from the turns mirrored in depth (`mirrored`: each component's motion relative to the tracked pose,
in the camera's frame, reflected through the plane at the depth of the component's centre; the two reflections
make a rigid motion that moves the centre across the line of sight as before and along it the other way), and
which of the two articulations the image terms prefer. `--from-oracle`: also the articulation started from the
articulation oracle of its own weights (the motion of each component fitted to the true vertices under the weights
the articulation from the turns ended with), with those weights, and the image terms of both articulations: where
the one from the oracle ends nearer the truth with lower image terms, the objective prefers the answer and the
start is what the stage lacks. `--sequential`: also the articulation with its own weights grown a frame at a time
from no motion (`fit_windows.sequential_articulation`), as it ends and with each frame's depth set to the tracked
pose's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.eval import fit_methods
from blarm_jax.eval.oracle import kmeans
from blarm_jax.fit import articulate, observe, pose_search, rigid, weld
from blarm_jax.geometry import blend_world, refit_bone_transforms

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import (by_group, fit_windows, replaced, sequential_articulation, split,  # noqa: E402
                         write_results)

IMAGE_TERMS = ("track", "colour", "inside", "coverage", "shading", "image_edge")  # what the choice reads, when on
TEMPERATURES = {"network": 1.0, "network x0.5": 0.5, "network x2": 2.0, "network x50": 50.0}


def tempered(weights_VxK: np.ndarray, factor: float) -> np.ndarray:
  logits = np.log(np.maximum(weights_VxK, 1e-12)) * factor
  e = np.exp(logits - logits.max(axis=1, keepdims=True))
  return e / e.sum(axis=1, keepdims=True)


def filled(weights_VxK: np.ndarray, rest_Vx3: np.ndarray, min_fraction: float = 0.01):
  """The network's weights with its unused components filled (module docstring), and for each component the one
  whose part it took (itself where it took none)."""
  weights = np.array(weights_VxK, np.float64)
  num_v, num_k = weights.shape
  source = np.arange(num_k)
  for _ in range(num_k):
    dominant = weights.argmax(axis=1)
    counts = np.bincount(dominant, minlength=num_k)
    unused = np.flatnonzero(counts < min_fraction * num_v)
    if not len(unused):
      break
    largest = counts.argmax()
    members = np.flatnonzero(dominant == largest)
    half = members[kmeans(rest_Vx3[members], 2, 20, np.random.default_rng(0)) == 1]
    weights[half, unused[0]] += weights[half, largest]
    source[unused[0]] = source[largest]
    weights[half, largest] = 0.0
    weights[half] = np.maximum(weights[half], 1e-6)
    weights /= weights.sum(axis=1, keepdims=True)
  return weights, source


def translation_free_prior(objective_terms):
  """`articulate.objective_terms` with its `prior` on displacements less their per-frame mean (module docstring)."""
  def terms(params, start_verts, logits0, start_rot, start_trans, verts, data, hyper, *args, **kwargs):
    out = objective_terms(params, start_verts, logits0, start_rot, start_trans, verts, data, hyper, *args, **kwargs)
    vert_w = data["vert_w"]
    rot, trans = articulate.transforms(params["xi"], start_rot, start_trans, verts, vert_w)
    moved = articulate.blend(rot, trans, jax.nn.softmax(params["logits"], axis=-1), verts) - start_verts
    mean = jnp.sum(vert_w[None, :, None] * moved, axis=1, keepdims=True) / jnp.sum(vert_w)
    out["prior"] = hyper["prior_weight"] * jnp.sum(vert_w[None, :, None] * jnp.square(moved - mean))
    return out
  return terms


def mirrored(rot_TxKx3x3, trans_TxKx3, track_rot_Tx3x3, track_trans_Tx3, view_4x4, centres_Kx3):
  """World transforms (T, K, 3, 3), (T, K, 3): the components' motion mirrored in depth (module docstring)."""
  eye_rot, eye_trans = view_4x4[:3, :3], view_4x4[:3, 3]
  flip = np.diag([1.0, 1.0, -1.0])
  out_rot, out_trans = np.empty_like(rot_TxKx3x3), np.empty_like(trans_TxKx3)
  for t in range(rot_TxKx3x3.shape[0]):
    pose_rot, pose_trans = eye_rot @ track_rot_Tx3x3[t], eye_rot @ track_trans_Tx3[t] + eye_trans  # tracked, in eye
    for k in range(rot_TxKx3x3.shape[1]):
      shift = np.array([0.0, 0.0, 2.0 * (pose_rot @ centres_Kx3[k] + pose_trans)[2]])
      dev_rot = eye_rot @ rot_TxKx3x3[t, k] @ pose_rot.T  # the component's pose = dev o tracked, in eye
      dev_trans = eye_rot @ trans_TxKx3[t, k] + eye_trans - dev_rot @ pose_trans
      new_rot, new_trans = flip @ dev_rot @ flip, flip @ dev_rot @ shift + flip @ dev_trans + shift
      out_rot[t, k] = eye_rot.T @ new_rot @ pose_rot
      out_trans[t, k] = eye_rot.T @ (new_rot @ pose_trans + new_trans - eye_trans)
  return out_rot, out_trans


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--gltf-dir", default="../shared/data/gltf")
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--only", default=None, help="comma-separated window uids")
  p.add_argument("--out", default="experiments/results/error_split")
  p.add_argument("--rigid-set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--search-set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--translation-free-prior", action="store_true")
  p.add_argument("--mirrored", action="store_true")
  p.add_argument("--from-oracle", action="store_true")
  p.add_argument("--sequential", action="store_true")
  fill = p.add_mutually_exclusive_group()
  fill.add_argument("--fill-components", action="store_true")
  fill.add_argument("--fill-after-turns", action="store_true")
  args = p.parse_args(argv)
  if args.translation_free_prior:  # looked up when `articulate._optimize` is first traced
    articulate.objective_terms = translation_free_prior(articulate.objective_terms)
  rigid_settings = replaced(rigid.RigidSettings(), args.rigid_set)
  search_settings = replaced(pose_search.SearchSettings(), args.search_set)
  art_settings = articulate.ArticulationSettings()
  rows: dict[str, dict] = {}
  for win in fit_windows(args.gltf_dir, args.synthetic, args.only):
    camera = win.camera
    welded = weld.weld(win.norm[0].astype(np.float64), win.faces)
    rest = welded.verts.astype(np.float64)
    truth = np.stack([welded.average(frame.astype(np.float64)) for frame in win.norm])
    weights = welded.average(np.asarray(win.prediction.weights, np.float64))
    weights /= weights.sum(axis=1, keepdims=True)
    num_k = weights.shape[1]
    sets = {name: tempered(weights, factor) for name, factor in TEMPERATURES.items()}
    sets["network, filled"], source = filled(weights, rest)
    sets["k-means"] = welded.average(fit_methods.kmeans_weights(win.norm[0], win.faces, num_k))
    bound, parts = {}, {}
    for name, w in sets.items():
      rot, trans = refit_bone_transforms(rest, w, truth)
      bound[name] = float(np.linalg.norm(blend_world(rot, trans, w, rest) - truth, axis=-1).mean())
      parts[name] = int((np.bincount(w.argmax(axis=1), minlength=num_k) >= 0.01 * len(rest)).sum())
    if args.fill_components:
      weights = sets["network, filled"]
    obs = observe.observe(win.frames, win.masks)
    track = rigid.track_rigid(rest, welded.faces, camera, obs, rigid_settings)
    turned_rot, turned_trans, _ = pose_search.search_turns(rest, welded.faces, weights, camera, obs.masks,
                                                           track.rotations, track.translations,
                                                           search_settings, tracks=track,
                                                           frames_TxHxWx3=obs.frames)
    groups = weld.normal_groups(win.faces)
    prepared = articulate.prepare(rest.astype(np.float32), welded.faces, camera, obs, track, art_settings,
                                  normal_groups_Fx3=groups)
    if args.fill_after_turns:  # a new component starts where the one it took its part from was turned
      weights, turned_rot, turned_trans = sets["network, filled"], turned_rot[:, source], turned_trans[:, source]
    fit = articulate.articulate(rest.astype(np.float32), welded.faces, camera, obs, track, turned_rot, turned_trans,
                                weights.astype(np.float32), art_settings, prepared=prepared)
    eye_rot = np.asarray(camera.view_4x4, np.float64)[:3, :3]
    tracked = np.einsum("tij,vj->tvi", track.rotations, rest) + track.translations[:, None]
    stages = {"static": split(np.repeat(rest[None], len(truth), axis=0), truth, eye_rot),
              "tracked": split(tracked, truth, eye_rot),
              "turns": split(blend_world(turned_rot, turned_trans, weights, rest), truth, eye_rot),
              "articulation": split(fit.vertices, truth, eye_rot)}
    own = np.asarray(fit.weights, np.float64)
    own /= own.sum(axis=1, keepdims=True)
    own_rot, own_trans = refit_bone_transforms(rest, own, truth)
    bound["the articulation's own"] = float(np.linalg.norm(blend_world(own_rot, own_trans, own, rest) - truth,
                                                           axis=-1).mean())
    parts["the articulation's own"] = int((np.bincount(own.argmax(axis=1), minlength=num_k)
                                           >= 0.01 * len(rest)).sum())
    row = {"components": num_k, "bound": bound, "dominant_parts": parts, "stages": stages}
    if args.from_oracle:
      again = articulate.articulate(rest.astype(np.float32), welded.faces, camera, obs, track, own_rot, own_trans,
                                    own.astype(np.float32), art_settings, prepared=prepared)
      stages["articulation from the oracle of its own weights"] = split(again.vertices, truth, eye_rot)
      row["image_terms"] = {name: float(sum(f.losses["final"].get(k, 0.0) for k in IMAGE_TERMS))
                            for name, f in (("articulation", fit),
                                            ("articulation from the oracle of its own weights", again))}
    if args.sequential:
      scene = {"welded": welded, "camera": camera, "obs": obs, "track": track, "settings": art_settings,
               "prepared": prepared, "normal_groups": groups}
      for variant, verts in sequential_articulation(scene, own).items():
        stages[f"sequential articulation, {variant}"] = split(verts, truth, eye_rot)
    if args.mirrored:
      centres = (weights.T @ rest) / np.maximum(weights.sum(axis=0), 1e-12)[:, None]
      mirror_rot, mirror_trans = mirrored(turned_rot, turned_trans, track.rotations, track.translations,
                                          np.asarray(camera.view_4x4, np.float64), centres)
      other = articulate.articulate(rest.astype(np.float32), welded.faces, camera, obs, track, mirror_rot,
                                    mirror_trans, weights.astype(np.float32), art_settings, prepared=prepared)
      stages["mirrored turns"] = split(blend_world(mirror_rot, mirror_trans, weights, rest), truth, eye_rot)
      stages["articulation from the mirrored turns"] = split(other.vertices, truth, eye_rot)
      image = {name: float(sum(f.losses["final"].get(k, 0.0) for k in IMAGE_TERMS))
               for name, f in (("articulation", fit), ("articulation from the mirrored turns", other))}
      row.setdefault("image_terms", {}).update(image)
      stages["the one of the two the image terms prefer"] = stages[min(image, key=image.get)]
    rows[win.uid] = row
    print(f"{win.uid}: bound " + ", ".join(f"{k} {v:.4f} ({parts[k]} parts)" for k, v in bound.items()) + "; "
          + "; ".join(f"{k} {s['l2']:.4f} (across {s['across']:.4f}, depth {s['depth']:.4f}, drift "
                      f"{s['depth_drift']:.4f})" for k, s in stages.items()), flush=True)
  summary = {}
  for group, picked in by_group(rows):
    summary[group] = {
        "bound": {k: float(np.mean([r["bound"][k] for r in picked])) for k in picked[0]["bound"]},
        "dominant_parts": {k: float(np.mean([r["dominant_parts"][k] for r in picked])) for k in picked[0]["bound"]},
        "stages": {s: {k: float(np.mean([r["stages"][s][k] for r in picked])) for k in picked[0]["stages"][s]}
                   for s in picked[0]["stages"]},
        "windows": len(picked)}
    print(f"{group}: " + json.dumps(summary[group]))
  write_results(args.out, "experiments/error_split.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
