"""What a long video costs the fit: time, peak memory, and whether the fit drifts over the video.

The fit takes every frame of the video at once (one weight set for the whole video). The bundled Fox's longest clip
("Survey", 83 frames at the model's 24 fps) is rendered as the demo renders its input (the demo's view, a white
background, `--size` pixels) and played over and over to each of `--frames`; each length runs through
`python -m blarm_jax.infer`'s code (`infer.run`, the bundled model, the fit on, the `npz` output only) in a process
of its own, so its peak resident memory is its own. Printed and saved per length: seconds (the whole command and the
fit), peak memory (beside the estimate by which `python -m blarm_jax.infer` refuses a video too long for the
machine, `fit.observe.fit_memory_check`), the fitted silhouette IoU (mean, and per quarter of the video: a drift
shows as a fall), and the mean vertex error of the model alone, the fitted result and the static mesh (% of the
bounding-box diagonal, as the demo prints them; the truth is the clip played the same way).

  .venv/bin/python experiments/bench/fit_length.py [--frames 167,747] [--size 512]
      [--out experiments/results/fit_length]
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

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from blarm_jax import demo  # noqa: E402
from blarm_jax.fit import observe  # noqa: E402
from blarm_jax.io import atomic, export, video as video_io  # noqa: E402
from fit_density import error_columns, rendered_clip  # noqa: E402

CLIP = "Survey"

_CHILD = """
import json, sys
from blarm_jax import infer
report = infer.run(sys.argv[1], sys.argv[2], sys.argv[3], formats=("npz",), log=lambda _: None)
print(json.dumps({"fit_seconds": sum(report["fit"]["seconds"].values()), "choice": report["fit"]["choice"]}))
"""


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--frames", default="167,747")
  p.add_argument("--size", type=int, default=512)
  p.add_argument("--out", default="experiments/results/fit_length")
  args = p.parse_args(argv)
  runner, seq, view, clip_frames, diagonal = rendered_clip(demo.EXAMPLE, CLIP, None, args.size)
  rows = []
  with tempfile.TemporaryDirectory(prefix="fit_length.") as tmp:
    mesh_path = os.path.join(tmp, "fox.glb")
    export.write_morph_glb(mesh_path, seq.vertices[:1], seq.faces, runner.fps, vertex_colors=seq.vertex_colors,
                           uv=seq.uv, texture=seq.texture, name="fox")
    for length in (int(n) for n in args.frames.split(",")):
      played = np.arange(length) % seq.num_frames
      video_path = os.path.join(tmp, f"video_{length}.mp4")
      video_io.write_mp4(video_path, clip_frames[played], runner.fps)
      out_dir = os.path.join(tmp, f"out_{length}")
      clock = time.perf_counter()
      child = subprocess.Popen([sys.executable, "-c", _CHILD, mesh_path, video_path, out_dir], stdout=subprocess.PIPE,
                               text=True)
      stdout = child.stdout.read()
      _, status, usage = os.wait4(child.pid, 0)
      child.returncode = os.waitstatus_to_exitcode(status)
      seconds = time.perf_counter() - clock
      if child.returncode != 0:
        raise SystemExit(f"{length} frames: the command failed ({child.returncode})")
      result = json.loads(stdout.strip().splitlines()[-1])
      with np.load(os.path.join(out_dir, "animation.npz")) as z:
        fitted, model, iou = z["vertices"], z["model_vertices"], z["fit_iou"]
      truth = seq.vertices[played]
      quarters = [float(q.mean()) for q in np.array_split(iou, 4)]
      row = {"frames": length, "seconds": seconds, "fit_seconds": result["fit_seconds"],
             "peak_rss_mb": usage.ru_maxrss / 1024,
             "estimated_mb": (observe.FIT_BASE_BYTES + observe.FIT_BYTES_PER_PIXEL * length
                              * np.prod(observe.fit_size(*clip_frames.shape[1:3]))) / 2 ** 20,
             "choice": result["choice"], "mean_fit_iou": float(iou.mean()),
             "fit_iou_quarters": quarters,
             **error_columns(fitted, model, truth, diagonal)}
      rows.append(row)
      print(f"{length} frames ({length / runner.fps:.1f} s of video, {args.size} px): {seconds:.0f} s "
            f"(fit {row['fit_seconds']:.0f} s), peak {row['peak_rss_mb']:.0f} MB (the command's check estimates "
            f"{row['estimated_mb']:.0f}); IoU {row['mean_fit_iou']:.3f} "
            f"(quarters {', '.join(f'{q:.3f}' for q in quarters)}); model {row['model_error_percent']:.2f}%, "
            f"fitted {row['fitted_error_percent']:.2f}%, static {row['static_error_percent']:.2f}% "
            f"({row['choice']})", flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": shlex.join(["python", "experiments/bench/fit_length.py", *(argv or sys.argv[1:])]),
       "clip": CLIP, "clip_frames": int(seq.num_frames), "size": args.size,
       "view": {"azimuth_deg": view[0], "elevation_deg": view[1]}, "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
