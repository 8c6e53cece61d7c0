"""How much of a window's motion its video cannot tell apart: the truth against the truth mirrored in depth.

  python experiments/depth_ambiguity.py [--synthetic 4] [--out experiments/results/depth_ambiguity]

Every vertex of the true animation is moved along its own line of sight so that its depth offset from the tracked
rigid pose (`fit.rigid`, the camera known) changes sign: it projects to the same pixel as before, frame by frame,
so the silhouette and the tracks see the same thing, while the 3D motion of the parts in depth is reversed (a
leg swinging towards the camera swings away from it). The fit's image terms (`fit.articulate.data_terms`: tracks,
inside, coverage, colour) are printed for the truth, the mirrored truth, the tracked rigid pose and the static
mesh, beside their mean vertex error (% of the bounding-box diagonal, as the demo reports). Where the mirrored
truth costs what the truth costs, no fit made of these terms can tell them apart, and the error of the mirrored
truth is what that choice can cost. Also printed: the mean absolute difference (RGB, 0-255) between each one's
render under the video's own lights and the frames, inside the union of the two silhouettes: what a
render-and-compare term with the light known would see (the truth's is 0 by construction).

Windows: the demo's Fox "Walk" (its textured render, its camera) and synthetic test objects (`fit_probe.py`'s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax import demo
from blarm_jax.data import synthetic
from blarm_jax.data.sequence import load_sequence
from blarm_jax.fit import articulate, observe, rigid, weld
from blarm_jax.io import atomic
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_probe import scene_of  # noqa: E402  (the same scenes as the probe)


def scaled_in_depth(truth_TxVx3: np.ndarray, pose_TxVx3: np.ndarray, view_4x4: np.ndarray, factor: float
                    ) -> np.ndarray:
  """Each vertex moved along its line of sight to depth z_pose + factor (z_truth - z_pose) (camera looks down -z):
  the same pixels, each vertex's depth offset from the pose scaled by `factor`."""
  rot, trans = view_4x4[:3, :3], view_4x4[:3, 3]
  eye_truth = truth_TxVx3 @ rot.T + trans
  eye_pose = pose_TxVx3 @ rot.T + trans
  depth_t, depth_p = eye_truth[..., 2], eye_pose[..., 2]
  moved = eye_truth * ((depth_p + factor * (depth_t - depth_p)) / depth_t)[..., None]
  return (moved - trans) @ rot


def mirrored_in_depth(truth_TxVx3: np.ndarray, pose_TxVx3: np.ndarray, view_4x4: np.ndarray) -> np.ndarray:
  """Each vertex moved along its line of sight to depth 2 z_pose - z_truth (camera looks down -z)."""
  return scaled_in_depth(truth_TxVx3, pose_TxVx3, view_4x4, -1.0)


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="experiments/results/depth_ambiguity")
  p.add_argument("--synthetic", type=int, default=4)
  p.add_argument("--size", type=int, default=256)
  p.add_argument("--shading-weight", type=float, default=0.0,
                 help="the articulation's shading term among the image terms (`ArticulationSettings.shading_weight`)")
  args = p.parse_args(argv)
  predictor = Runner.from_checkpoint(None)
  renderer = Renderer(args.size, args.size)
  fox = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=predictor.fps).window(0, demo.MAX_FRAMES)
  scenes = [("fox_walk", fox, demo.demo_view(demo.VIEW_SEED, predictor.views))]
  rng = np.random.default_rng(0)
  for k in range(args.synthetic):
    seq = synthetic.generate(2000000 + k, num_frames=16, fps=predictor.fps)
    scenes.append((f"synthetic_{2000000 + k}", seq, (float(rng.uniform(*predictor.views["azimuth_deg"])),
                                                     float(rng.uniform(*predictor.views["elevation_deg"])))))
  settings = articulate.ArticulationSettings(shading_weight=args.shading_weight)
  terms_of = jax.jit(articulate.data_terms)
  rows = []
  for name, seq, view in scenes:
    seq, camera, frames, masks = scene_of(seq, view, args.size, renderer)
    welded = weld.weld(seq.vertices[0], seq.faces)
    truth = np.stack([welded.average(np.asarray(v, np.float64)) for v in seq.vertices])
    rest = truth[0]
    diagonal = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))
    obs = observe.observe(frames, masks)
    track = rigid.track_rigid(welded.verts, welded.faces, camera, obs)
    pose = np.einsum("tij,vj->tvi", track.rotations, rest) + track.translations[:, None]
    data, hyper = articulate.prepare(welded.verts, welded.faces, camera, obs, track, settings,
                                     normal_groups_Fx3=weld.normal_groups(seq.faces))
    candidates = {"truth": truth, "truth mirrored in depth": mirrored_in_depth(truth, pose, camera.view_4x4),
                  "tracked rigid pose": pose, "static": np.broadcast_to(rest, truth.shape)}
    row = {"window": name}
    for label, verts in candidates.items():
      terms = terms_of(jnp.asarray(verts, jnp.float32), articulate.with_contours(data, verts, settings, camera),
                       hyper)
      terms = {k: round(float(v), 1) for k, v in terms.items()}
      drawn, coverage = renderer.render_sequence(welded.gather(np.asarray(verts, np.float32)), seq.faces,
                                                 camera.render_camera(), width=args.size,
                                                 vertex_colors=seq.vertex_colors, uv=seq.uv, texture=seq.texture)
      union = (np.asarray(coverage) > 0.5) | masks
      shading = np.abs(np.asarray(drawn, np.float32) - frames.astype(np.float32)).mean(axis=-1)[union].mean()
      row[label] = {"error_percent": round(100.0 * float(np.linalg.norm(verts - truth, axis=-1).mean()) / diagonal, 3),
                    "image_terms": round(sum(terms.values()), 1), "terms": terms,
                    "render_difference": round(float(shading), 3)}
    rows.append(row)
    print(name + ": " + "; ".join(f"{k} {v['error_percent']:.2f}% at image terms {v['image_terms']:.0f}, render "
                                  f"difference {v['render_difference']:.2f}"
                                  for k, v in row.items() if k != "window"), flush=True)
  os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": "python " + " ".join([os.path.relpath(__file__)] + (argv or sys.argv[1:])), "rows": rows}, indent=1))


if __name__ == "__main__":
  main()
