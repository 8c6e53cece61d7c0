"""The demo from other viewpoints: how the fit's error depends on how much of the motion the camera sees.

  python experiments/demo_views.py [--seeds 0-7 | --views "AZ,EL;AZ,EL"] [--known-camera] [--kmeans-weights]
      [--search-set FIELD=VALUE ...] [--fit-set FIELD=VALUE ...] [--fit-sequential] [--candidates]
      [--image-terms [--sequential [--pin-depth]]]
      [--clip Walk] [--out experiments/results/demo_views]

`make demo` renders the Fox's walk from the view its seed draws (seed 0: azimuth 12, elevation 8 degrees, nearly
head-on, so the legs swing mostly along the line of sight). This runs the same demo (`demo.run_demo`: the
textured render at 256 px, the estimated camera, the fit) for each seed, in one process with one model, and
prints per view the demo's three errors (model alone, fitted, static mesh; mean vertex L2 in % of the frame-0
bounding-box diagonal) beside where the true motion lies in that view: its mean absolute offset from frame 0 per
axis of the true camera's frame, across the line of sight (x, y) and along it (depth), and the same split of the
fitted animation's error; and in the image: the mean distance in pixels between each vertex's projection through
the true camera in frame t and in frame 0 (the motion the video shows, visible or not), and between the fitted
and the true projections in each frame, beside the image chamfer (`image_chamfer`: the same projections compared
as unlabelled point sets). Where the chamfer is small and the error large, the fit looks like the frames but has
put vertices in each other's places: `swapped_legs` lists the frames where a pair of the Fox's legs is drawn the
wrong way round, for the fit and for the static mesh, beside the legs' mean error in pixels.

The views are drawn as the demo draws them (`demo.demo_view`), or given (`--views`). `--known-camera` gives the fit
the true camera (a camera file) instead of the one it estimates, which searches only the model's band of views;
`--kmeans-weights` starts the fit from k-means parts of the same count (`eval.fit_methods.kmeans_weights`, as
`static+fit` does; the model alone is unchanged); `--search-set` changes a field of the turns' settings
(`fit.pose_search.SearchSettings`), `--fit-set` one of the stage's (`fit.stage.FitSettings`, a number or a word, e.g.
`--fit-set second_start=static`); `--fit-sequential` fits with the stage's frame-by-frame articulation among the
choice's candidates (`fit.stage.FitSettings.sequential`, off by default); `--candidates` records every candidate of
the stage's choice (`fit.stage.CHOICES`): its error (as the demo's, over the input vertices) and its image terms, the
sum the choice minimizes. `--image-terms` adds, with the true camera and
on the welded mesh (errors over its vertices), the sum of the fit's image terms (`fit.articulate.data_terms`:
tracks, inside, coverage, colour, shading) of the truth, the fitted animation, the static mesh, the articulation
oracle (each component's motion fitted to the true vertices by least squares, `geometry.refit_bone_transforms`)
with the network's weights and with the fitted ones, and the articulation (`fit.articulate`) with each weight set
started from its oracle and from no motion: where the articulation from the oracle ends nearer the truth and with
lower image terms than from no motion, the objective prefers the answer and the start is what is missing.
`--sequential` adds the articulation with the fitted weights grown a frame at a time
(`fit_windows.sequential_articulation`), as it ends and with each frame's depth set to the tracked rigid pose's: a
start that follows the parts.
`--pin-depth` moves each round's start to the tracked pose's mean depth first.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile

import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from blarm_jax import demo, infer
from blarm_jax.data.sequence import load_sequence
from blarm_jax.eval import fit_methods
from blarm_jax.fit import articulate, observe, pose_search, rigid, weld
from blarm_jax.fit.camera import FitCamera
from blarm_jax.fit.stage import FitSettings
from blarm_jax.geometry import blend_world, refit_bone_transforms
from blarm_jax.io import atomic
from blarm_jax.ops.fitting import pixels_of
from blarm_jax.render import camera as cam
from blarm_jax.runner import Runner

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import replaced, sequential_articulation, split, write_results  # noqa: E402


def seeds_of(text: str) -> list[int]:
  out = []
  for part in text.split(","):
    lo, _, hi = part.partition("-")
    out.extend(range(int(lo), int(hi or lo) + 1))
  return out


def true_view_4x4(view: dict) -> np.ndarray:
  """The demo's camera (its summary's `view`) as a world-to-eye matrix in the render's normalized frame."""
  return np.asarray(cam.orbit(view["azimuth_deg"], view["elevation_deg"], view["distance"], target=(0.0, 0.0, 0.0),
                              fov_deg=view["fov_deg"]).view_4x4, np.float64)


