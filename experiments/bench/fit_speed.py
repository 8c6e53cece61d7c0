"""Seconds of the fitting stage per 16-frame window, and where they go.

The input is a 16-frame window rendered at 256 px (the demo's size): the bundled Fox's "Walk" (1,728 vertices,
290 after welding) and a synthetic test object (seed 2000000), each with the bundled model's prediction as the
start and the camera estimated from the video, as `python -m blarm_jax.infer` runs it. Each runs twice: the
first includes compilation (`cold`), the second is the steady state (`warm`). Stages: observations (masks from
the plain background, DIS flow), camera (search + refinement), rigid tracking, the turns about the joints
(`search`), articulation (two starts), the articulation frame by frame (`sequential`), the choice and the
outputs. The load average is recorded: the cores are shared, so wall time depends on other load.

  .venv/bin/python experiments/bench/fit_speed.py [--also FIELD=VALUE ...] [--out fit_speed.json]

writes experiments/results/fit_speed.json. `--also`: each window is then fitted twice more with that field of
`fit.stage.FitSettings` changed (e.g. `--also second_start=static`, `--also articulation.num_near=0`), in the same
process: a comparison on the same cores at the same time (the first of the two compiles what the change needs)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from blarm_jax import demo
from blarm_jax.data import synthetic
from blarm_jax.data.sequence import load_sequence
from blarm_jax.fit.stage import FitSettings, fit_animation
from blarm_jax.io import atomic, video as video_io
from blarm_jax.render import camera as cam
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner

SIZE = 256
FRAMES = 16


def rendered_window(seq, runner: Runner, renderer: Renderer):
  """The normalized window, its frames rendered from the demo's viewpoint and the model's prediction from them."""
  seq = seq.normalized()
  view = demo.demo_view(demo.VIEW_SEED, runner.views)
  camera = cam.orbit(*view, cam.framing_distance(seq.vertices.reshape(-1, 3), *view, 40.0), fov_deg=40.0)
  frames, _ = renderer.render_sequence(seq.vertices, seq.faces, camera, vertex_colors=seq.vertex_colors, uv=seq.uv,
                                       texture=seq.texture)
  frames = np.asarray(frames)
  model_in = video_io.center_square_crop(frames, runner.config.image_size)
  return seq, frames, runner.predict(model_in, seq.vertices[0], seq.faces)


def save_results(results: dict, file_name: str) -> None:
  path = os.path.join("experiments", "results", file_name)
  atomic.write_text(path, json.dumps(results, indent=1))
  print(f"wrote {path}")


def fit_settings(items: list[str]) -> FitSettings:
  """The stage's settings with FIELD=VALUE items (`experiments/fit_windows.replaced`)."""
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  from fit_windows import replaced  # noqa: E402  (experiments/)
  return replaced(FitSettings(), items)


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--also", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--out", default="fit_speed.json")
  args = p.parse_args(argv)
  variants = {"cold": FitSettings(), "warm": FitSettings(),
              **{f"{when}, {item}": fit_settings([item]) for item in args.also for when in ("cold", "warm")}}
  runner = Runner.from_checkpoint(None)
  renderer = Renderer(SIZE, SIZE)
  windows = {"fox_walk": load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps).window(0, FRAMES),
             "synthetic_2000000": synthetic.generate(2000000, num_frames=FRAMES, fps=runner.fps)}
  results = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "size": SIZE, "frames": FRAMES,
             "runs": {}}
  for name, seq in windows.items():
    seq, frames, anim = rendered_window(seq, runner, renderer)
    for run, settings in variants.items():
      load = os.getloadavg()[0]
      t0, c0 = time.perf_counter(), time.process_time()
      result = fit_animation(seq.vertices[0], seq.faces, frames, None, anim.rotations, anim.translations,
                             anim.weights, views=runner.views, settings=settings)
      entry = {"seconds": round(time.perf_counter() - t0, 2), "cpu_seconds": round(time.process_time() - c0, 2),
               "stages": {k: round(v, 2) for k, v in result.seconds.items()}, "load_average": round(load, 2),
               "choice": result.choice}
      results["runs"][f"{name}/{run}"] = entry
      print(f"{name} {run}: {entry}", flush=True)
  save_results(results, args.out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
