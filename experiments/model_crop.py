"""What the model sees of a video without masks: the frame's centered square, or a square around the object found.

  python experiments/model_crop.py [--out experiments/results/model_crop]

The model was trained on renders framed on the object (`data.prepare`: the object's box plus a margin, on white).
With masks, `python -m blarm_jax.infer` crops its input that way (`io.inputs.model_frames`); without, it took the
frame's centered square, whatever the object's place and size, until the masks the fit finds
(`fit.observe.find_masks`) were used for the crop where that square does not frame the object. This runs the demo's
input (the bundled Fox's "Walk", 18 frames rendered at 256 px from the demo's view, as `make demo` renders it)
framed four ways: as it is; in a wider frame (640x256, its square at columns 128-383, so the frame's centered
square, columns 192-447, cuts off its left quarter); shrunk to 55% near the bottom left corner of a 512x512 frame;
and over the room background of `experiments/masks.py`. Each is stored as an mp4 and read back as the command reads
it; the model is given its centered square and the square around the masks found, and each prediction is fitted
(`fit.stage.fit_animation`, the camera estimated) with the same found masks. Printed and saved: the demo's three
errors (model alone, fitted, static mesh; mean vertex L2 in % of the frame-0 box diagonal), the camera's IoU and the
fit's choice.

Which of the two the command takes (`io.video.center_square_frames`: the centered square where it holds the object
found, at least half its side) is recorded beside them. `--seeds`: also the demo itself (`demo.run_demo`, the whole
command) from the views these seeds draw, with that rule made to answer each way (the demo's renders are framed
as the training data is: the command takes the centered square).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import cv2
import numpy as np

from blarm_jax import demo
from blarm_jax.data.sequence import load_sequence
from blarm_jax.fit import observe
from blarm_jax.fit.stage import fit_animation
from blarm_jax.io import atomic, video as video_io
from blarm_jax.io.inputs import read_input_video
from blarm_jax.runner import Runner

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from masks import backgrounds, composite, rendered, seed_list  # noqa: E402


def placed(frames: np.ndarray, height: int, width: int, scale: float, top: int, left: int) -> np.ndarray:
  """The frames shrunk by `scale` and placed at (`top`, `left`) on white frames of `height` x `width`."""
  side = int(round(frames.shape[1] * scale))
  out = np.full((len(frames), height, width, 3), 255, np.uint8)
  for t, frame in enumerate(frames):
    out[t, top:top + side, left:left + side] = cv2.resize(frame, (side, side), interpolation=cv2.INTER_AREA)
  return out


def demo_rows(runner: Runner, seeds: list[int]) -> dict:
  rows = {}
  rule = video_io.center_square_frames
  with tempfile.TemporaryDirectory(prefix="model_crop.") as tmp:
    for seed in seeds:
      for crop in ("centered square", "around the masks found"):
        # The command's rule, made to answer one way (the demo gives no masks: the fit finds them).
        video_io.center_square_frames = lambda masks, taken=(crop == "centered square"): taken
        try:
          summary = demo.run_demo(os.path.join(tmp, f"demo_{seed}"), seed=seed, runner=runner, log=lambda _: None)
        finally:
          video_io.center_square_frames = rule
        row = {k: summary[k] for k in ("model_error_percent", "fitted_error_percent", "static_error_percent")}
        row["choice"] = summary["fit"]["choice"]
        rows.setdefault(f"seed {seed}", {})[crop] = row
        print(f"demo, seed {seed}, the model given the {crop}: model {row['model_error_percent']:.2f}%, fitted "
              f"{row['fitted_error_percent']:.2f}%, static {row['static_error_percent']:.2f}% ('{row['choice']}')",
              flush=True)
  return rows


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--seeds", default="0-3")
  p.add_argument("--out", default="experiments/results/model_crop")
  args = p.parse_args(argv)
  runner = Runner.from_checkpoint(None)
  seq = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps).window(0, demo.MAX_FRAMES)
  rgb, coverage = rendered(runner, demo.VIDEO_SIZE, None)
  as_is = rgb.astype(np.uint8)
  room = composite(rgb, coverage, backgrounds(demo.VIDEO_SIZE)["room"])
  inputs = {"as it is (256x256)": as_is,
            "in a wider frame (640x256)": placed(as_is, 256, 640, 1.0, 0, 128),
            "small, in a corner (512x512)": placed(as_is, 512, 512, 0.55, 250, 30),
            "over a room (256x256)": room}
  truth = seq.vertices.astype(np.float64)
  first = truth[0]
  diagonal = float(np.linalg.norm(first.max(axis=0) - first.min(axis=0)))

  def error(verts):
    return float(100.0 * np.linalg.norm(np.asarray(verts, np.float64) - truth, axis=-1).mean() / diagonal)

  rows = {}
  with tempfile.TemporaryDirectory(prefix="model_crop.") as tmp:
    for name, frames in inputs.items():
      path = video_io.write_mp4(os.path.join(tmp, "input.mp4"), frames, runner.fps)
      video = read_input_video(path, out_fps=runner.fps, max_side=observe.MAX_SIDE)
      masks = observe.find_masks(video.frames, path)
      size = runner.config.image_size
      for crop, model_input in (
          ("centered square", video_io.center_square_crop(video.frames, size)),
          ("around the masks found", video_io.crop_to_object(video.frames, masks, size, background=(255, 255, 255)))):
        anim = runner.predict(model_input, seq.vertices[0], seq.faces)
        fitted = fit_animation(seq.vertices[0], seq.faces, video.frames, masks, anim.rotations, anim.translations,
                               anim.weights, views=runner.views, source=path)
        row = {"model_error_percent": error(anim.vertices), "fitted_error_percent": error(fitted.vertices),
               "static_error_percent": error(np.broadcast_to(truth[:1], truth.shape)),
               "camera_iou": fitted.camera_iou, "choice": fitted.choice}
        rows.setdefault(name, {})[crop] = row
        rows[name]["the command takes"] = ("centered square" if video_io.center_square_frames(masks)
                                           else "around the masks found")
        print(f"{name}, the model given the {crop}: model {row['model_error_percent']:.2f}%, fitted "
              f"{row['fitted_error_percent']:.2f}%, static {row['static_error_percent']:.2f}% (camera IoU "
              f"{row['camera_iou']:.3f}, '{row['choice']}')", flush=True)
  views = demo_rows(runner, seed_list(args.seeds))
  command = "python experiments/model_crop.py " + " ".join(argv if argv is not None else sys.argv[1:])
  atomic.write_text(args.out + ".json", json.dumps({"command": command.strip(), "inputs": rows, "demo": views},
                                                   indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
