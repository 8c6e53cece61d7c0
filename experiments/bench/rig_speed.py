"""How long the skinned GLB's rig builder (`blarm_jax.rig.build_rig`) takes on a dense mesh, against older code.

The input is what `python -m blarm_jax.infer` gives the builder: the demo's example (the bundled Fox's "Walk", 18
frames rendered at 256 px from the demo's view) split 0, 1, ... times by midpoint subdivision (as
`experiments/bench/fit_density.py` does), run through `infer.run` (the bundled model, the fit on, the `npz` output
only); its fitted weights and its components' world motions are prepared as `io.rig_export.write_rig_glb` prepares
them. Each level's rig is then built `--repeats` times by the code of this checkout and, with `--against REV`, by
`blarm_jax/rig.py` of git revision REV (loaded from `git show`), interleaved, in one process; printed and saved:
the vertex count, each code's seconds (min and median), their ratio, the number of bones, and the largest
difference between the two rigs' weights and heads (the same rig: 0 up to rounding). Then the whole skinned
export (`write_rig_glb`, this checkout) once.

  .venv/bin/python experiments/bench/rig_speed.py [--levels 0,2,4] [--repeats 2] [--against e878ed7]
      [--out experiments/results/rig_speed]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np
import trimesh

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from blarm_jax import demo, geometry, infer, rig as rig_lib  # noqa: E402
from blarm_jax.io import atomic, rig_export, video as video_io  # noqa: E402
from fit_density import rendered_clip, subdivided  # noqa: E402


def rig_module_at(revision: str, folder: str):
  """`blarm_jax/rig.py` as it was at `revision`, imported as a module of its own."""
  source = subprocess.run(["git", "show", f"{revision}:blarm_jax/rig.py"], check=True, capture_output=True,
                          text=True).stdout
  path = os.path.join(folder, f"rig_{revision}.py")
  with open(path, "w") as f:
    f.write(source)
  spec = importlib.util.spec_from_file_location(f"rig_{revision}", path)
  module = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = module  # its dataclasses look their module up there
  spec.loader.exec_module(module)
  return module


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--levels", default="0,2,4")
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument("--against", default=None, help="a git revision whose rig builder to time beside this one")
  p.add_argument("--out", default="experiments/results/rig_speed")
  args = p.parse_args(argv)
  runner, seq, _, frames, _ = rendered_clip(demo.EXAMPLE, demo.CLIP, demo.MAX_FRAMES, demo.VIDEO_SIZE)
  rows = []
  with tempfile.TemporaryDirectory(prefix="rig_speed.") as tmp:
    codes = {"this checkout": rig_lib}
    if args.against:
      codes[args.against] = rig_module_at(args.against, tmp)
    video_path = os.path.join(tmp, "input.mp4")
    video_io.write_mp4(video_path, frames, runner.fps)
    for level in (int(x) for x in args.levels.split(",")):
      truth, faces = subdivided(seq.vertices[:1], seq.faces, level)
      mesh_path = os.path.join(tmp, f"mesh_{level}.ply")
      trimesh.Trimesh(truth[0], faces, process=False).export(mesh_path)
      out_dir = os.path.join(tmp, f"out_{level}")
      infer.run(mesh_path, video_path, out_dir, runner=runner, formats=("npz",), log=lambda _: None)
      with np.load(os.path.join(out_dir, "animation.npz")) as z:
        weights = z["weights"].astype(np.float64)
        _, (rot, trans) = geometry.world_from_relative(z["rotations"].astype(np.float64),
                                                       z["translations"].astype(np.float64))
      weights = weights / weights.sum(axis=1, keepdims=True)
      rot = rig_export.nearest_rotation(rot)
      rest = truth[0]
      seconds = {name: [] for name in codes}
      rigs = {}
      for _ in range(args.repeats):
        for name, module in codes.items():
          clock = time.perf_counter()
          rigs[name] = module.build_rig(rest, faces, weights, rot, trans)
          seconds[name].append(time.perf_counter() - clock)
      row = {"level": level, "vertices": int(len(rest)), "faces": int(len(faces)), "frames": int(rot.shape[0]),
             "components": int(weights.shape[1]), "bones": rigs["this checkout"].num_bones,
             "seconds": {name: {"min": min(s), "median": float(np.median(s)), "all": s}
                         for name, s in seconds.items()}}
      if args.against:
        mine, theirs = rigs["this checkout"], rigs[args.against]
        same_shape = mine.weights.shape == theirs.weights.shape
        row["ratio"] = min(seconds[args.against]) / min(seconds["this checkout"])
        row["same_tree"] = bool(same_shape and mine.parents.tolist() == theirs.parents.tolist())
        row["max_weight_difference"] = float(np.abs(mine.weights - theirs.weights).max()) if same_shape else None
        row["max_head_difference"] = float(np.abs(mine.heads - theirs.heads).max()) if same_shape else None
      clock = time.perf_counter()
      rig_export.write_rig_glb(os.path.join(tmp, f"skinned_{level}.glb"), rest.astype(np.float32), faces,
                               weights, rot, trans, runner.fps)
      row["export_seconds"] = time.perf_counter() - clock
      rows.append(row)
      timing = ", ".join(f"{name} {row['seconds'][name]['min']:.2f} s" for name in codes)
      extra = (f", {row['ratio']:.1f}x, same tree {row['same_tree']}, weights within "
               f"{row['max_weight_difference']:.1e}" if args.against else "")
      print(f"level {level}: {row['vertices']} vertices, {row['bones']} bones: {timing}{extra}; "
            f"the whole skinned export {row['export_seconds']:.2f} s", flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": shlex.join(["python", "experiments/bench/rig_speed.py", *(argv or sys.argv[1:])]),
       "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
