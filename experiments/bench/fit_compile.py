"""How much of a fit is compilation, for meshes seen for the first time in one process.

Fits four 16-frame windows at 256 px one after another in one process, each a new mesh, as the benchmark does: the
bundled Fox's "Walk" (290 welded vertices) and synthetic test objects 2000004, 2000006 and 2000009 (2,254, 2,262
and 2,240: sizes that `fit.xla.bucket` pads alike). For each: the fit's seconds and the seconds XLA spent
compiling (`/jax/core/compile/backend_compile_duration`, summed over the programs compiled during it). The
persistent compilation cache is off, so this is what one process pays. The model's prediction is the start and
the camera is estimated, as `python -m blarm_jax.infer` runs it.

  .venv/bin/python experiments/bench/fit_compile.py [--set FIELD=VALUE ...] [--out fit_compile.json]

writes experiments/results/fit_compile.json; `--set`: a field of `fit.stage.FitSettings` changed for every fit
(e.g. `--set second_start=static`).
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time

from jax import monitoring

from blarm_jax import demo
from blarm_jax.data import synthetic
from blarm_jax.data.sequence import load_sequence
from blarm_jax.fit.stage import fit_animation
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner
# This folder: the same windows, rendered the same way.
from fit_speed import fit_settings, rendered_window, save_results

SIZE = 256
FRAMES = 16
WINDOWS = ("fox_walk", "synthetic_2000004", "synthetic_2000006", "synthetic_2000009")

_compile = collections.Counter()


def _listen(event: str, seconds: float, **_) -> None:
  if event == "/jax/core/compile/backend_compile_duration":
    _compile["seconds"] += seconds
    _compile["programs"] += 1


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--out", default="fit_compile.json")
  args = p.parse_args(argv)
  settings = fit_settings(args.set)
  monitoring.register_event_duration_secs_listener(_listen)
  runner = Runner.from_checkpoint(None)
  renderer = Renderer(SIZE, SIZE)
  results = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "size": SIZE, "frames": FRAMES,
             "windows": {}}
  for name in WINDOWS:
    if name == "fox_walk":
      seq = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps).window(0, FRAMES)
    else:
      seq = synthetic.generate(int(name.split("_")[1]), num_frames=FRAMES, fps=runner.fps)
    seq, frames, anim = rendered_window(seq, runner, renderer)
    _compile.clear()
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    result = fit_animation(seq.vertices[0], seq.faces, frames, None, anim.rotations, anim.translations, anim.weights,
                           views=runner.views, settings=settings)
    entry = {"vertices": int(seq.vertices.shape[1]), "seconds": round(time.perf_counter() - t0, 2),
             "compile_seconds": round(_compile["seconds"], 2), "programs_compiled": _compile["programs"],
             "stages": {k: round(v, 2) for k, v in result.seconds.items()}, "load_average": round(load, 2)}
    results["windows"][name] = entry
    print(f"{name}: {entry}", flush=True)
  save_results(results, args.out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
