"""The benchmark's fit windows for the experiments that measure the fitting stage's parts.

The windows, model predictions, videos and cameras of `python -m blarm_jax.eval run --fit` on the four real
assets and the synthetic test objects: the first window of each clip (16 frames), the model's prediction from its
own video at its size, the fit's video at `fit_methods.VIDEO_SIZE` pixels with the render's masks, and the true
camera.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from typing import Iterator

import numpy as np

from blarm_jax.eval import benchmark, fit_methods
from blarm_jax.fit.camera import FitCamera
from blarm_jax.io import atomic
from blarm_jax.render.renderer import Renderer

ASSETS = ("Fox.glb", "CesiumMan.glb", "RiggedFigure.glb", "greenman.glb")


@dataclasses.dataclass
class FitWindow:
  uid: str
  norm: np.ndarray  # (T, V, 3) float32, the unit box of frame 0
  faces: np.ndarray
  prediction: object  # the model's `runner.WindowPrediction` (root-relative transforms, unit box)
  frames: np.ndarray  # (T, S, S, 3) uint8
  masks: np.ndarray  # (T, S, S) bool
  camera: FitCamera  # the true one
  views: dict  # the model's band of views (the camera search's)


def fit_windows(gltf_dir: str, synthetic: int, only: str | None = None) -> Iterator[FitWindow]:
  """Every window in the benchmark's order (`only`: comma-separated uids)."""
  settings = benchmark.RunSettings(inputs=tuple(f"{gltf_dir}/{name}" for name in ASSETS), synthetic=synthetic,
                                   fit=True)
  model = benchmark._load_methods(settings, [])["model"]
  views = benchmark._model_views(settings, model)
  windows, _ = benchmark.collect_windows(settings.inputs, settings.synthetic, settings.synthetic_seed,
                                         num_frames=settings.num_frames, fps=settings.fps,
                                         all_windows=settings.all_windows, max_windows=settings.max_windows)
  small = Renderer(model.config.image_size, model.config.image_size)
  size = fit_methods.VIDEO_SIZE
  large = Renderer(size, size)
  for win in windows:
    if only and win.uid not in only.split(","):
      continue
    seq = win.sequence
    center, scale = benchmark._unit_box(seq.vertices[0])
    norm = ((seq.vertices.astype(np.float64) - center) * scale).astype(np.float32)
    model.predict(benchmark.render_window(win, model.config.image_size, settings.view_seed, small, views),
                  norm[0], seq.faces)
    view = fit_methods.window_camera(win.uid, norm, settings.view_seed, views)
    frames, coverage = large.render_sequence(norm, seq.faces, view, width=size, height=size)
    yield FitWindow(win.uid, norm, seq.faces, model.last_prediction, np.asarray(frames),
                    np.asarray(coverage) > 0.5, FitCamera(view.view_4x4, view.fov_deg, size, size), views)


def replaced(defaults, items):
  """`defaults` with FIELD=VALUE items, each value read as its field's type (an int stays an int; a tuple from
  comma-separated numbers)."""
  def value(field, text):
    kind = type(getattr(defaults, field))
    return tuple(float(x) for x in text.split(",")) if kind is tuple else kind(text)
  return dataclasses.replace(defaults, **{k: value(k, v) for k, v in (item.split("=", 1) for item in items)})


def by_group(rows: dict) -> Iterator[tuple[str, list]]:
  """("synthetic", rows of the synthetic windows) and ("real", those of the real clips), each where there are any;
  `rows` maps a window's uid to its row."""
  for group, synthetic_uid in (("synthetic", True), ("real", False)):
    picked = [row for uid, row in rows.items() if uid.startswith("synthetic") == synthetic_uid]
    if picked:
      yield group, picked


def write_results(out: str, script: str, argv, rows: dict, summary: dict) -> None:
  """`out`.json: the command that made it (`script` and its arguments), the rows per window and the summary."""
  atomic.write_text(out + ".json", json.dumps(
      {"command": shlex.join(["python", script, *(argv if argv is not None else sys.argv[1:])]),
       "windows": rows, "summary": summary}, indent=1))
