"""What reading a large video costs inference: seconds and peak memory of `io.inputs.read_input_video` (one frame at
a time, keeping the frames used at 512 pixels) against reading the whole video first and then cutting, resampling
and shrinking it (how `python -m blarm_jax.infer` read videos before: `video.read_frames_with_alpha`, whose
decoded-bytes budget refuses a video past 4 GiB).

For each `--parts` entry SECONDS:START, a synthetic 1920x1080 video at 60 fps of SECONDS (a disc moving over a
gradient, H.264, a key frame every 2 s) is written, and the 5 seconds from START are read the two ways at the
model's 24 fps, each in a process of its own so its peak resident memory is its own. Where both succeed, the
frames they return are compared (they must be equal). A START past 2 s seeks instead of decoding what lies before.

  .venv/bin/python experiments/bench/video_read.py [--parts 10:4,30:4,60:50]
      [--out experiments/results/video_read]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

import av
import numpy as np

from blarm_jax.io import atomic

WIDTH, HEIGHT, FPS, MODEL_FPS, PART_SECONDS, MAX_SIDE = 1920, 1080, 60, 24.0, 5.0, 512

_CHILD = """
import json, sys, cv2, numpy as np
from blarm_jax.errors import UserError
from blarm_jax.io import video as video_io
from blarm_jax.io.inputs import read_input_video
way, path, out = sys.argv[1], sys.argv[2], sys.argv[7]
start, end, fps_out, max_side = float(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
try:
  if way == "streamed":
    frames = read_input_video(path, start=start, end=end, out_fps=fps_out, max_side=max_side).frames
  elif way == "streamed_no_seek":  # timed by the count at the video's rate (--fps): decodes from the start
    frames = read_input_video(path, fps=60.0, start=start, end=end, out_fps=fps_out, max_side=max_side).frames
  else:
    frames, _, fps_in = video_io.read_frames_with_alpha(path)
    t = np.arange(len(frames)) / fps_in
    keep = (t >= start - 1e-9) & (t <= end + 1e-9)
    span = t[keep] - t[keep][0]  # each output frame takes the nearest frame in time, the later one of a tie
    index = [int(np.flatnonzero(np.abs(span - j / fps_out) <= np.abs(span - j / fps_out).min() + 1e-9)[-1])
             for j in range(int(np.floor(span[-1] * fps_out + 1e-9)) + 1)]
    frames = frames[keep][index]
    size = video_io.fit_within(*frames.shape[1:3], max_side)[::-1]
    frames = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
except UserError as e:
  print(json.dumps({"error": str(e)}))
  raise SystemExit(0)
np.save(out, frames)
print(json.dumps({"shape": list(frames.shape)}))
"""


def write_video(path: str, seconds: float) -> None:
  """A disc moving over a gradient, encoded one frame at a time (libx264, ultrafast)."""
  yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
  base = np.stack([xx * 255 // WIDTH, yy * 255 // HEIGHT, np.full_like(xx, 128)], -1).astype(np.uint8)
  with av.open(path, "w") as container:
    stream = container.add_stream("libx264", rate=FPS, options={"preset": "ultrafast", "crf": "23",
                                                                 "g": str(2 * FPS)})
    stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
    for t in range(int(seconds * FPS)):
      frame = base.copy()
      cy, cx = HEIGHT * (0.5 + 0.3 * np.sin(0.05 * t)), WIDTH * (0.5 + 0.3 * np.cos(0.03 * t))
      y0, x0 = int(cy) - 150, int(cx) - 150
      frame[max(y0, 0):y0 + 300, max(x0, 0):x0 + 300] = (230, 40, 40)
      for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--parts", default="10:4,30:4,60:50")
  p.add_argument("--out", default="experiments/results/video_read")
  args = p.parse_args(argv)
  rows = []
  with tempfile.TemporaryDirectory(prefix="video_read.") as tmp:
    for part in args.parts.split(","):
      seconds, start = (float(x) for x in part.split(":"))
      path = os.path.join(tmp, f"video_{seconds:g}s.mp4")
      if not os.path.exists(path):
        write_video(path, seconds)
      row = {"video_seconds": seconds, "start": start,
             "video": f"{WIDTH}x{HEIGHT} at {FPS} fps, {int(seconds * FPS)} frames",
             "file_mb": os.path.getsize(path) / 2 ** 20}
      for way in ("streamed", "streamed_no_seek", "whole"):
        out = os.path.join(tmp, f"{way}.npy")
        clock = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-c", _CHILD, way, path, str(start),
                                  str(start + PART_SECONDS), str(MODEL_FPS), str(MAX_SIDE), out],
                                 stdout=subprocess.PIPE, text=True)
        stdout = child.stdout.read()
        _, status, usage = os.wait4(child.pid, 0)
        if os.waitstatus_to_exitcode(status) != 0:
          raise SystemExit(f"{way} reading of {path} failed")
        result = json.loads(stdout.strip().splitlines()[-1])
        row[way] = {"seconds": time.perf_counter() - clock, "peak_rss_mb": usage.ru_maxrss / 1024, **result}
        if way != "streamed" and "shape" in row[way]:
          row[f"equal_{way}"] = bool(np.array_equal(np.load(os.path.join(tmp, "streamed.npy")), np.load(out)))
      rows.append(row)
      whole = row["whole"]
      print(f"{row['video']}, {start:g}-{start + PART_SECONDS:g} s at {MODEL_FPS:g} fps: streamed "
            f"{row['streamed']['seconds']:.1f} s, peak {row['streamed']['peak_rss_mb']:.0f} MB, "
            f"{row['streamed'].get('shape', row['streamed'].get('error'))}; without seeking "
            f"{row['streamed_no_seek']['seconds']:.1f} s, peak {row['streamed_no_seek']['peak_rss_mb']:.0f} MB; "
            "whole "
            + (f"refused ({whole['error']})" if "error" in whole else
               f"{whole['seconds']:.1f} s, peak {whole['peak_rss_mb']:.0f} MB")
            + "; frames equal: " + ", ".join(f"{k[6:]} {v}" for k, v in row.items() if k.startswith("equal_")),
            flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": shlex.join(["python", "experiments/bench/video_read.py", *(argv or sys.argv[1:])]),
       "part_seconds": PART_SECONDS, "model_fps": MODEL_FPS, "max_side": MAX_SIDE, "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
