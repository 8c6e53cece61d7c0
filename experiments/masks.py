"""The object masks the fit finds where none are given: the colour model of the border alone, and refined by GrabCut.

  python experiments/masks.py [--sizes 256,512] [--frames 8] [--sure-px 0,1,2,3] [--seeds 0-3]
      [--backgrounds white,grey,room] [--out experiments/results/masks]

Part 1, the masks: the demo's input (the bundled Fox's "Walk", from the demo's view, rendered as the demo renders
it) composited over six backgrounds by the render's coverage: white (the demo's), mid grey, near black, a room (a
wall's gradient over a floor of planks, with blurred noise), blurred colour noise, and clutter (coloured
rectangles); each as rendered and as an mp4 stores it (`io.video.write_mp4`, as the demo writes its input, read
back as `python -m blarm_jax.infer` reads it). For each, `fit.observe.background_mask` with the refinement off
(`reach=0`: the colour model of the border, as before) and on (the default `fit.observe.GRABCUT_REACH`): the IoU
with the render's mask (coverage above one half: where the anti-aliased edge is half covered), mean and worst over
the frames, and seconds a frame; or the one-line refusal where the border is not plain. `--sure-px`: the refined
masks with each of these margins inside the colour model's outline that GrabCut must keep (`fit.observe.SURE_PX`).

Part 2, what the masks change downstream: the demo itself (`demo.run_demo`: the camera estimated from frame 0's
mask, the fit; the model alone never sees found masks) from the views its seeds draw, over each of `--backgrounds`
(its input composited as in part 1), with the refinement off and on, in one process with one model: the three errors
the demo prints (model alone, fitted, static mesh; % of the box diagonal), the camera's frame-0 IoU and the fitted
silhouette's mean IoU with the masks that run found (`--seeds ""`: part 1 alone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import cv2
import numpy as np

from blarm_jax import demo
from blarm_jax.data.sequence import load_sequence
from blarm_jax.errors import UserError
from blarm_jax.fit import observe
from blarm_jax.io import atomic, video as video_io
from blarm_jax.io.inputs import read_input_video
from blarm_jax.render import camera as cam
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner


def backgrounds(size: int, seed: int = 0) -> dict[str, np.ndarray]:
  """(size, size, 3) float backgrounds in [0, 255]."""
  rng = np.random.default_rng(seed)
  y, x = np.mgrid[0:size, 0:size].astype(np.float32)
  noise = cv2.GaussianBlur(rng.normal(0, 25, (size, size, 3)).astype(np.float32), (0, 0), 3)
  wall = np.stack([200 - 40 * y / size, 190 - 30 * y / size, 170 + 0 * y], -1)
  planks = ((x + 0.3 * y) // (size / 7)) % 2
  floor = np.stack([120 + 30 * planks, 85 + 20 * planks, 60 + 10 * planks], -1) + 8 * np.sin(x / 3)[..., None]
  clutter = np.full((size, size, 3), 150.0) + noise
  for _ in range(25):
    left, top = rng.integers(0, size, 2)
    width, height = rng.integers(size // 12, size // 3, 2)
    clutter[top:top + height, left:left + width] = rng.integers(0, 256, 3)
  out = {"white": np.full((size, size, 3), 255.0), "grey": np.full((size, size, 3), 128.0),
         "dark": np.full((size, size, 3), 30.0),
         "room": np.where((y >= 0.62 * size)[..., None], floor, wall) + noise,
         "noise": 128 + cv2.GaussianBlur(rng.normal(0, 60, (size, size, 3)).astype(np.float32), (0, 0), 1.5),
         "clutter": cv2.GaussianBlur(clutter.astype(np.float32), (0, 0), 1.0)}
  return {k: np.clip(v, 0, 255) for k, v in out.items()}


def composite(rgb_TxHxWx3: np.ndarray, coverage_TxHxW: np.ndarray, background_HxWx3: np.ndarray) -> np.ndarray:
  """A render over white put over `background` by its coverage (the object's colour is what lies above the white
  it covers): uint8 frames."""
  alpha = np.asarray(coverage_TxHxW, np.float32)[..., None]
  frames = np.asarray(rgb_TxHxWx3, np.float32) - (1 - alpha) * 255.0 + (1 - alpha) * background_HxWx3
  return np.clip(frames, 0, 255).astype(np.uint8)


def render_with_coverage(seq, size: int, view: tuple[float, float]):
  """`demo.render_input_video`'s render, with its coverage: `(frames over white, coverage, camera distance)`."""
  normalized = seq.normalized()
  distance = cam.framing_distance(normalized.vertices.reshape(-1, 3), *view, demo.FOV_DEG)
  camera = cam.orbit(*view, distance, target=(0.0, 0.0, 0.0), fov_deg=demo.FOV_DEG)
  rgb, coverage = Renderer(size, size).render_sequence(normalized.vertices, normalized.faces, camera,
                                                       vertex_colors=normalized.vertex_colors, uv=normalized.uv,
                                                       texture=normalized.texture)
  return np.asarray(rgb, np.float32), np.asarray(coverage, np.float32), distance


