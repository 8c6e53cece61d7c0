"""Is the articulation held back by its objective or by its starts? The articulation started at the bound.

  python experiments/articulation_basin.py [--synthetic 12] [--out experiments/results/articulation_basin]
      [--only UID,UID] [--set smooth_weight=0 ...] [--search-set scales=1,0.5 ...]
      [--rigid-set shading_weight=100 ...] [--starts NAME,NAME] [--true-tracks] [--weights network,oracle,...]
      [--depth-factors 2,-2]
  (`--set`: a field of `ArticulationSettings`, for every start; `--search-set`: one of `pose_search.SearchSettings`,
  a tuple as comma-separated numbers; `--rigid-set`: one of `rigid.RigidSettings`; `--starts`: some of the starts
  below, by name)

Windows, videos and cameras are the benchmark's (`python -m blarm_jax.eval run --fit`: the four real assets and the
synthetic test objects, the first window of each clip, the fit's video at 256 px with the render's masks), with the
true camera. On the welded mesh in its unit box, with the network's weights: the global tracking (`fit.rigid`), then
the articulation (`fit.articulate`, default settings) from three starts: the articulation oracle (each component's
rigid motion per frame fitted to the true vertices by least squares: the bound of the articulation with the network's
weights), the turns about the joints (`fit.pose_search`, the stage's first start), and every component on the tracked
pose (and, with `--starts`, the network's own root-relative components on the tracked pose, no motion, and the turns
searched from no motion, the stage's second start and the one before it, the turns from the tracked pose held at frame
0's depth, `pinned_track`, from the tracked centre's path without the whole object's turn, and from the end of the
turns' articulation mirrored in depth about the tracked pose, `depth_ambiguity.scaled_in_depth` by -1, its components
refitted under the weights: the same pixels, each part's motion in depth reversed; with `--depth-factors`, that
end's depth offsets scaled by each factor instead, `depth_ambiguity.scaled_in_depth`). Printed and saved per
window and start: the mean vertex L2 in the unit box before and after, the image terms at the start, and the
objective's terms after: the image terms (what the stage's choice reads) and the whole objective but its closeness to
the start (which each start measures from itself). An articulation that stays near the oracle from the oracle, at a
lower objective than it reaches from its own starts, has the right minimum and the wrong starts. With
`--true-tracks`, the tracks that the turns and the articulation read are the truth's (`experiments/track_bound.py`).
With `--weights`, every start is run under each of the weight sets named, in one process (the rows' names then
start with the set's): `network` (the default), `oracle` (the weights of the benchmark's `oracle`, fitted with the
motion to the true vertices: `eval.oracle.fit_oracle`, J = the network's components + 1, kmeans init, 200 Adam
iterations), `clusters` (one-hot parts grouped by their true trajectories, `eval.oracle.cluster_trajectories`: what
an exact motion segmentation would give) and `k-means` (parts of the positions, as `static+fit` takes them). The
oracle start is then the articulation oracle of that weight set. What the fit would gain from weights better than
the network's, with its own starts and objective.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

from blarm_jax.eval import fit_methods
from blarm_jax.eval.oracle import OracleConfig, cluster_trajectories, fit_oracle
from blarm_jax.fit import articulate, observe, pose_search, rigid, stage, weld
from blarm_jax.geometry import blend_world, refit_bone_transforms

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import by_group, fit_windows, replaced, write_results  # noqa: E402  (the benchmark's windows)
from track_bound import Truth, with_true_tracks  # noqa: E402
from depth_ambiguity import scaled_in_depth  # noqa: E402

# What the stage's choice reads (shading and image edges: when on).
IMAGE_TERMS = ("track", "colour", "inside", "coverage", "shading", "image_edge")
START_NAMES = ("from the oracle", "from the turns", "from the tracked pose", "from the model on the track",
               "from no motion", "from the turns on no motion", "from the turns on the pinned track",
               "from the turns on the track's translation", "from the turns' end mirrored in depth")
WEIGHT_SETS = ("network", "oracle", "clusters", "k-means")


def weight_set(name, network_VxK, rest_Vx3, faces_Fx3, truth_TxVx3):
  """(V, K) weights on the welded mesh: the network's, or one of the sets of `--weights` (module docstring)."""
  num_k = network_VxK.shape[1]
  if name == "network":
    return network_VxK
  if name == "oracle":
    return np.asarray(fit_oracle(truth_TxVx3, OracleConfig(num_components=num_k + 1, num_iters=200)).weights,
                      np.float64)
  if name == "clusters":
    weights = np.full((len(rest_Vx3), num_k), 1e-3)
    weights[np.arange(len(rest_Vx3)), cluster_trajectories(truth_TxVx3, num_k)] = 1.0
    return weights / weights.sum(axis=1, keepdims=True)
  return np.asarray(fit_methods.kmeans_weights(rest_Vx3, faces_Fx3, num_k), np.float64)


