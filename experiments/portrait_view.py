"""The fit on a portrait video: the field of view an unknown camera is assumed to have.

The demo's input (the Fox's "Walk", rendered square at 256 px with a 40-degree field of view) is padded with its
white background to 256 x 448 (portrait: a camera of 40 degrees across its width, held upright) and to 448 x 256
(landscape: 40 degrees across its height), each written once as an mp4. `python -m blarm_jax.infer`'s code
(`infer.run`, the bundled model, the camera estimated) runs on each, and on the portrait video once more with
40 degrees vertically, how the fit assumed it before (given as `--fov`: the field of view across the width that
makes 40 degrees vertically). Printed and saved: the camera's frame-0 silhouette IoU, the field of view, the
choice, and the mean vertex error of the fitted result, the model alone and the static mesh (% of the bounding-box
diagonal, as the demo prints them).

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

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench"))
from fit_density import error_columns, rendered_clip  # noqa: E402

PAD = 96


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="experiments/results/portrait_view")
  args = p.parse_args(argv)
  runner, seq, view, frames, diagonal = rendered_clip(demo.EXAMPLE, demo.CLIP, demo.MAX_FRAMES, demo.VIDEO_SIZE)
  frames = np.asarray(frames)
  num_t, height, width, _ = frames.shape
  tall = np.full((num_t, height + 2 * PAD, width, 3), 255, np.uint8)
  tall[:, PAD:PAD + height] = frames
  wide = np.full((num_t, height, width + 2 * PAD, 3), 255, np.uint8)
  wide[:, :, PAD:PAD + width] = frames
  rows = []
  # 40 degrees vertically on the portrait frames, as a field of view across their shorter side (their width).
  vertical_40 = float(np.degrees(2 * np.arctan(np.tan(np.radians(fit_camera.DEFAULT_FOV_DEG) / 2) * width
                                               / (height + 2 * PAD))))
  with tempfile.TemporaryDirectory(prefix="portrait_view.") as tmp:
    mesh_path = os.path.join(tmp, "fox.glb")
    export.write_morph_glb(mesh_path, seq.vertices[:1], seq.faces, runner.fps, vertex_colors=seq.vertex_colors,
                           uv=seq.uv, texture=seq.texture, name="fox")
    videos = {}
    for name, clip in (("square", frames), ("portrait", tall), ("landscape", wide)):
      videos[name] = video_io.write_mp4(os.path.join(tmp, f"{name}.mp4"), clip, runner.fps)
    for name, assumed in (("square", "shorter side"), ("landscape", "shorter side"), ("portrait", "shorter side"),
                          ("portrait", "vertical")):
      out_dir = os.path.join(tmp, f"out_{name}_{assumed.replace(' ', '_')}")
      report = infer.run(mesh_path, videos[name], out_dir, runner=runner, formats=("npz",), log=lambda _: None,
                         fov=vertical_40 if assumed == "vertical" else None)
      with np.load(os.path.join(out_dir, "animation.npz")) as z:
        fitted, model, size = z["vertices"], z["model_vertices"], [int(s) for s in z["camera_size"]]
      row = {"video": name, "frame_size": size,
             "field_of_view_assumed": f"40 degrees, {assumed}",
             "fov_y_deg": report["fit"]["camera"]["fov_y_deg"], "camera_iou": report["fit"]["camera_iou"],
             "choice": report["fit"]["choice"],
             **error_columns(fitted, model, seq.vertices, diagonal)}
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