def image_chamfer(a_TxVx2: np.ndarray, b_TxVx2: np.ndarray) -> float:
  """Mean over frames of the two-sided mean distance from each projected vertex of one set to the nearest of the
  other's: how far apart the two look in the image, whichever vertex lands where."""
  out = []
  for a, b in zip(a_TxVx2, b_TxVx2):
    out.append(0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()))
  return float(np.mean(out))


def fit_scene(seq, frames_TxHxWx3: np.ndarray, view: dict) -> dict:
  """What the fit's terms need for the video, with the true camera, on the welded mesh in its unit box."""
  center, scale = seq.normalization()
  welded = weld.weld((seq.vertices[0].astype(np.float64) - center) * scale, seq.faces)
  size = frames_TxHxWx3.shape[1]
  camera = FitCamera(true_view_4x4(view), view["fov_deg"], size, size)
  obs = observe.observe(frames_TxHxWx3, None)
  track = rigid.track_rigid(welded.verts, welded.faces, camera, obs)
  settings = articulate.ArticulationSettings()
  groups = weld.normal_groups(seq.faces)
  prepared = articulate.prepare(welded.verts.astype(np.float32), welded.faces, camera, obs, track, settings,
                                normal_groups_Fx3=groups)
  return {"center": center, "scale": scale, "welded": welded, "camera": camera, "obs": obs, "track": track,
          "settings": settings, "prepared": prepared, "normal_groups": groups}


def to_box(scene: dict, verts_TxVx3: np.ndarray) -> np.ndarray:
  """An animation in the mesh's coordinates as the fit sees it: welded, in the unit box."""
  return np.stack([scene["welded"].average((frame - scene["center"]) * scene["scale"])
                   for frame in np.asarray(verts_TxVx3, np.float64)])


def image_terms(scene: dict, box_TxWx3: np.ndarray) -> float:
  """The sum of the fit's image terms (`fit.articulate.data_terms`, default settings) of a welded animation."""
  data, hyper = scene["prepared"]
  terms = articulate.data_terms(jnp.asarray(articulate.padded_vertices(box_TxWx3, data)),
                                articulate.with_contours(data, box_TxWx3, scene["settings"], scene["camera"]), hyper)
  return float(sum(float(v) for v in terms.values()))


def articulated_from(scene: dict, weights_VxK: np.ndarray, truth_TxWx3: np.ndarray) -> dict:
  """The articulation (`fit.articulate`, default settings) with these weights (input vertices) from two starts:
  the articulation oracle (each component's motion fitted to the true vertices) and no motion."""
  welded = scene["welded"]
  weights = welded.average(np.asarray(weights_VxK, np.float64))
  weights /= weights.sum(axis=1, keepdims=True)
  rest = welded.verts.astype(np.float64)
  rot, trans = refit_bone_transforms(rest, weights, truth_TxWx3)
  num_t, num_k = rot.shape[:2]
  out = {}
  for name, (start_rot, start_trans) in (("from the oracle", (rot, trans)), (
      "from no motion", (np.broadcast_to(np.eye(3), (num_t, num_k, 3, 3)).copy(), np.zeros((num_t, num_k, 3))))):
    fit = articulate.articulate(rest.astype(np.float32), welded.faces, scene["camera"], scene["obs"],
                                scene["track"], start_rot, start_trans, weights.astype(np.float32),
                                scene["settings"], prepared=scene["prepared"])
    out[name] = fit.vertices
  return out


def leg_vertices(rest_Vx3: np.ndarray) -> np.ndarray:
  """(V,) bool: the Fox's legs, the vertices in the lowest 30% of the rest pose."""
  lo, hi = rest_Vx3.min(axis=0), rest_Vx3.max(axis=0)
  return rest_Vx3[:, 1] < lo[1] + 0.3 * (hi[1] - lo[1])