def rendered(runner: Runner, size: int, frames: int | None):
  """The demo's input at `size` px from the demo's view: its frames over white and the render's coverage."""
  seq = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps)
  seq = seq.window(0, min(seq.num_frames, frames or demo.MAX_FRAMES))
  rgb, coverage, _ = render_with_coverage(seq, size, demo.demo_view(demo.VIEW_SEED, runner.views))
  return rgb, coverage


def iou(a: np.ndarray, b: np.ndarray) -> float:
  return float((a & b).sum() / max((a | b).sum(), 1))


def mask_rows(runner: Runner, size: int, frames: int, sure_px: list[int]) -> dict:
  rgb, coverage = rendered(runner, size, frames)
  truth = coverage > 0.5
  rows = {}
  for name, background in backgrounds(size).items():
    composite_frames = composite(rgb, coverage, background)
    with tempfile.TemporaryDirectory(prefix="masks.") as tmp:
      path = video_io.write_mp4(os.path.join(tmp, "input.mp4"), composite_frames, runner.fps)
      stored = read_input_video(path, out_fps=runner.fps, max_side=size).frames
    row = {}
    for kind, frames in (("rendered", composite_frames), ("mp4", stored)):
      settings = [("colour model", 0.0, observe.SURE_PX)] + [
          ("refined" if px == observe.SURE_PX else f"refined, sure_px {px}", None, px) for px in sure_px]
      for label, reach, px in settings:
        default, observe.SURE_PX = observe.SURE_PX, px
        clock = time.perf_counter()
        try:
          masks = [observe.background_mask(f, t, reach=reach) for t, f in enumerate(frames)]
        except UserError as err:
          row[f"{kind}, {label}"] = {"refused": str(err)}
          continue
        finally:
          observe.SURE_PX = default
        scores = [iou(m, t) for m, t in zip(masks, truth)]
        row[f"{kind}, {label}"] = {"iou_mean": float(np.mean(scores)), "iou_worst": float(np.min(scores)),
                                   "seconds_per_frame": (time.perf_counter() - clock) / len(frames)}
    rows[name] = row
    print(row_line(f"{size} px, {name}", row), flush=True)
  return rows


def row_line(prefix: str, row: dict, seconds: bool = True) -> str:
  """One printed line of a row of mask scores: each one's IoU, mean and worst, and seconds a frame, or refusal."""
  return f"{prefix}: " + "; ".join(
      f"{label} " + (v["refused"] if "refused" in v else f"IoU {v['iou_mean']:.4f} (worst {v['iou_worst']:.4f})"
                     + (f", {v['seconds_per_frame']:.3f} s a frame" if seconds else ""))
      for label, v in row.items())


