"""`python -m blarm_jax.demo` (`make demo`): the bundled Fox, rendered like a training video, animated back.

1. The example's "Walk" clip (`assets/examples/Fox.glb`, credits in `assets/examples/ATTRIBUTION.md`) is sampled
   at the model's frame rate (at most 32 frames) and rendered the way training videos are made
   (`data.prepare.make_example`): the window normalized by its first frame (unit box), an orbit camera at a seeded
   azimuth and elevation drawn from the band of the model's training renders (`model_io.training_views`), framed
   to hold every frame, `VIDEO_SIZE` pixels (the model sees it at its own `image_size`), white background, the
   model's own texture. The video goes to `OUT/input.mp4`, the clip's first frame (the static mesh to animate, in
   the file's coordinates) to `OUT/input_mesh.glb`.
2. `blarm_jax.infer` runs on them with the bundled checkpoint (or `--checkpoint`) and writes its outputs into OUT:
   the model's prediction, then the fit to the video (`blarm_jax.fit`, with the camera estimated from the video as
   for any user's clip; `--no-fit` skips it).
3. The result is compared with the clip itself: mean vertex L2 error over frames and vertices, in percent of the
   bounding-box diagonal of the first frame, for the model alone, the fitted animation and the static mesh (no
   motion at all), and the skinned export's top-k error. The numbers are printed and written to `OUT/demo.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any, Callable

import numpy as np

from blarm_jax import compile_cache, infer
from blarm_jax.data.sequence import load_sequence
from blarm_jax.errors import UserError, run_cli
from blarm_jax.io import atomic, export, video as video_io
from blarm_jax.model_io import DEFAULT_VIEWS
from blarm_jax.render import camera as cam
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner

EXAMPLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "examples", "Fox.glb")
CLIP = "Walk"
MAX_FRAMES = 32
VIEW_SEED = 0
FOV_DEG = 40.0
VIDEO_SIZE = 256


def demo_view(seed: int = VIEW_SEED, views: dict | None = None) -> tuple[float, float]:
  """The seeded (azimuth, elevation) of the demo camera, drawn as the training renders draw theirs: uniformly in
  the model's band (`model_io.training_views`; default: all azimuths, elevations -10..45 degrees)."""
  views = DEFAULT_VIEWS if views is None else views
  rng = np.random.default_rng(seed)
  return float(rng.uniform(*views["azimuth_deg"])), float(rng.uniform(*views["elevation_deg"]))


def render_input_video(seq, size: int, view: tuple[float, float]) -> tuple[np.ndarray, float]:
  """Frames `(T, size, size, 3) uint8` of the sequence, and the camera distance, as `data.prepare` renders."""
  normalized = seq.normalized()
  azimuth, elevation = view
  distance = cam.framing_distance(normalized.vertices.reshape(-1, 3), azimuth, elevation, FOV_DEG)
  camera = cam.orbit(azimuth, elevation, distance, target=(0.0, 0.0, 0.0), fov_deg=FOV_DEG)
  frames, _ = Renderer(size, size).render_sequence(normalized.vertices, normalized.faces, camera,
                                                   vertex_colors=normalized.vertex_colors, uv=normalized.uv,
                                                   texture=normalized.texture)
  return np.asarray(frames, np.uint8), distance


def mean_error_percent(pred_TxVx3: np.ndarray, gt_TxVx3: np.ndarray, diagonal: float) -> float:
  """Mean over frames and vertices of the L2 distance, in percent of `diagonal`."""
  dist = np.linalg.norm(np.asarray(pred_TxVx3, np.float64) - np.asarray(gt_TxVx3, np.float64), axis=-1)
  return float(100.0 * dist.mean() / diagonal)