def swapped_legs(fitted_TxVx2: np.ndarray, truth_TxVx2: np.ndarray, rest_Vx3: np.ndarray) -> dict:
  """The frames in which an animation draws each of the Fox's leg pairs the wrong way round: the legs
  (`leg_vertices`) split by the box's mid-planes into left and right (x) and front and hind (z), and a pair is
  swapped where each leg's projections lie nearer to the other leg's true ones than to its own (mean
  nearest-point distance). In a walk the legs of a pair trade places every half cycle, so the static mesh is
  swapped there too."""
  lo, hi = rest_Vx3.min(axis=0), rest_Vx3.max(axis=0)
  mid = (lo + hi) / 2.0
  legs = leg_vertices(rest_Vx3)
  left = rest_Vx3[:, 0] > mid[0]
  out = {}
  for end, at_end in (("front", rest_Vx3[:, 2] > mid[2]), ("hind", rest_Vx3[:, 2] <= mid[2])):
    a, b = legs & at_end & left, legs & at_end & ~left
    frames = []
    for t, (fit, true) in enumerate(zip(fitted_TxVx2, truth_TxVx2)):
      def nearer_other(one, other):
        return cKDTree(true[other]).query(fit[one])[0].mean() < cKDTree(true[one]).query(fit[one])[0].mean()
      if nearer_other(a, b) and nearer_other(b, a):
        frames.append(t)
    out[end] = frames
  return out


