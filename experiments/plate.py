"""The object found against a clean plate (`--background`): an image of the scene without it, from the still camera.

  python experiments/plate.py [--sizes 256,512] [--frames 8] [--gains 0.85,1,1.15] [--shadows 0.4,0.6]
      [--camera-noise 4,8] [--shake 2:0.5,6:1.5,12:3] [--seeds 0-3] [--backgrounds white,room,clutter]
      [--out experiments/results/plate]

Part 1, the masks: the demo's input (the bundled Fox's "Walk" from the demo's view, rendered as the demo renders
it) over the six backgrounds of `experiments/masks.py` (white, mid grey, near black, a room, blurred colour noise,
clutter), its exposure changed by each of `--gains` (the background's colours times the gain, as a camera's
automatic exposure moves it; the plate keeps gain 1), stored as an mp4 and read back as the command reads it. The
plate is the background alone through an mp4 of its own (8 frames, the last one kept), as a frame of the video
without the object would be. For each: `fit.observe.plate_mask` (the plate brought to the frame's exposure by
`fit.observe.exposure_gain`, refined by GrabCut as the colour model's masks are), the same without the gain and
without the refinement, and `fit.observe.background_mask` (no plate); the IoU with the render's mask (coverage
above one half), mean and worst over the frames, or the one-line refusal.

Shadows (`--shadows`, at 256 px, gain 1): the fox's silhouette in each frame cast onto the background below its
lowest point (sheared aside, flattened, blurred), darkening it by each of these fractions, as a light in front of
and above it would; the plate has no shadow. Beside the plate's masks, two shadow tests as background subtractors
make them (a pixel darker than the plate by a ratio of 0.3-0.9 with nearly its colour, the angle between the two
RGB vectors under 2.6 degrees, is the plate in shadow), measured and not kept: the shadow's pixels taken out of
the object, and left to GrabCut (probably background, the rest of the object probably the object).

A camera's noise (`--camera-noise`, at 256 px, gain 1): independent Gaussian noise of each of these deviations (RGB
units) on every frame of the video and of a 24-frame clip of the empty scene, each stored as an mp4; the plate as
one frame of the clip (its last) and as the command reads the clip (`io.inputs.read_background`: the median of its
frames).

A hand-held camera (`--shake`, at 256 px, gain 1): every frame of the video (the object with it) moved by a random
rotation about the frame's centre and translation, up to each PIXELS:DEGREES (the truth's mask moved alike), the
plate still; the plate's masks aligned to each frame (`fit.observe.aligned_plate`, the default) and not.

Part 2, downstream: the demo's input from the views of `--seeds`, over each of `--backgrounds`, through the whole
command (`infer.run`, the camera estimated, one process, one model) with `--background` the plate and, over white,
without it as `make demo` runs (the colour model of the border). Printed and saved: the demo's three errors (model
alone, fitted, static mesh; mean vertex L2 in % of the frame-0 box diagonal), the camera's frame-0 IoU and the
fitted silhouette's mean IoU. Beside them, the model alone given the frame's centered square as it is (its
background kept: what it would see if the plate's masks did not crop and whiten its input).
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

from blarm_jax import demo, infer
from blarm_jax.data.sequence import load_sequence
from blarm_jax.errors import UserError
from blarm_jax.fit import observe
from blarm_jax.io import atomic, export, video as video_io
from blarm_jax.io.inputs import model_frames, read_background, read_input_video
from blarm_jax.runner import Runner

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import masks as masks_experiment  # noqa: E402  (the backgrounds, the composite, the render with its coverage)


def stored(frames: np.ndarray, fps: float, size: int, tmp: str, name: str) -> np.ndarray:
  """`frames` through an mp4, read back as the command reads them."""
  path = video_io.write_mp4(os.path.join(tmp, name + ".mp4"), frames, fps)
  return read_input_video(path, out_fps=fps, max_side=size).frames


def plate_of(background: np.ndarray, fps: float, size: int, tmp: str) -> np.ndarray:
  """The background alone through an mp4 of 8 frames: its last frame."""
  still = np.repeat(np.clip(background, 0, 255).astype(np.uint8)[None], 8, axis=0)
  return stored(still, fps, size, tmp, "plate")[-1]


def scored(find, frames: np.ndarray, truth: np.ndarray) -> dict:
  clock = time.perf_counter()
  try:
    found = [find(t, f) for t, f in enumerate(frames)]
  except UserError as err:
    return {"refused": str(err)}
  scores = [masks_experiment.iou(m, t) for m, t in zip(found, truth)]
  return {"iou_mean": float(np.mean(scores)), "iou_worst": float(np.min(scores)),
          "seconds_per_frame": (time.perf_counter() - clock) / len(frames)}


def cast_shadow(coverage_TxHxW: np.ndarray, strength: float) -> np.ndarray:
  """Each frame's silhouette mirrored below its lowest row, flattened to 35%, sheared by 0.8 and blurred by 2
  pixels: the darkening of the background, `(T, H, W)` in [0, strength]."""
  out = []
  for cover in np.asarray(coverage_TxHxW, np.float32):
    height, width = cover.shape
    bottom = float(np.nonzero(cover.max(axis=1) > 0.5)[0].max())
    # (x, y) -> (x - 0.8 (y - bottom), bottom - 0.35 (y - bottom))
    affine = np.float32([[1, -0.8, 0.8 * bottom], [0, -0.35, 1.35 * bottom]])
    out.append(cv2.GaussianBlur(cv2.warpAffine(cover, affine, (width, height)), (0, 0), 2.0) * strength)
  return np.stack(out)


def shadow_of(frame: np.ndarray, plate: np.ndarray) -> np.ndarray:
  """The pixels that look like the plate in shadow: darker by a ratio of 0.3-0.9, nearly its colour."""
  f = frame.astype(np.float32)
  p = np.asarray(plate, np.float32) * observe.exposure_gain(frame, plate)
  norm_f, norm_p = np.linalg.norm(f, axis=-1), np.linalg.norm(p, axis=-1) + 1e-6
  ratio, cos = norm_f / norm_p, (f * p).sum(-1) / (norm_f * norm_p + 1e-6)
  return (ratio >= 0.3) & (ratio <= 0.9) & (cos >= 0.999)


def shadow_tested_mask(frame: np.ndarray, plate: np.ndarray, index: int, to_grabcut: bool) -> np.ndarray:
  """`fit.observe.plate_mask` with the shadow test: its pixels out of the object, or left to GrabCut."""
  cv2.setRNGSeed(index)
  p = np.clip(np.asarray(plate, np.float32) * observe.exposure_gain(frame, plate), 0, 255)
  far = np.sqrt(np.square(frame.astype(np.float32) - p).sum(-1)) > 30.0
  shadow = shadow_of(frame, plate) & far
  lit = observe._cleaned(far & ~shadow)
  if not to_grabcut:
    return observe._refined(frame, lit, observe.GRABCUT_REACH)
  rough = observe._cleaned(far)
  lit = rough if lit is None else lit
  height, width = frame.shape[:2]
  px = max(3, int(round(observe.GRABCUT_REACH * max(height, width))))
  near = cv2.dilate(rough.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1,) * 2)) > 0
  rows, cols = np.nonzero(near)
  top, bottom = max(rows.min() - px, 0), min(rows.max() + 1 + px, height)
  left, right = max(cols.min() - px, 0), min(cols.max() + 1 + px, width)
  labels = np.select([lit, near], [cv2.GC_PR_FGD, cv2.GC_PR_BGD], cv2.GC_BGD)[top:bottom, left:right]
  labels = labels.astype(np.uint8)
  labels[cv2.erode(lit.astype(np.uint8), np.ones((3, 3), np.uint8))[top:bottom, left:right] > 0] = cv2.GC_FGD
  cv2.grabCut(np.ascontiguousarray(frame[top:bottom, left:right]), labels, None, np.zeros((1, 65)),
              np.zeros((1, 65)), observe.GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_MASK)
  out = np.zeros((height, width), bool)
  out[top:bottom, left:right] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
  found = observe._largest_parts(out)
  return rough if found is None else found


def shadow_rows(runner: Runner, frames: int, strengths: list[float]) -> dict:
  size = 256
  rgb, coverage = masks_experiment.rendered(runner, size, frames)
  truth = coverage > 0.5
  rows = {}
  for strength in [0.0] + strengths:
    darkening = cast_shadow(coverage, strength)[..., None]
    for name, background in masks_experiment.backgrounds(size).items():
      with tempfile.TemporaryDirectory(prefix="plate.") as tmp:
        plate = plate_of(background, runner.fps, size, tmp)
        video = stored(masks_experiment.composite(rgb, coverage, background[None] * (1 - darkening)), runner.fps,
                       size, tmp, "input")
      row = {"plate": scored(lambda t, f: observe.plate_mask(f, plate, t), video, truth),
             "shadow test, out of the object": scored(lambda t, f: shadow_tested_mask(f, plate, t, False), video,
                                                      truth),
             "shadow test, left to GrabCut": scored(lambda t, f: shadow_tested_mask(f, plate, t, True), video,
                                                    truth),
             "no plate (border colours)": scored(lambda t, f: observe.background_mask(f, t), video, truth)}
      rows[f"{name}, shadow {strength:g}"] = row
      print(masks_experiment.row_line(f"{size} px, {name}, shadow {strength:g}", row, seconds=False), flush=True)
  return rows


def noise_rows(runner: Runner, frames: int, deviations: list[float]) -> dict:
  size = 256
  rgb, coverage = masks_experiment.rendered(runner, size, frames)
  truth = coverage > 0.5
  rng = np.random.default_rng(0)
  rows = {}
  for deviation in deviations:
    for name, background in masks_experiment.backgrounds(size).items():
      clean = masks_experiment.composite(rgb, coverage, background).astype(np.float32)
      noisy = lambda a: np.clip(a + rng.normal(0, deviation, a.shape), 0, 255).astype(np.uint8)  # noqa: E731
      with tempfile.TemporaryDirectory(prefix="plate.") as tmp:
        video = stored(noisy(clean), runner.fps, size, tmp, "input")
        clip = video_io.write_mp4(os.path.join(tmp, "empty.mp4"), noisy(np.repeat(background[None], 24, axis=0)),
                                  runner.fps)
        median = read_background(clip, size)
        last = read_input_video(clip, max_side=size).frames[-1]
      row = {"plate, one frame": scored(lambda t, f: observe.plate_mask(f, last, t), video, truth),
             f"plate, median of {median.num_frames} frames": scored(
                 lambda t, f: observe.plate_mask(f, median.image, t), video, truth),
             "no plate (border colours)": scored(lambda t, f: observe.background_mask(f, t), video, truth)}
      rows[f"{name}, noise {deviation:g}"] = row
      print(masks_experiment.row_line(f"{size} px, {name}, noise {deviation:g}", row, seconds=False), flush=True)
  return rows


def shaken(images_TxHxWxC: np.ndarray, px: float, deg: float, rng: np.random.Generator, fill: str) -> np.ndarray:
  """Each image turned about its centre by up to `deg` degrees and moved by up to `px` pixels (drawn per frame),
  the pixels it uncovers taken from the image mirrored (`fill` "reflect") or 0 ("constant")."""
  out = []
  border = cv2.BORDER_REFLECT if fill == "reflect" else cv2.BORDER_CONSTANT
  for image, angle, shift in zip(images_TxHxWxC, rng.uniform(-deg, deg, len(images_TxHxWxC)),
                                 rng.uniform(-px, px, (len(images_TxHxWxC), 2))):
    height, width = image.shape[:2]
    motion = cv2.getRotationMatrix2D((width / 2, height / 2), angle, 1.0)
    motion[:, 2] += shift
    out.append(cv2.warpAffine(image, motion, (width, height), flags=cv2.INTER_LINEAR, borderMode=border))
  return np.stack(out)


def shake_rows(runner: Runner, frames: int, shakes: list[tuple[float, float]]) -> dict:
  size = 256
  rgb, coverage = masks_experiment.rendered(runner, size, frames)
  rows = {}
  for px, deg in shakes:
    for name, background in masks_experiment.backgrounds(size).items():
      video = shaken(masks_experiment.composite(rgb, coverage, background), px, deg, np.random.default_rng(1),
                     "reflect")
      truth = shaken(np.asarray(coverage, np.float32), px, deg, np.random.default_rng(1), "constant") > 0.5
      with tempfile.TemporaryDirectory(prefix="plate.") as tmp:
        plate = plate_of(background, runner.fps, size, tmp)
        video = stored(video, runner.fps, size, tmp, "input")
      row = {"plate, aligned": scored(lambda t, f: observe.plate_mask(f, plate, t), video, truth),
             "plate, not aligned": scored(lambda t, f: observe.plate_mask(f, plate, t, align=False), video, truth),
             "no plate (border colours)": scored(lambda t, f: observe.background_mask(f, t), video, truth)}
      rows[f"{name}, shake {px:g} px {deg:g} degrees"] = row
      print(masks_experiment.row_line(f"{size} px, {name}, shake {px:g} px {deg:g} degrees", row), flush=True)
  return rows


def mask_rows(runner: Runner, size: int, frames: int, gains: list[float]) -> dict:
  rgb, coverage = masks_experiment.rendered(runner, size, frames)
  truth = coverage > 0.5
  rows = {}
  ones = np.ones(3, np.float32)
  for name, background in masks_experiment.backgrounds(size).items():
    with tempfile.TemporaryDirectory(prefix="plate.") as tmp:
      plate = plate_of(background, runner.fps, size, tmp)
      for gain in gains:
        video = stored(masks_experiment.composite(rgb, coverage, np.clip(background * gain, 0, 255)), runner.fps,
                       size, tmp, "input")
        gain_default = observe.exposure_gain
        row = {
            "plate": scored(lambda t, f: observe.plate_mask(f, plate, t), video, truth),
            "plate, not refined": scored(lambda t, f: observe.plate_mask(f, plate, t, reach=0.0), video, truth),
        }
        observe.exposure_gain = lambda frame, plate_: ones
        try:
          row["plate, no gain"] = scored(lambda t, f: observe.plate_mask(f, plate, t), video, truth)
        finally:
          observe.exposure_gain = gain_default
        row["no plate (border colours)"] = scored(lambda t, f: observe.background_mask(f, t), video, truth)
        rows[f"{name}, gain {gain:g}"] = row
        print(masks_experiment.row_line(f"{size} px, {name}, gain {gain:g}", row), flush=True)
  return rows


def demo_rows(runner: Runner, seeds: list[int], background_names: list[str]) -> dict:
  seq = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps).window(0, demo.MAX_FRAMES)
  truth = seq.vertices
  first = truth[0].astype(np.float64)
  diagonal = float(np.linalg.norm(first.max(axis=0) - first.min(axis=0)))
  error = lambda verts: demo.mean_error_percent(verts, truth, diagonal)  # noqa: E731
  rows = {}
  with tempfile.TemporaryDirectory(prefix="plate.") as tmp:
    mesh_path = os.path.join(tmp, "input_mesh.glb")
    export.write_morph_glb(mesh_path, seq.vertices[:1], seq.faces, runner.fps, vertex_colors=seq.vertex_colors,
                           uv=seq.uv, texture=seq.texture, name="fox")
    for seed in seeds:
      view = demo.demo_view(seed, runner.views)
      rgb, coverage, _ = masks_experiment.render_with_coverage(seq, demo.VIDEO_SIZE, view)
      for name in background_names:
        base, shake = name.split("+shake")[0], name.endswith("+shake")
        background = masks_experiment.backgrounds(demo.VIDEO_SIZE)[base]
        frames = masks_experiment.composite(rgb, coverage, background)
        if shake:  # a hand-held camera: up to 6 px and 1.5 degrees a frame
          frames = shaken(frames, 6.0, 1.5, np.random.default_rng(seed), "reflect")
        video_path = video_io.write_mp4(os.path.join(tmp, "input.mp4"), frames, runner.fps)
        plate_path = os.path.join(tmp, "plate.png")
        plate = plate_of(background, runner.fps, demo.VIDEO_SIZE, tmp)
        cv2.imwrite(plate_path, cv2.cvtColor(plate, cv2.COLOR_RGB2BGR))
        video = read_input_video(video_path, out_fps=runner.fps, max_side=observe.MAX_SIDE)
        centered = runner.predict(model_frames(video, runner.config.image_size), seq.vertices[0], seq.faces,
                                  log=lambda _: None)
        variants = [("plate", plate_path)] + [("plate, not stabilized", plate_path)] * shake + [
            ("no plate", None)] * (name == "white")
        for label, plate_arg in variants:
          out = os.path.join(tmp, "out")
          stabilized = observe.stabilized_plate_masks
          if label == "plate, not stabilized":
            observe.stabilized_plate_masks = unstabilized
          try:
            infer.run(mesh_path, video_path, out, runner=runner, overwrite=True, formats=("npz",),
                      background=plate_arg, log=lambda _: None)
          finally:
            observe.stabilized_plate_masks = stabilized
          with open(os.path.join(out, "report.json")) as f:
            fit = json.load(f)["fit"]
          with np.load(os.path.join(out, "animation.npz")) as z:
            row = {"model_error_percent": error(z["model_vertices"]), "fitted_error_percent": error(z["vertices"]),
                   "static_error_percent": error(np.broadcast_to(truth[:1], truth.shape)),
                   "model_centered_square_error_percent": error(centered.vertices),
                   "camera_iou": fit["camera_iou"], "fit_iou": float(z["fit_iou"].mean()), "choice": fit["choice"]}
          rows.setdefault(f"seed {seed}", {})[f"{name}, {label}"] = row
          print(f"seed {seed}, {name}, {label}: model {row['model_error_percent']:.2f}% (centered square as it is "
                f"{row['model_centered_square_error_percent']:.2f}%), fitted {row['fitted_error_percent']:.2f}%, "
                f"static {row['static_error_percent']:.2f}%, camera IoU {row['camera_iou']:.3f}, fitted IoU "
                f"{row['fit_iou']:.3f} ('{row['choice']}')", flush=True)
  return rows


def unstabilized(frames_TxHxWx3: np.ndarray, plate_HxWx3: np.ndarray, source: str | None = None):
  """`fit.observe.stabilized_plate_masks` with the frames and masks left where they are."""
  found = [observe.plate_mask_and_motion(f, plate_HxWx3, t, source) for t, f in enumerate(frames_TxHxWx3)]
  return np.asarray(frames_TxHxWx3), np.stack([mask for mask, _ in found]), 0.0


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--sizes", default="256,512")
  p.add_argument("--frames", type=int, default=8)
  p.add_argument("--gains", default="0.85,1,1.15")
  p.add_argument("--shadows", default="0.4,0.6", help="darkenings of the cast shadows' part (empty: none)")
  p.add_argument("--camera-noise", default="4,8", help="deviations of the camera noise's part (empty: none)")
  p.add_argument("--shake", default="2:0.5,6:1.5,12:3", help="PIXELS:DEGREES of the hand-held camera's part "
                 "(empty: none)")
  p.add_argument("--seeds", default="0-3")
  p.add_argument("--backgrounds", default="white,room,clutter", help="part 2's backgrounds (of part 1's; NAME+shake: "
                 "shaken by a hand-held camera, up to 6 px and 1.5 degrees, and also run without the stabilization)")
  p.add_argument("--out", default="experiments/results/plate")
  args = p.parse_args(argv)
  runner = Runner.from_checkpoint(None)
  gains = [float(g) for g in args.gains.split(",") if g]
  result = {"command": "python experiments/plate.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "threshold": 30.0, "plate_border_fraction": observe.PLATE_BORDER_FRACTION,
            "grabcut_reach": observe.GRABCUT_REACH, "plate_align_margin": observe.PLATE_ALIGN_MARGIN,
            "masks": {f"{size} px": mask_rows(runner, size, args.frames, gains)
                      for size in (int(s) for s in args.sizes.split(",") if s)}}
  strengths = [float(v) for v in args.shadows.split(",") if v]
  if strengths:
    result["shadows"] = shadow_rows(runner, args.frames, strengths)
  deviations = [float(v) for v in args.camera_noise.split(",") if v]
  if deviations:
    result["camera_noise"] = noise_rows(runner, args.frames, deviations)
  shakes = [tuple(float(x) for x in v.split(":")) for v in args.shake.split(",") if v]
  if shakes:
    result["shake"] = shake_rows(runner, args.frames, shakes)
  seeds = masks_experiment.seed_list(args.seeds)
  if seeds:
    rows = demo_rows(runner, seeds, [b for b in args.backgrounds.split(",") if b])
    result["demo"] = rows
    labels = sorted({label for r in rows.values() for label in r})
    result["demo_mean"] = {label: {k: float(np.mean([r[label][k] for r in rows.values()]))
                                   for k in ("model_error_percent", "model_centered_square_error_percent",
                                             "fitted_error_percent", "static_error_percent", "camera_iou",
                                             "fit_iou")}
                           for label in labels}
    for label, mean in result["demo_mean"].items():
      print(f"{label}, mean over views:", json.dumps(mean), flush=True)
  atomic.write_text(args.out + ".json", json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