def over(background_name: str):
  """`demo.render_input_video` with its frames composited over one of `backgrounds` by the render's coverage."""
  def render_input_video(seq, size, view):
    rgb, coverage, distance = render_with_coverage(seq, size, view)
    return composite(rgb, coverage, backgrounds(size)[background_name]), distance
  return render_input_video


def demo_rows(runner: Runner, seeds: list[int], background_name: str) -> dict:
  rows = {}
  render_input_video = demo.render_input_video
  with tempfile.TemporaryDirectory(prefix="masks.") as tmp:
    for seed in seeds:
      for label, reach in (("colour model", 0.0), ("refined", observe.GRABCUT_REACH)):
        default = observe.GRABCUT_REACH
        observe.GRABCUT_REACH = reach
        if background_name != "white":
          demo.render_input_video = over(background_name)
        try:
          out = os.path.join(tmp, f"demo_{seed}_{reach}")
          summary = demo.run_demo(out, seed=seed, runner=runner, log=lambda _: None)
        finally:
          observe.GRABCUT_REACH = default
          demo.render_input_video = render_input_video
        with np.load(os.path.join(out, "animation.npz")) as z:
          fit_iou = float(z["fit_iou"].mean())
        row = {k: summary[k] for k in ("model_error_percent", "fitted_error_percent", "static_error_percent")}
        row.update(choice=summary["fit"]["choice"], camera_iou=summary["fit"]["camera_iou"], fit_iou=fit_iou)
        rows.setdefault(f"seed {seed}", {})[label] = row
        print(f"{background_name}, seed {seed}, {label}: model {row['model_error_percent']:.2f}%, fitted "
              f"{row['fitted_error_percent']:.2f}%, static {row['static_error_percent']:.2f}%, camera IoU "
              f"{row['camera_iou']:.3f}, fitted IoU {fit_iou:.3f} ('{row['choice']}')", flush=True)
  return rows


def seed_list(text: str) -> list[int]:
  if not text:
    return []
  if "-" in text:
    first, last = (int(v) for v in text.split("-"))
    return list(range(first, last + 1))
  return [int(v) for v in text.split(",")]


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--sizes", default="256,512")
  p.add_argument("--frames", type=int, default=8)
  p.add_argument("--seeds", default="0-3")
  p.add_argument("--backgrounds", default="white,grey,room", help="part 2's backgrounds (of part 1's)")
  p.add_argument("--sure-px", default="", help="part 1's refined masks with each of these `fit.observe.SURE_PX` "
                 "(default: its own)")
  p.add_argument("--out", default="experiments/results/masks")
  args = p.parse_args(argv)
  sure_px = [int(v) for v in args.sure_px.split(",")] if args.sure_px else [observe.SURE_PX]
  runner = Runner.from_checkpoint(None)
  result = {"command": "python experiments/masks.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "grabcut_reach": observe.GRABCUT_REACH, "grabcut_iterations": observe.GRABCUT_ITERATIONS,
            "sure_px": observe.SURE_PX,
            "masks": {f"{size} px": mask_rows(runner, size, args.frames, sure_px) for size in
                      (int(s) for s in args.sizes.split(",") if s)}}
  seeds = seed_list(args.seeds)
  for background_name in (b for b in args.backgrounds.split(",") if seeds and b):
    rows = demo_rows(runner, seeds, background_name)
    result.setdefault("demo", {})[background_name] = rows
    mean = {label: {k: float(np.mean([r[label][k] for r in rows.values()]))
                    for k in ("model_error_percent", "fitted_error_percent", "static_error_percent", "camera_iou",
                              "fit_iou")}
            for label in ("colour model", "refined")}
    result.setdefault("demo_mean", {})[background_name] = mean
    print(f"{background_name}, mean over views:", json.dumps(mean), flush=True)
  atomic.write_text(args.out + ".json", json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
