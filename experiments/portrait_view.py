"""The fit on a portrait video: the field of view an unknown camera is assumed to have.

The demo's input (the Fox's "Walk", rendered square at 256 px with a 40-degree field of view) is padded with its
white background to 256 x 448 (portrait: a camera of 40 degrees across its width, held upright) and to 448 x 256
(landscape: 40 degrees across its height), each written once as an mp4. `python -m blarm_jax.infer`'s code
(`infer.run`, the bundled model, the camera estimated) runs on each, and on the portrait video once more with
the field of view assumed vertically (`fit.camera.default_fov_y_deg` replaced by 40 degrees, how the fit assumed
it before). Printed and saved: the camera's frame-0 silhouette IoU, the field of view, the choice, and the mean
vertex error of the fitted result, the model alone and the static mesh (% of the bounding-box diagonal, as the demo
prints them).

  .venv/bin/python experiments/portrait_view.py [--out experiments/results/portrait_view]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile

import numpy as np

from blarm_jax import demo, infer
from blarm_jax.fit import camera as fit_camera
from blarm_jax.io import atomic, export, video as video_io
from blarm_jax.runner import Runner

PAD = 96


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="experiments/results/portrait_view")
  args = p.parse_args(argv)
  runner = Runner.from_checkpoint(None)
  seq = demo.load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=runner.fps).window(0, demo.MAX_FRAMES)
  view = demo.demo_view(demo.VIEW_SEED, runner.views)
  frames, _ = demo.render_input_video(seq, demo.VIDEO_SIZE, view)
  frames = np.asarray(frames)
  num_t, height, width, _ = frames.shape
  tall = np.full((num_t, height + 2 * PAD, width, 3), 255, np.uint8)
  tall[:, PAD:PAD + height] = frames
  wide = np.full((num_t, height, width + 2 * PAD, 3), 255, np.uint8)
  wide[:, :, PAD:PAD + width] = frames
  truth = seq.vertices
  diagonal = float(np.linalg.norm(truth[0].max(axis=0) - truth[0].min(axis=0)))
  static = np.broadcast_to(truth[:1], truth.shape)
  rows = []
  default = fit_camera.default_fov_y_deg
  with tempfile.TemporaryDirectory(prefix="portrait_view.") as tmp:
    mesh_path = os.path.join(tmp, "fox.glb")
    export.write_morph_glb(mesh_path, seq.vertices[:1], seq.faces, runner.fps, vertex_colors=seq.vertex_colors,
                           uv=seq.uv, texture=seq.texture, name="fox")
    videos = {}
    for name, clip in (("square", frames), ("portrait", tall), ("landscape", wide)):
      videos[name] = video_io.write_mp4(os.path.join(tmp, f"{name}.mp4"), clip, runner.fps)
    for name, assumed in (("square", "shorter side"), ("landscape", "shorter side"), ("portrait", "shorter side"),
                          ("portrait", "vertical")):
      if assumed == "vertical":
        fit_camera.default_fov_y_deg = lambda height, width: fit_camera.DEFAULT_FOV_DEG
      try:
        out_dir = os.path.join(tmp, f"out_{name}_{assumed.replace(' ', '_')}")
        report = infer.run(mesh_path, videos[name], out_dir, runner=runner, formats=("npz",), log=lambda _: None)
      finally:
        fit_camera.default_fov_y_deg = default
      with np.load(os.path.join(out_dir, "animation.npz")) as z:
        fitted, model, size = z["vertices"], z["model_vertices"], [int(s) for s in z["camera_size"]]
      row = {"video": name, "frame_size": size,
             "field_of_view_assumed": f"40 degrees, {assumed}",
             "fov_y_deg": report["fit"]["camera"]["fov_y_deg"], "camera_iou": report["fit"]["camera_iou"],
             "choice": report["fit"]["choice"],
             "fitted_error_percent": demo.mean_error_percent(fitted, truth, diagonal),
             "model_error_percent": demo.mean_error_percent(model, truth, diagonal),
             "static_error_percent": demo.mean_error_percent(static, truth, diagonal)}
      rows.append(row)
      print(f"{name} {row['frame_size'][0]}x{row['frame_size'][1]}, 40 degrees across the {assumed} "
            f"(vertical {row['fov_y_deg']:.1f}): camera IoU {row['camera_iou']:.3f}; fitted "
            f"{row['fitted_error_percent']:.2f}%, model {row['model_error_percent']:.2f}%, static "
            f"{row['static_error_percent']:.2f}% ({row['choice']})", flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": shlex.join(["python", "experiments/portrait_view.py", *(argv or sys.argv[1:])]),
       "view": {"azimuth_deg": view[0], "elevation_deg": view[1]}, "pad": PAD, "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
