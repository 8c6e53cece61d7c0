"""Does the fit depend on how finely the mesh is cut? The demo's input, subdivided, through the whole command.

The demo's example (the bundled Fox's "Walk", 18 frames rendered at 256 px from the demo's view, its camera
estimated from the video) is run through `python -m blarm_jax.infer`'s code (`infer.run`, the bundled model, the
fit on) with its mesh as it is and split 1, 2, ... times by midpoint subdivision (`trimesh.remesh.subdivide`:
every triangle into four, the shape unchanged). Midpoints are linear in their edge's ends, so each frame of the
true animation subdivided the same way is the true animation of the finer mesh. Printed and saved per level: the
vertex and face counts, the mean vertex error of the model alone, the fitted result and the static mesh (% of the
bounding-box diagonal, as the demo prints them), the fit's choice, its mean silhouette IoU, its seconds and the
process's peak resident memory so far (it only grows: a bound on each level's own).

  .venv/bin/python experiments/bench/fit_density.py [--levels 0,1,2,3] [--caps 2500:1200,0:0]
      [--set vertex_reference=290 ...] [--asset FILE --clip NAME --frames N] [--out experiments/results/fit_density]

`--caps`: each level is run under each of these pairs `max_vertices:proxy_vertices` of `fit.stage.FitSettings` (a
welded mesh with more vertices than the first is fitted through a proxy of at most the second; 0: never),
default: the defaults.
`--set`: a field of `fit.articulate.ArticulationSettings` changed for every run. `--asset`, `--clip`, `--frames`:
another animated asset, rendered the same way (default: the demo's).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import resource
import shlex
import sys
import tempfile
import time

import numpy as np
import trimesh

from blarm_jax import demo, infer
from blarm_jax.data.sequence import load_sequence
from blarm_jax.fit.articulate import ArticulationSettings
from blarm_jax.fit.stage import FitSettings
from blarm_jax.io import atomic, video as video_io
from blarm_jax.runner import Runner


def subdivided(verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray]:
  """Every frame split `levels` times the same way: (T, V', 3) and the faces (F', 3)."""
  frames, faces = [np.asarray(v, np.float64) for v in verts_TxVx3], np.asarray(faces_Fx3, np.int64)
  for _ in range(levels):
    split = [trimesh.remesh.subdivide(v, faces) for v in frames]
    frames, faces = [s[0] for s in split], split[0][1]
  return np.stack(frames), faces


def rendered_clip(asset: str, clip: str, frames: int | None, size: int):
  """The bundled model, a clip of `asset` (its first `frames`; None: all) at the model's frame rate, and that clip
  rendered as the demo renders its input (the demo's view, `size` pixels): `(runner, seq, view, video frames, the
  box diagonal of frame 0)`."""
  runner = Runner.from_checkpoint(None)
  seq = load_sequence(asset, clip=clip, fps=runner.fps)
  seq = seq if frames is None else seq.window(0, frames)
  view = demo.demo_view(demo.VIEW_SEED, runner.views)
  video_frames, _ = demo.render_input_video(seq, size, view)
  first = seq.vertices[0].astype(np.float64)
  return runner, seq, view, video_frames, float(np.linalg.norm(first.max(axis=0) - first.min(axis=0)))


def error_columns(fitted_TxVx3, model_TxVx3, truth_TxVx3, diagonal: float) -> dict[str, float]:
  """The three errors the demo prints, in % of the box diagonal: the model alone, the fitted result, the static
  mesh (the truth's frame 0 held)."""
  static = np.broadcast_to(truth_TxVx3[:1], truth_TxVx3.shape)
  return {"model_error_percent": demo.mean_error_percent(model_TxVx3, truth_TxVx3, diagonal),
          "fitted_error_percent": demo.mean_error_percent(fitted_TxVx3, truth_TxVx3, diagonal),
          "static_error_percent": demo.mean_error_percent(static, truth_TxVx3, diagonal)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--levels", default="0,1,2,3")
  p.add_argument("--caps", default=f"{FitSettings().max_vertices}:{FitSettings().proxy_vertices}")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--asset", default=demo.EXAMPLE)
  p.add_argument("--clip", default=demo.CLIP)
  p.add_argument("--frames", type=int, default=demo.MAX_FRAMES)
  p.add_argument("--out", default="experiments/results/fit_density")
  args = p.parse_args(argv)
  articulation = ArticulationSettings()
  for item in args.set:
    field, value = item.split("=", 1)
    articulation = dataclasses.replace(articulation, **{field: type(getattr(articulation, field))(value)})
  runner, seq, view, frames, diagonal = rendered_clip(args.asset, args.clip, args.frames, demo.VIDEO_SIZE)
  rows = []
  with tempfile.TemporaryDirectory(prefix="fit_density.") as tmp:
    video_path = os.path.join(tmp, "input.mp4")
    video_io.write_mp4(video_path, frames, runner.fps)
    for level, caps in ((int(x), c) for x in args.levels.split(",") for c in args.caps.split(",")):
      cap, proxy_size = (int(n) for n in caps.split(":"))
      # What `infer.run` fits with.
      infer.FitSettings = functools.partial(FitSettings, max_vertices=cap, proxy_vertices=proxy_size,
                                            articulation=articulation)
      truth, faces = subdivided(seq.vertices, seq.faces, level)
      mesh_path = os.path.join(tmp, f"mesh_{level}.ply")
      trimesh.Trimesh(truth[0], faces, process=False).export(mesh_path)
      out_dir = os.path.join(tmp, f"out_{level}_{cap}_{proxy_size}")
      clock = time.perf_counter()
      report = infer.run(mesh_path, video_path, out_dir, runner=runner, formats=("npz",), log=lambda _: None)
      seconds = time.perf_counter() - clock
      with np.load(os.path.join(out_dir, "animation.npz")) as z:
        fitted, model, iou = z["vertices"], z["model_vertices"], z["fit_iou"]
      row = {"level": level, "max_vertices": cap, "proxy_vertices": proxy_size, "vertices": int(truth.shape[1]),
             "faces": int(len(faces)),
             "welded_vertices": int(len(np.unique(np.round(truth[0] / (1e-6 * diagonal)), axis=0))),
             **error_columns(fitted, model, truth, diagonal),
             "choice": report["fit"]["choice"], "camera_iou": report["fit"]["camera_iou"],
             "mean_fit_iou": float(np.mean(iou)), "fit_seconds": report["fit"]["seconds"],
             "command_seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
      rows.append(row)
      print(f"level {level}, proxy of {proxy_size} above {cap}: {row['vertices']} vertices "
            f"({row['welded_vertices']} welded), {row['faces']} faces: "
            f"model {row['model_error_percent']:.2f}%, fitted {row['fitted_error_percent']:.2f}%, static "
            f"{row['static_error_percent']:.2f}% ({row['choice']}, IoU {row['mean_fit_iou']:.3f}), "
            f"{seconds:.1f} s, peak {row['peak_rss_mb']:.0f} MB", flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": shlex.join(["python", "experiments/bench/fit_density.py", *(argv or sys.argv[1:])]),
       "asset": os.path.basename(args.asset), "clip": args.clip, "frames": int(seq.num_frames),
       "view": {"azimuth_deg": view[0], "elevation_deg": view[1]}, "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