def true_camera(seq, view: tuple[float, float]) -> dict:
  """The demo's camera for `view` as a camera file (docs/FITTING.md) for the mesh's own coordinates."""
  distance = cam.framing_distance(seq.normalized().vertices.reshape(-1, 3), view[0], view[1], demo.FOV_DEG)
  normalized = FitCamera(true_view_4x4({"azimuth_deg": view[0], "elevation_deg": view[1], "distance": distance,
                                        "fov_deg": demo.FOV_DEG}), demo.FOV_DEG, demo.VIDEO_SIZE, demo.VIDEO_SIZE)
  return {"fov_y_deg": demo.FOV_DEG, "width": demo.VIDEO_SIZE, "height": demo.VIDEO_SIZE,
          "world_to_camera": normalized.to_mesh_coordinates(*seq.normalization()).view_4x4.tolist()}


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--seeds", default="0-7")
  p.add_argument("--views", default=None, metavar="AZ,EL;AZ,EL",
                 help="(azimuth, elevation) pairs in degrees instead of the seeds' views")
  p.add_argument("--known-camera", action="store_true", help="the fit is given the true camera (a camera file)")
  p.add_argument("--kmeans-weights", action="store_true",
                 help="the fit starts from k-means parts (as static+fit does) instead of the network's weights")
  p.add_argument("--search-set", action="append", default=[], metavar="FIELD=VALUE",
                 help="a field of the turns' settings (fit.pose_search.SearchSettings), e.g. margin=0.004")
  p.add_argument("--fit-set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--image-terms", action="store_true",
                 help="also the image terms of the truth, the fit, the oracles and articulations from them")
  p.add_argument("--sequential", action="store_true",
                 help="with --image-terms: also the sequential articulation with the fitted weights (slow)")
  p.add_argument("--pin-depth", action="store_true",
                 help="with --sequential: each round's start moved to the tracked pose's mean depth")
  p.add_argument("--fit-sequential", action="store_true",
                 help="the stage's frame-by-frame articulation among the choice's candidates")
  p.add_argument("--candidates", action="store_true",
                 help="every candidate of the stage's choice: its error and image terms")
  p.add_argument("--clip", default=demo.CLIP)
  p.add_argument("--out", default="experiments/results/demo_views")
  args = p.parse_args(argv)
  if args.sequential and not args.image_terms:
    p.error("--sequential needs --image-terms")
  if args.pin_depth and not args.sequential:
    p.error("--pin-depth needs --sequential")
  if args.kmeans_weights:
    fit_animation = infer.fit_animation

    def with_kmeans(verts, faces, frames, masks, rotations, translations, weights, **kwargs):
      parts = fit_methods.kmeans_weights(np.asarray(verts, np.float32), faces, weights.shape[1])
      return fit_animation(verts, faces, frames, masks, rotations, translations, parts.astype(np.float32), **kwargs)
    infer.fit_animation = with_kmeans
  fields = {}  # the settings `infer.run` fits with
  if args.search_set:
    fields["search"] = replaced(pose_search.SearchSettings(), args.search_set)
  if args.fit_sequential:
    fields["sequential"] = articulate.SequentialSettings()
  given = replaced(FitSettings(), args.fit_set)
  fields.update({item.split("=", 1)[0]: getattr(given, item.split("=", 1)[0]) for item in args.fit_set})
  if fields:
    infer.FitSettings = functools.partial(FitSettings, **fields)
  fits = []  # with --candidates: the stage's result of each run, with its candidates
  if args.candidates:
    fit_plain = infer.fit_animation

    def keeping_candidates(*a, **kwargs):
      fits.append(fit_plain(*a, keep_candidates=True, **kwargs))
      return fits[-1]
    infer.fit_animation = keeping_candidates
  runner = Runner.from_checkpoint(None)
  seq = load_sequence(demo.EXAMPLE, clip=args.clip, fps=runner.fps).window(0, demo.MAX_FRAMES)
  truth = seq.vertices.astype(np.float64)
  rows = {}
  with tempfile.TemporaryDirectory(prefix="demo_views.") as tmp:
    views = ([(f"view {pair}", 0, tuple(float(x) for x in pair.split(","))) for pair in args.views.split(";")]
             if args.views else [(f"seed {seed}", seed, None) for seed in seeds_of(args.seeds)])
    for name, seed, given in views:
      out = os.path.join(tmp, f"run{len(rows)}")
      camera_path = None
      if args.known_camera:
        camera_path = os.path.join(tmp, f"camera{len(rows)}.json")
        atomic.write_text(camera_path, json.dumps(true_camera(seq, given or demo.demo_view(seed, runner.views))))
      summary = demo.run_demo(out, seed=seed, clip=args.clip, runner=runner, log=lambda _: None, view=given,
                              camera_path=camera_path)
      view = summary["view"]
      # The true camera in the render's normalized frame: its rotation is the same in the file's (normalizing only
      # moves and scales the mesh).
      camera = FitCamera(true_view_4x4(view), view["fov_deg"], summary["image_size"], summary["image_size"])
      eye = camera.view_4x4[:3, :3]
      with np.load(os.path.join(out, "animation.npz")) as z:
        fitted = z["vertices"].astype(np.float64)
        weights_of = {key: z[key].astype(np.float64) for key in ("model_weights", "weights")}
      diag = summary["bbox_diagonal"]
      legs = leg_vertices(truth[0])
      center, scale = seq.normalization()
      static = np.repeat(truth[:1], len(truth), axis=0)
      # Each vertex in the video's pixels, through the true camera.
      px_truth, px_fitted, px_static = (
          np.asarray(pixels_of(jnp.asarray(camera.view_4x4), jnp.asarray(camera.intrinsics),
                               jnp.asarray((verts - center) * scale)), np.float64)
          for verts in (truth, fitted, static))

      def percent(offsets: dict) -> dict:
        return {k: 100.0 * offsets[k] / diag for k in ("across", "depth")}
      row = {"azimuth_deg": view["azimuth_deg"], "elevation_deg": view["elevation_deg"],
             "model": summary["model_error_percent"], "fitted": summary["fitted_error_percent"],
             "static": summary["static_error_percent"], "choice": summary["fit"]["choice"],
             "camera_iou": summary["fit"]["camera_iou"],
             "motion": percent(split(truth, static, eye)),
             "fitted_error": percent(split(fitted, truth, eye)),
             "motion_px": float(np.linalg.norm(px_truth - px_static, axis=-1).mean()),
             "fitted_error_px": float(np.linalg.norm(px_fitted - px_truth, axis=-1).mean()),
             "fitted_chamfer_px": image_chamfer(px_fitted, px_truth),
             "static_chamfer_px": image_chamfer(px_static, px_truth),
             "swapped_leg_frames": swapped_legs(px_fitted, px_truth, truth[0]),
             "static_swapped_leg_frames": swapped_legs(px_static, px_truth, truth[0]),
             "legs_px": {"fitted": float(np.linalg.norm(px_fitted - px_truth, axis=-1)[:, legs].mean()),
                         "static": float(np.linalg.norm(px_static - px_truth, axis=-1)[:, legs].mean())}}
      if args.candidates:
        result = fits[-1]
        row["candidates"] = {
            cand: {"error": float(100.0 * np.linalg.norm(result.candidate_vertices(cand) - truth, axis=-1).mean()
                                  / diag),
                   "image_terms": float(result.costs[cand]["total"])} for cand in result.costs}
        print(f"{name}: " + ", ".join(f"{cand} {c['error']:.2f}% ({c['image_terms']:.4g})"
                                      for cand, c in row["candidates"].items()), flush=True)
      if args.image_terms:
        frames, _ = demo.render_input_video(seq, summary["image_size"], (view["azimuth_deg"], view["elevation_deg"]))
        scene = fit_scene(seq, frames, view)
        box_truth = to_box(scene, truth)
        box_diag = float(np.linalg.norm(np.ptp(box_truth[0], axis=0)))
        animations = {"truth": box_truth, "fitted": to_box(scene, fitted), "static": to_box(scene, static)}
        for key, label in (("model_weights", "the network's weights"), ("weights", "the fitted weights")):
          weights = weights_of[key] / weights_of[key].sum(axis=1, keepdims=True)
          rot, trans = refit_bone_transforms(truth[0], weights, truth)
          animations[f"articulation oracle, {label}"] = to_box(scene, blend_world(rot, trans, weights, truth[0]))
          for start, verts in articulated_from(scene, weights_of[key], box_truth).items():
            animations[f"articulation {start}, {label}"] = verts
          if args.sequential and key == "weights":
            for variant, verts in sequential_articulation(scene, scene["welded"].average(weights_of[key]),
                                                          pin_depth=args.pin_depth).items():
              animations[f"sequential articulation, {label}, {variant}"] = verts
        row["image_terms"] = {k: image_terms(scene, v) for k, v in animations.items()}
        row["welded_error"] = {k: float(100.0 * np.linalg.norm(v - box_truth, axis=-1).mean() / box_diag)
                               for k, v in animations.items()}
        for k in animations:
          print(f"{name}: {k}: {row['welded_error'][k]:.2f}% (welded), image terms {row['image_terms'][k]:.4g}",
                flush=True)
      rows[name] = row
      print(f"{name}: azimuth {row['azimuth_deg']:.1f}, elevation {row['elevation_deg']:.1f}; model "
            f"{row['model']:.2f}%, fitted {row['fitted']:.2f}% ({row['choice']}), static {row['static']:.2f}%; "
            f"motion across {row['motion']['across']:.2f}%, depth {row['motion']['depth']:.2f}%; fitted error "
            f"across {row['fitted_error']['across']:.2f}%, depth {row['fitted_error']['depth']:.2f}%; in the image, "
            f"motion {row['motion_px']:.2f} px, fitted error {row['fitted_error_px']:.2f} px; image chamfer fitted "
            f"{row['fitted_chamfer_px']:.2f} px, static {row['static_chamfer_px']:.2f} px; legs: error fitted "
            f"{row['legs_px']['fitted']:.2f} px, static {row['legs_px']['static']:.2f} px, swapped in frames "
            + ", ".join(f"{end} {frames}" for end, frames in row["swapped_leg_frames"].items()) + " (static: "
            + ", ".join(f"{end} {frames}" for end, frames in row["static_swapped_leg_frames"].items()) + ")",
            flush=True)
  picked = list(rows.values())
  summary = {k: float(np.mean([r[k] for r in picked]))
             for k in ("model", "fitted", "static", "motion_px", "fitted_error_px", "fitted_chamfer_px",
                       "static_chamfer_px")}
  summary["views_below_half_static"] = sum(r["fitted"] < 0.5 * r["static"] for r in picked)
  summary["views"] = len(picked)
  print("mean over views: " + ", ".join(f"{k} {summary[k]:.2f}%" for k in ("model", "fitted", "static"))
        + f"; in the image, motion {summary['motion_px']:.2f} px, fitted error {summary['fitted_error_px']:.2f} px"
        + f", chamfer fitted {summary['fitted_chamfer_px']:.2f} px, static {summary['static_chamfer_px']:.2f} px"
        + f"; fitted below half the static mesh's on {summary['views_below_half_static']} of {len(picked)} views")
  write_results(args.out, "experiments/demo_views.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  sys.exit(main())
