"""Each stage of the fitting stage against its bound, on a few rendered windows with their ground truth.

  python experiments/fit_probe.py --out experiments/results/fit_probe [--synthetic 4] [--size 256]

Windows: the demo's Fox "Walk" (the demo's camera) and synthetic test objects (seeds from 2000000, 16 frames,
a camera drawn in the bundled model's band of views). Mean vertex L2 in the unit box of frame 0, per window:
static mesh, the bundled model alone, the global rigid bound (the L2-optimal rigid motion per frame), the
tracked rigid motion (known camera, and estimated camera), and the articulation from its two starts (the
tracked pose, no motion), each with the network's weights. `python -m blarm_jax.eval run --fit` measures the whole
stage (with its choice) in the benchmark's metrics.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from blarm_jax import demo
from blarm_jax.data import synthetic

from blarm_jax.eval.oracle import rigid_fit
from blarm_jax.fit import camera as fit_camera
from blarm_jax.fit import articulate, observe, rigid, weld
from blarm_jax.data.sequence import load_sequence
from blarm_jax.io import video as video_io
from blarm_jax.render import camera as cam
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner

FOV = 40.0


def scene_of(seq, view, size, renderer):
  seq = seq.normalized()
  distance = cam.framing_distance(seq.vertices.reshape(-1, 3), *view, FOV)
  camera = cam.orbit(*view, distance, target=(0.0, 0.0, 0.0), fov_deg=FOV)
  frames, masks = renderer.render_sequence(seq.vertices, seq.faces, camera, width=size, vertex_colors=seq.vertex_colors,
                                           uv=seq.uv, texture=seq.texture)
  return seq, fit_camera.FitCamera(camera.view_4x4, FOV, size, size), np.asarray(frames), np.asarray(masks) > 0.5


def mean_l2(a, b):
  return float(np.linalg.norm(np.asarray(a, np.float64) - b, axis=-1).mean())


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="experiments/results/fit_probe")
  p.add_argument("--synthetic", type=int, default=4)
  p.add_argument("--size", type=int, default=256)
  p.add_argument("--estimate-camera", action="store_true")
  p.add_argument("--only", default=None)
  p.add_argument("--steps", type=int, default=300)
  args = p.parse_args(argv)
  predictor = Runner.from_checkpoint(None)
  renderer = Renderer(args.size, args.size)
  scenes = []
  fox = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=predictor.fps).window(0, demo.MAX_FRAMES)
  scenes.append(("fox_walk", fox, demo.demo_view(demo.VIEW_SEED, predictor.views)))
  rng = np.random.default_rng(0)
  for k in range(args.synthetic):
    seq = synthetic.generate(2000000 + k, num_frames=16, fps=predictor.fps)
    views = predictor.views
    scenes.append((f"synthetic_{2000000 + k}", seq, (float(rng.uniform(*views["azimuth_deg"])),
                                                     float(rng.uniform(*views["elevation_deg"])))))
  rows = []
  for name, seq, view in scenes:
    if args.only and args.only not in name:
      continue
    seq, camera, frames, masks = scene_of(seq, view, args.size, renderer)
    gt = seq.vertices.astype(np.float64)
    rest = gt[0]
    row = {"window": name, "frames": int(len(gt))}
    row["static"] = mean_l2(np.broadcast_to(rest, gt.shape), gt)
    small = video_io.center_square_crop(frames, predictor.config.image_size)
    anim = predictor.predict(small, rest.astype(np.float32), seq.faces)
    row["model"] = mean_l2(anim.vertices, gt)
    rot, trans = rigid_fit(rest, gt)
    row["global_bound"] = mean_l2(np.einsum("tij,vj->tvi", rot, rest) + trans[:, None], gt)
    t0 = time.perf_counter()
    obs = observe.observe(frames, None)
    row["mask_iou_vs_render"] = float(np.mean([(m & o).sum() / max((m | o).sum(), 1) for m, o in zip(masks, obs.masks)]))
    t1 = time.perf_counter()
    track = rigid.track_rigid(rest, seq.faces, camera, obs)
    t2 = time.perf_counter()
    row["rigid_tracked"] = mean_l2(np.einsum("tij,vj->tvi", track.rotations, rest) + track.translations[:, None], gt)
    row["seconds_observe"], row["seconds_rigid"] = t1 - t0, t2 - t1
    welded = weld.weld(rest, seq.faces)
    gt_welded = np.stack([g[np.unique(welded.inverse, return_index=True)[1]] for g in gt])
    net_w = welded.average(anim.weights).astype(np.float32)
    num_k = net_w.shape[1]
    t3 = time.perf_counter()
    rigid_rot = np.repeat(track.rotations[:, None], num_k, axis=1)
    rigid_trans = np.repeat(track.translations[:, None], num_k, axis=1)
    identity_rot = np.broadcast_to(np.eye(3), rigid_rot.shape).copy()
    art_settings = articulate.ArticulationSettings(steps=args.steps)
    prepared = articulate.prepare(welded.verts, welded.faces, camera, obs, track, art_settings,
                                  normal_groups_Fx3=weld.normal_groups(seq.faces))
    for label, (srot, strans) in (("art_from_rigid", (rigid_rot, rigid_trans)),
                                  ("art_from_static", (identity_rot, np.zeros_like(rigid_trans)))):
      ta = time.perf_counter()
      art = articulate.articulate(welded.verts, welded.faces, camera, obs, track, srot, strans, net_w, art_settings,
                                  prepared=prepared)
      print(label, 'seconds', time.perf_counter() - ta, flush=True)
      row[label] = mean_l2(art.vertices, gt_welded)
      row[label + "_losses"] = art.losses
    row["seconds_articulate"] = (time.perf_counter() - t3) / 2
    if args.estimate_camera:
      est, iou = fit_camera.estimate_camera(rest, seq.faces, obs.masks[0], azimuth_band=predictor.views["azimuth_deg"],
                                            elevation_band=predictor.views["elevation_deg"])
      est = rigid.refine_camera(rest, seq.faces, est, obs.masks[0], obs.signed_distance[0])
      iou = fit_camera.silhouette_iou(rest, seq.faces, est, obs.masks[0])
      r_err = np.degrees(np.arccos(np.clip((np.trace(est.view_4x4[:3, :3] @ camera.view_4x4[:3, :3].T) - 1) / 2, -1, 1)))
      row["camera_iou"], row["camera_rot_err_deg"] = iou, float(r_err)
      track_e = rigid.track_rigid(rest, seq.faces, est, obs)
      row["rigid_tracked_est_camera"] = mean_l2(np.einsum("tij,vj->tvi", track_e.rotations, rest)
                                                + track_e.translations[:, None], gt)
    rows.append(row)
    print(json.dumps({k: v for k, v in row.items() if not k.endswith("losses")}), flush=True)
  keys = [k for k in rows[0] if k not in ("window", "frames") and not k.endswith("losses")]
  mean = {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}
  print("MEAN", json.dumps(mean))
  os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
  with open(args.out + ".json", "w") as f:
    json.dump({"command": " ".join(sys.argv), "rows": rows, "mean": mean}, f, indent=1)


if __name__ == "__main__":
  main()
