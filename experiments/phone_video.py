"""The demo as a phone would film it: the whole command on a portrait video stored on its side, at 1080x1920, with
a variable frame rate.

The demo's input (the Fox's "Walk", rendered square at 256 px) is scaled to 1024 px, padded with its white
background to 1080 x 1920 (portrait; 42 degrees across its width), stored on its side as 1920 x 1080 with a display
rotation of 90 degrees, and stamped at 24 fps with up to 6 ms of jitter a frame (H.264). `python -m
blarm_jax.infer`'s code (`infer.run`, the bundled model, the camera estimated) runs on it; the demo's own square
input runs beside it. Printed and saved: frames read, the fit's frame size, field of view and camera IoU, the
choice, and the mean vertex error of the fitted result, the model alone and the static mesh (% of the
bounding-box diagonal, as the demo prints them), and the seconds of reading the video and of the whole command.

  .venv/bin/python experiments/phone_video.py [--out experiments/results/phone_video]
"""

from __future__ import annotations

import argparse
import fractions
import json
import os
import shlex
import sys
import tempfile

import av
import cv2
import numpy as np

from blarm_jax import demo, infer
from blarm_jax.io import atomic, export, video as video_io

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench"))
from fit_density import error_columns, rendered_clip  # noqa: E402


def write_phone_video(path: str, frames: np.ndarray, fps: float, seed: int = 0) -> None:
  big = np.stack([cv2.resize(f, (1024, 1024), interpolation=cv2.INTER_LINEAR) for f in frames])
  upright = np.full((len(big), 1920, 1080, 3), 255, np.uint8)
  upright[:, 448:1472, 28:1052] = big
  stored = np.rot90(upright, -1, axes=(1, 2))  # on its side; a display rotation of 90 (counter-clockwise) shows it
  stamps_ms = np.round(np.arange(len(frames)) * 1000 / fps + np.random.default_rng(seed).uniform(-6, 6, len(frames)))
  stamps_ms[0] = 0
  with av.open(path, "w") as container:
    stream = container.add_stream("libx264", rate=round(fps), options={"crf": "18"})
    stream.width, stream.height, stream.pix_fmt = 1920, 1080, "yuv420p"
    stream.codec_context.time_base = fractions.Fraction(1, 1000)
    stream.set_display_rotation(90)
    for stamp, image in zip(stamps_ms, stored):
      frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
      frame.pts, frame.time_base = int(stamp), fractions.Fraction(1, 1000)
      for packet in stream.encode(frame):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="experiments/results/phone_video")
  args = p.parse_args(argv)
  runner, seq, view, frames, diagonal = rendered_clip(demo.EXAMPLE, demo.CLIP, demo.MAX_FRAMES, demo.VIDEO_SIZE)
  frames = np.asarray(frames)
  rows = []
  with tempfile.TemporaryDirectory(prefix="phone_video.") as tmp:
    mesh_path = os.path.join(tmp, "fox.glb")
    export.write_morph_glb(mesh_path, seq.vertices[:1], seq.faces, runner.fps, vertex_colors=seq.vertex_colors,
                           uv=seq.uv, texture=seq.texture, name="fox")
    videos = {"square 256x256 (the demo's)": video_io.write_mp4(os.path.join(tmp, "square.mp4"), frames, runner.fps)}
    write_phone_video(os.path.join(tmp, "phone.mp4"), frames, runner.fps)
    videos["phone: 1920x1080 on its side, rotation 90, variable rate"] = os.path.join(tmp, "phone.mp4")
    for name, path in videos.items():
      out_dir = os.path.join(tmp, f"out_{len(rows)}")
      report = infer.run(mesh_path, path, out_dir, runner=runner, formats=("npz",), log=lambda _: None)
      with np.load(os.path.join(out_dir, "animation.npz")) as z:
        fitted, model = z["vertices"], z["model_vertices"]
      fit = report["fit"]
      row = {"video": name, "frames": report["num_frames"],
             "fit_size": [fit["camera"]["width"], fit["camera"]["height"]], "fov_y_deg": fit["camera"]["fov_y_deg"],
             "camera_iou": fit["camera_iou"], "choice": fit["choice"],
             **error_columns(fitted, model, seq.vertices, diagonal),
             "video_decode_seconds": report["seconds"]["video_decode"], "seconds": report["seconds"]["total"]}
      rows.append(row)
      print(f"{name}: {row['frames']} frames, fit at {row['fit_size'][0]}x{row['fit_size'][1]} "
            f"(vertical {row['fov_y_deg']:.1f} degrees), camera IoU {row['camera_iou']:.3f}; fitted "
            f"{row['fitted_error_percent']:.2f}%, model {row['model_error_percent']:.2f}%, static "
            f"{row['static_error_percent']:.2f}% ({row['choice']}); read in {row['video_decode_seconds']:.2f} s, "
            f"{row['seconds']:.1f} s in all", flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": shlex.join(["python", "experiments/phone_video.py", *(argv or sys.argv[1:])]),
       "view": {"azimuth_deg": view[0], "elevation_deg": view[1]}, "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