def pinned_track(rest_Vx3, camera, rot_Tx3x3, trans_Tx3):
  """(T, 3) translations of the tracked pose moved along each frame's line of sight through the object's centre
  so that the centre keeps its pixel and frame 0's depth (the pose scaled about the camera's centre: the same
  image up to the perspective of the object's own depth)."""
  center = np.asarray(rest_Vx3, np.float64).mean(axis=0)
  view = np.asarray(camera.view_4x4, np.float64)
  moved = np.einsum("tij,j->ti", rot_Tx3x3, center) + trans_Tx3
  eye = moved @ view[:3, :3].T + view[:3, 3]
  depth0 = -(view[:3, :3] @ center + view[:3, 3])[2]
  eye = eye * (depth0 / -eye[:, 2])[:, None]
  return (eye - view[:3, 3]) @ view[:3, :3] - np.einsum("tij,j->ti", rot_Tx3x3, center)


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--gltf-dir", default="../shared/data/gltf")
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--out", default="experiments/results/articulation_basin")
  p.add_argument("--only", default=None, help="comma-separated window uids")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--search-set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--rigid-set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--true-tracks", action="store_true",
                 help="the tracks seeded in frame 0 at their true projections (`track_bound.with_true_tracks`)")
  p.add_argument("--starts", default="from the oracle,from the turns,from the tracked pose",
                 help="comma-separated start names (also: 'from the model on the track', 'from no motion', "
                      "'from the turns on no motion', 'from the turns on the pinned track', "
                      "\"from the turns on the track's translation\")")
  p.add_argument("--weights", default="network", help=f"comma-separated weight sets: {', '.join(WEIGHT_SETS)}")
  p.add_argument("--depth-factors", default="", metavar="F,F",
                 help="one more start per factor (needs 'from the turns'): the turns' end with each vertex's depth "
                      "offset from the tracked pose scaled by it along its line of sight, refitted, articulated")
  args = p.parse_args(argv)
  depth_factors = [float(f) for f in args.depth_factors.split(",") if f]
  starts = args.starts.split(",")
  weight_names = args.weights.split(",")
  if sorted(set(weight_names) - set(WEIGHT_SETS)):
    p.error(f"unknown weight set(s) in {args.weights!r}: choose from {', '.join(WEIGHT_SETS)}")
  unknown = sorted(set(starts) - set(START_NAMES))
  if unknown:
    p.error(f"unknown start(s) {', '.join(unknown)}: choose from {', '.join(START_NAMES)}")
  if ("from the turns' end mirrored in depth" in starts or depth_factors) and "from the turns" not in starts:
    p.error("the starts from the turns' end (mirrored in depth, --depth-factors) need \"from the turns\" among "
            "--starts")
  art_settings = replaced(articulate.ArticulationSettings(), args.set)
  search_settings = replaced(pose_search.SearchSettings(), args.search_set)
  rigid_settings = replaced(rigid.RigidSettings(), args.rigid_set)
  rows: dict[str, dict] = {}
  for win in fit_windows(args.gltf_dir, args.synthetic, args.only):
    norm, camera = win.norm, win.camera
    welded = weld.weld(norm[0].astype(np.float64), win.faces)
    rest = welded.verts.astype(np.float64)
    truth = np.stack([welded.average(frame.astype(np.float64)) for frame in norm])
    weights = welded.average(np.asarray(win.prediction.weights, np.float64))
    weights /= weights.sum(axis=1, keepdims=True)
    obs = observe.observe(win.frames, win.masks)
    track = rigid.track_rigid(rest, welded.faces, camera, obs, rigid_settings)
    if args.true_tracks:
      track = with_true_tracks(track, Truth(win))
    network_weights = weights
    row = {}
    for weights_name in weight_names:
      weights = weight_set(weights_name, network_weights, rest, welded.faces, truth)
      prefix = "" if weight_names == ["network"] else f"{weights_name}: "
      num_k = weights.shape[1]
      rigid_rot = np.repeat(track.rotations[:, None], num_k, axis=1)
      rigid_trans = np.repeat(track.translations[:, None], num_k, axis=1)
      turned_rot, turned_trans, _ = pose_search.search_turns(rest, welded.faces, weights, camera, obs.masks,
                                                             track.rotations, track.translations,
                                                             search_settings, tracks=track,
                                                             frames_TxHxWx3=obs.frames)
      oracle_rot, oracle_trans = refit_bone_transforms(rest, weights, truth)
      identity_rot = np.broadcast_to(np.eye(3), (len(norm), num_k, 3, 3)).copy()
      zero_trans = np.zeros((len(norm), num_k, 3))
      if "from the turns on no motion" in starts:  # the turns about the joints from no motion instead of the track
        still_rot, still_trans, _ = pose_search.search_turns(
            rest, welded.faces, weights, camera, obs.masks, identity_rot[:, 0], zero_trans[:, 0], search_settings,
            tracks=track, frames_TxHxWx3=obs.frames)
      else:
        still_rot, still_trans = identity_rot, zero_trans
      pinned_rot, pinned_trans = rigid_rot, rigid_trans
      moved_rot, moved_trans = rigid_rot, rigid_trans
      if "from the turns on the track's translation" in starts:  # the tracked centre's path, no turn of the whole
        centre = rest.mean(axis=0)
        path = np.einsum("tij,j->ti", track.rotations, centre) + track.translations - centre
        moved_rot, moved_trans, _ = pose_search.search_turns(
            rest, welded.faces, weights, camera, obs.masks, identity_rot[:, 0], path, search_settings, tracks=track,
            frames_TxHxWx3=obs.frames)
      if "from the turns on the pinned track" in starts:  # the tracked pose held at frame 0's depth, then the turns
        pin_t = pinned_track(rest, camera, track.rotations, track.translations)
        # How much of the silhouette the rigid pose loses when pinned: the smallest ratio of IoUs over the frames.
        posed = [np.einsum("tij,vj->tvi", track.rotations, rest) + tr[:, None] for tr in (track.translations, pin_t)]
        iou_tracked, iou_pinned = (stage.ious(stage.silhouettes(v, welded.faces, camera), obs.masks) for v in posed)
        pinned_ratio = float(np.min(iou_pinned[1:] / np.maximum(iou_tracked[1:], 1e-9)))
        pinned_rot, pinned_trans, _ = pose_search.search_turns(
            rest, welded.faces, weights, camera, obs.masks, track.rotations, pin_t, search_settings, tracks=track,
            frames_TxHxWx3=obs.frames)
      # The network's components (root-relative, component 0 its root) carried by the tracked pose instead.
      rel_rot = np.asarray(win.prediction.rotations, np.float64)[:, 1:]
      rel_trans = np.asarray(win.prediction.translations, np.float64)[:, 1:]
      model_rot = np.einsum("tij,tkjl->tkil", track.rotations, rel_rot)
      model_trans = np.einsum("tij,tkj->tki", track.rotations, rel_trans) + track.translations[:, None]
      prepared = articulate.prepare(rest.astype(np.float32), welded.faces, camera, obs, track, art_settings,
                                    normal_groups_Fx3=weld.normal_groups(win.faces))

      def l2(verts_TxVx3):
        return float(np.linalg.norm(np.asarray(verts_TxVx3, np.float64) - truth, axis=-1).mean())
      def articulated(name, srot, strans):
        fit = articulate.articulate(rest.astype(np.float32), welded.faces, camera, obs, track, srot, strans,
                                    weights.astype(np.float32), art_settings, prepared=prepared)
        final = fit.losses["final"]
        row[prefix + name] = {"start_l2": l2(blend_world(srot, strans, weights, rest)), "final_l2": l2(fit.vertices),
                     "start_image_terms": float(sum(fit.losses["start"].get(k, 0.0) for k in IMAGE_TERMS)),
                     "image_terms": float(sum(final.get(k, 0.0) for k in IMAGE_TERMS)),
                     "objective": float(sum(final.values())),
                     "objective_but_prior": float(sum(v for k, v in final.items() if k != "prior")), "terms": final}
        return fit
      fits = {}
      for name, (srot, strans) in (("from the oracle", (oracle_rot, oracle_trans)),
                                   ("from the turns", (turned_rot, turned_trans)),
                                   ("from the tracked pose", (rigid_rot, rigid_trans)),
                                   ("from the model on the track", (model_rot, model_trans)),
                                   ("from no motion", (identity_rot, zero_trans)),
                                   ("from the turns on no motion", (still_rot, still_trans)),
                                   ("from the turns on the pinned track", (pinned_rot, pinned_trans)),
                                   ("from the turns on the track's translation", (moved_rot, moved_trans))):
        if name not in starts:
          continue
        fits[name] = articulated(name, srot, strans)
      # The turns' articulation moved along each vertex's line of sight so that its depth offset from the tracked
      # pose is scaled by a factor (`depth_ambiguity.scaled_in_depth`: the same pixels; -1, the mirror, reverses each
      # part's depth motion), its components refitted to that under the start's weights: a second articulation,
      # which the objective judges (needs "from the turns" among the starts).
      stretches = ([("from the turns' end mirrored in depth", -1.0)]
                   if "from the turns' end mirrored in depth" in starts else [])
      stretches += [(f"from the turns' end, depth x{factor:g}", factor) for factor in depth_factors]
      if stretches:
        posed = np.einsum("tij,vj->tvi", track.rotations, rest) + track.translations[:, None]
        turned_end = np.asarray(fits["from the turns"].vertices, np.float64)
      for name, factor in stretches:
        stretched = scaled_in_depth(turned_end, posed, camera.view_4x4, factor)
        articulated(name, *refit_bone_transforms(rest, weights, stretched))
      if "from the turns on the pinned track" in starts:
        row[prefix + "from the turns on the pinned track"]["rigid_iou_ratio"] = pinned_ratio
    rows[win.uid] = row
    print(f"{win.uid}: " + "; ".join(
        f"{name} {r['start_l2']:.4f} -> {r['final_l2']:.4f} (image {r['image_terms']:.0f}, "
        f"all but the prior {r['objective_but_prior']:.0f})"
        for name, r in row.items()), flush=True)
  summary = {}
  for group, picked in by_group(rows):
    summary[group] = {name: {"start_l2": float(np.mean([r[name]["start_l2"] for r in picked])),
                             "final_l2": float(np.mean([r[name]["final_l2"] for r in picked]))} for name in picked[0]}
    for key in ("image_terms", "objective_but_prior"):
      for prefix in ([""] if weight_names == ["network"] else [f"{w}: " for w in weight_names]):
        oracle = prefix + "from the oracle"
        if oracle in picked[0]:  # among the starts of the same weight set
          summary[group][f"lowest {key} {oracle}"] = int(sum(
              r[oracle][key] < min(v[key] for n, v in r.items() if n != oracle and n.startswith(prefix))
              for r in picked))
    summary[group]["windows"] = len(picked)
    print(f"{group}: " + json.dumps(summary[group]))
  write_results(args.out, "experiments/articulation_basin.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
