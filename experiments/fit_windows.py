"""The benchmark's fit windows for the experiments that measure the fitting stage's parts, and what they share.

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
from blarm_jax.fit import articulate
from blarm_jax.fit.camera import FitCamera
from blarm_jax.geometry import blend_world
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


def fit_windows(gltf_dir: str, synthetic: int, only: str | None = None,
                synthetic_seed: int = benchmark.SYNTHETIC_TEST_SEED, real: bool = True,
                all_windows: bool = False) -> Iterator[FitWindow]:
  """Every window in the benchmark's order (`only`: comma-separated uids; `real`: the real clips too; `all_windows`:
  up to 4 windows of each clip, as the benchmark's `--all-windows`, not only the first)."""
  settings = benchmark.RunSettings(inputs=tuple(f"{gltf_dir}/{name}" for name in ASSETS) if real else (),
                                   synthetic=synthetic, synthetic_seed=synthetic_seed, fit=True,
                                   all_windows=all_windows)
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
  comma-separated numbers); FIELD.SUBFIELD=VALUE changes a field of a nested settings object."""
  def value(field, text):
    kind = type(getattr(defaults, field))
    return tuple(float(x) for x in text.split(",")) if kind is tuple else kind(text)
  for item in items:
    key, text = item.split("=", 1)
    field, _, rest = key.partition(".")
    defaults = dataclasses.replace(defaults, **{field: replaced(getattr(defaults, field), [f"{rest}={text}"]) if rest
                                                else value(field, text)})
  return defaults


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


def split(verts_TxVx3, truth_TxVx3, rot_3x3) -> dict:
  """An animation's offset from the truth in the camera's frame (`rot_3x3`, world to eye): the mean L2, the mean
  absolute offset across the line of sight (x, y) and along it (depth), the whole object's depth drift (the mean
  over vertices of the signed depth offset, per frame, its absolute value averaged over frames) and the L2 once
  that drift is taken out."""
  off = (np.asarray(verts_TxVx3, np.float64) - truth_TxVx3) @ rot_3x3.T  # in the camera's frame
  drift = off[..., 2].mean(axis=1, keepdims=True)
  steady = off.copy()
  steady[..., 2] -= drift
  return {"l2": float(np.linalg.norm(off, axis=-1).mean()), "across": float(np.abs(off[..., :2]).mean()),
          "depth": float(np.abs(off[..., 2]).mean()), "depth_drift": float(np.abs(drift).mean()),
          "l2_without_drift": float(np.linalg.norm(steady, axis=-1).mean())}


def first_frames(scene: dict, count: int) -> tuple:
  """The observations and the tracking of the first `count` frames of a scene: a dict with the fit's "welded"
  mesh, "camera", "obs" (`fit.observe.Observations`), "track" (`fit.rigid.RigidTrack`), articulation "settings"
  and what `fit.articulate.prepare` made of them ("prepared"), with the input's vertex of each face corner
  ("normal_groups", `fit.weld.normal_groups`) for the shading term's normals."""
  obs, track = scene["obs"], scene["track"]
  obs = dataclasses.replace(obs, frames=obs.frames[:count], grey=obs.grey[:count], masks=obs.masks[:count],
                            signed_distance=obs.signed_distance[:count], flow_forward=obs.flow_forward[:count - 1],
                            flow_valid=obs.flow_valid[:count - 1])
  track = dataclasses.replace(track, rotations=track.rotations[:count], translations=track.translations[:count],
                              costs=track.costs[:count], track_counts=track.track_counts[:count],
                              track_pixels=track.track_pixels[:count], track_alive=track.track_alive[:count])
  return obs, track


def sequential_articulation(scene: dict, weights_WxK: np.ndarray, pin_depth: bool = False) -> dict:
  """The articulation (`fit.articulate`, default settings) over frames 0..k for k = 1, 2, ..., T-1, each from the
  last one's result, the new frame's transforms carried on at the last frame's velocity (each component's world
  transform: X_k = D X_(k-1), D = X_(k-1) X_(k-2)^-1), from no motion, with these weights (of the welded mesh).

  Each round's closeness to its start holds it to the last round's result, so the whole object can drift along
  the line of sight, growing as it goes, which the image cannot see: scaled about the camera's centre a frame
  projects to the same pixels. So also the same result with each frame so scaled that its vertices' mean depth is
  the tracked rigid pose's. Returns both, welded, in the unit box. `pin_depth`: before each round, every frame's
  start is moved along the line of sight (every component by one translation) to the tracked pose's mean depth."""
  welded, camera = scene["welded"], scene["camera"]
  weights = np.asarray(weights_WxK, np.float64)
  weights = (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)
  rest = welded.verts.astype(np.float32)
  num_t, num_k = scene["obs"].frames.shape[0], weights.shape[1]
  rot, trans = np.broadcast_to(np.eye(3), (2, num_k, 3, 3)).copy(), np.zeros((2, num_k, 3))
  view = np.asarray(camera.view_4x4, np.float64)
  tracked = np.einsum("tij,vj->tvi", scene["track"].rotations, welded.verts) + scene["track"].translations[:, None]
  tracked_depth = (tracked @ view[:3, :3].T + view[:3, 3])[..., 2].mean(axis=1)
  for count in range(2, num_t + 1):
    if len(rot) < count:
      step_rot = np.einsum("kij,klj->kil", rot[-1], rot[-2])
      step_trans = trans[-1] - np.einsum("kij,kj->ki", step_rot, trans[-2])
      rot = np.concatenate([rot, np.einsum("kij,kjl->kil", step_rot, rot[-1])[None]])
      trans = np.concatenate([trans, (np.einsum("kij,kj->ki", step_rot, trans[-1]) + step_trans)[None]])
    if pin_depth:  # every frame's start moved along the line of sight to the tracked pose's mean depth
      start = blend_world(rot, trans, weights.astype(np.float64), welded.verts) @ view[:3, :3].T + view[:3, 3]
      shift = tracked_depth[:count] - start[..., 2].mean(axis=1)
      trans = trans + shift[:, None, None] * view[2, :3][None, None, :]
    obs, track = first_frames(scene, count)
    prepared = scene["prepared"] if count == num_t else articulate.prepare(
        rest, welded.faces, camera, obs, track, scene["settings"], normal_groups_Fx3=scene.get("normal_groups"))
    fit = articulate.articulate(rest, welded.faces, camera, obs, track, rot, trans, weights, scene["settings"],
                                prepared=prepared)
    rot, trans = fit.rotations, fit.translations
  eye = fit.vertices @ view[:3, :3].T + view[:3, 3]
  rescaled = (eye * (tracked_depth / eye[..., 2].mean(axis=1))[:, None, None] - view[:3, 3]) @ view[:3, :3]
  return {"as it ends": np.asarray(fit.vertices, np.float64), "its depth the tracked pose's": rescaled}