def run_demo(out_dir: str = os.path.join("out", "demo"), *, checkpoint: str | None = None, clip: str = CLIP,
             max_frames: int = MAX_FRAMES, seed: int = VIEW_SEED, preview_size: int = 256,
             log: Callable[[str], None] = print, runner: Runner | None = None, fit: bool = True,
             video_size: int | None = None, view: tuple[float, float] | None = None,
             camera_path: str | None = None) -> dict[str, Any]:
  """Renders the example, runs the inference into `out_dir` (replacing it) and returns the summary it writes.

  `view`: the camera's (azimuth, elevation) in degrees instead of the one `seed` draws. `camera_path`: a camera
  file (docs/FITTING.md) for the fit instead of the camera it estimates."""
  t_start = time.perf_counter()
  if runner is None:
    runner = Runner.from_checkpoint(checkpoint)
  fps = runner.fps
  seq = load_sequence(EXAMPLE, clip=clip, fps=fps)
  seq = seq.window(0, max_frames)
  view = demo_view(seed, runner.views) if view is None else (float(view[0]), float(view[1]))
  frames, distance = render_input_video(seq, VIDEO_SIZE if video_size is None else video_size, view)
  out_dir = os.path.abspath(out_dir)
  os.makedirs(os.path.dirname(out_dir), exist_ok=True)
  with tempfile.TemporaryDirectory(prefix=".demo-inputs.", dir=os.path.dirname(out_dir)) as staging:
    video_path = os.path.join(staging, "input.mp4")
    mesh_path = os.path.join(staging, "input_mesh.glb")
    video_io.write_mp4(video_path, frames, fps)
    export.write_morph_glb(mesh_path, seq.vertices[:1], seq.faces, fps, vertex_colors=seq.vertex_colors,
                           uv=seq.uv, texture=seq.texture, name="fox")
    log(f"rendered {seq.num_frames} frames of '{clip}' at {fps:g} fps, {frames.shape[1]} px, azimuth {view[0]:.1f}, "
        f"elevation {view[1]:.1f} degrees")
    report = infer.run(mesh_path, video_path, out_dir, runner=runner, overwrite=True,
                       preview_size=preview_size, preview_view=view, fit=fit, camera_path=camera_path, log=log)
    for name in ("input.mp4", "input_mesh.glb"):
      with atomic.atomic_path(os.path.join(out_dir, name)) as tmp:
        shutil.copyfile(os.path.join(staging, name), tmp)

  with np.load(os.path.join(out_dir, "animation.npz")) as z:
    pred_TxVx3 = z["vertices"]
    model_TxVx3 = z["model_vertices"] if "model_vertices" in z.files else pred_TxVx3
  gt_TxVx3 = seq.vertices
  if pred_TxVx3.shape != gt_TxVx3.shape:
    raise UserError(f"the prediction has shape {pred_TxVx3.shape}, the example {gt_TxVx3.shape}", out_dir)
  first = gt_TxVx3[0].astype(np.float64)
  diagonal = float(np.linalg.norm(first.max(axis=0) - first.min(axis=0)))
  skinned = report["outputs"]["skinned_report"]
  summary = {
      "example": os.path.basename(EXAMPLE), "clip": clip, "num_frames": seq.num_frames, "fps": fps,
      "image_size": int(frames.shape[1]), "view": {"seed": seed, "azimuth_deg": view[0], "elevation_deg": view[1],
                                                   "distance": distance, "fov_deg": FOV_DEG},
      "checkpoint": os.path.abspath(checkpoint) if checkpoint else "bundled", "bbox_diagonal": diagonal,
      "model_error_percent": mean_error_percent(model_TxVx3, gt_TxVx3, diagonal),
      "fitted_error_percent": mean_error_percent(pred_TxVx3, gt_TxVx3, diagonal) if fit else None,
      "fit": report.get("fit") and {k: report["fit"][k] for k in ("choice", "camera_source", "camera_iou")},
      "static_error_percent": mean_error_percent(np.broadcast_to(gt_TxVx3[:1], gt_TxVx3.shape), gt_TxVx3, diagonal),
      "skinned_topk_error_percent": 100.0 * skinned["topk_max_error"] / diagonal,
      "skinned_max_error_bound_percent": 100.0 * skinned["max_error_bound"] / diagonal,
      "seconds": round(time.perf_counter() - t_start, 2),
  }
  atomic.write_text(os.path.join(out_dir, "demo.json"), json.dumps(summary, indent=1))
  log(f"wrote {out_dir}: input.mp4, input_mesh.glb, animated_skinned.glb, animated_morph.glb, mesh_00.glb.., "
      "animation.npz, preview.mp4, report.json, demo.json")
  log(f"mean vertex error vs the example's ground truth ({seq.num_frames} frames, % of the bounding-box diagonal): "
      f"model alone {summary['model_error_percent']:.2f}%, "
      + (f"fitted {summary['fitted_error_percent']:.2f}%, " if fit else "")
      + f"static mesh {summary['static_error_percent']:.2f}%")
  log(f"skinned export: top-{skinned['max_influences']} error {summary['skinned_topk_error_percent']:.3g}% of the "
      f"example's frame-0 diagonal (max, vs exact blending of its bones); bound vs the predicted vertices "
      f"{summary['skinned_max_error_bound_percent']:.3g}%")
  log(f"done in {summary['seconds']:.1f} s")
  return summary


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m blarm_jax.demo", description=__doc__.split("\n")[0])
  p.add_argument("--out", default=os.path.join("out", "demo"), help="output folder (replaced; default out/demo)")
  p.add_argument("--checkpoint", default=None, help="model bundle or training workdir (default: the bundled one)")
  p.add_argument("--clip", default=CLIP, help=f"animation of the example (Survey, Walk, Run; default {CLIP})")
  p.add_argument("--seed", type=int, default=VIEW_SEED, help="seed of the camera viewpoint")
  p.add_argument("--no-fit", action="store_true", help="the model's prediction alone, without the fit to the video")
  args = p.parse_args(argv)
  run_demo(args.out, checkpoint=args.checkpoint, clip=args.clip, seed=args.seed, fit=not args.no_fit,
           log=lambda line: print(line, file=sys.stdout, flush=True))
  return 0


if __name__ == "__main__":
  compile_cache.enable()
  run_cli(main)
