"""How far do the tracks hold the fit back? The fit with its tracks replaced by the truth's.

  python experiments/track_bound.py [--synthetic 12] [--only UIDS] [--tracks NAME,NAME]
      [--set FIELD=VALUE ...] [--out experiments/results/track_bound]
  (`--set`: a field of `fit.articulate.ArticulationSettings`, e.g. `--set prior_weight=10`; `--tracks`: some of
  the variants below, by name)

The windows, videos, model predictions and cameras are the benchmark's (as in `experiments/fit_choice.py`), the
camera the true one. Each window is fitted (`fit.stage.fit_animation`, the model's prediction as the stage takes
it) once per variant of the tracks:
- "plain": the stage's own (chained DIS and Lucas-Kanade from frame 0, `fit.rigid.advect`);
- "truth in the articulation": the rigid tracking on its own tracks, then every track seeded in frame 0 put at
  its surface point's true projection in every frame, alive wherever the true animation shows that point (what
  the turns and the articulation read): the bound of better tracks;
- "truth everywhere": the same from the start, so the rigid tracking reads them too;
- "appearance-checked": the stage's own, each also killed where its 11-pixel patch differs from the patch where it
  was seeded by more than 12 grey levels on average (one Lucas-Kanade step's residual: a drift check against the
  seed, not the previous frame).
Printed and saved per window and variant: the kept candidate and every candidate's mean vertex L2 in the unit box
of frame 0, and, for the stage's own tracks (those of the "plain" run), how far the frame-0 tracks lie from their
true projections (median and 90th percentile over the live ones, per 256 px of image height, in the last frame and
over all frames).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys

import cv2
import numpy as np

from blarm_jax.eval import fit_methods
from blarm_jax.fit import observe, rigid, stage, weld
from blarm_jax.render.face_ids import render_face_ids

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fit_windows import by_group, fit_windows, replaced, write_results  # noqa: E402

VARIANTS = ("plain", "truth in the articulation", "truth everywhere", "appearance-checked")
PATCH_TOLERANCE = 12.0  # grey levels, mean absolute over the patch


class Truth:
  """The window's true surface: where each (face, barycentrics) point projects in each frame, and whether it is seen."""

  def __init__(self, win):
    self.camera = win.camera
    welded = weld.weld(win.norm[0].astype(np.float64), win.faces)
    self.faces = welded.faces
    self.verts = np.stack([welded.average(frame.astype(np.float64)) for frame in win.norm])
    num_t = len(self.verts)
    self.face_ids, self.bary = render_face_ids(self.verts.astype(np.float32), self.faces,
                                               [win.camera.render_camera()] * num_t, win.camera.width,
                                               win.camera.height)
    self.grey = observe.grey_frames(win.frames)

  def frame_of(self, grey_HxW: np.ndarray) -> int:
    return next(t for t, g in enumerate(self.grey) if np.array_equal(g, grey_HxW))

  def pixels(self, t: int, face_N: np.ndarray, bary_Nx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    points = rigid.surface_points(self.verts[t], self.faces, face_N, bary_Nx3)
    pix = self.camera.render_camera().project(points, self.camera.width, self.camera.height)[0].astype(np.float32)
    seen = rigid.visible(face_N, bary_Nx3, self.verts[t], self.faces, self.camera, self.face_ids[t], self.bary[t])
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < self.camera.width) & (pix[:, 1] >= 0) & (pix[:, 1] < self.camera.height)
    return pix, seen & inside


def with_true_tracks(track: rigid.RigidTrack, truth: Truth) -> rigid.RigidTrack:
  """`track` with every track seeded in frame 0 at its true projection in every frame, alive where it is seen."""
  first = np.nonzero(track.track_born == 0)[0]
  for t in range(len(track.track_pixels)):
    pix, seen = truth.pixels(t, track.tracks.face[first], track.tracks.bary[first])
    track.track_pixels[t, first], track.track_alive[t, first] = pix, seen
  return track


@contextlib.contextmanager
def tracks_of(variant: str, truth: Truth):
  """`fit.rigid`'s tracking with the variant's tracks, for the duration."""
  advect, track_rigid = rigid.advect, rigid.track_rigid
  seeded: dict = {}  # (face, barycentrics) -> (frame, pixel) where each track was seeded

  def true_advect(tracks, flow, valid, grey_from=None, grey_to=None, fb_tolerance_px=1.0):
    pix, seen = truth.pixels(truth.frame_of(grey_to), tracks.face, tracks.bary)
    return dataclasses.replace(tracks, pixels=pix, alive=tracks.alive & seen)

  def checked_advect(tracks, flow, valid, grey_from=None, grey_to=None, fb_tolerance_px=1.0):
    t = truth.frame_of(grey_to)
    keys = [(int(f), b.tobytes()) for f, b in zip(tracks.face, tracks.bary)]
    for key, pixel in zip(keys, tracks.pixels):
      seeded.setdefault(key, (t - 1, pixel.copy()))
    moved = advect(tracks, flow, valid, grey_from, grey_to, fb_tolerance_px)
    live = np.nonzero(moved.alive)[0]
    for frame in {seeded[keys[i]][0] for i in live}:
      idx = np.array([i for i in live if seeded[keys[i]][0] == frame])
      start = np.stack([seeded[keys[i]][1] for i in idx]) - 0.5
      _, _, residual = cv2.calcOpticalFlowPyrLK(
          truth.grey[frame], grey_to, start.astype(np.float32).reshape(-1, 1, 2),
          (moved.pixels[idx] - 0.5).astype(np.float32).reshape(-1, 1, 2), winSize=(11, 11), maxLevel=0,
          criteria=(cv2.TERM_CRITERIA_COUNT, 1, 0.01), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
      moved.alive[idx[residual[:, 0] > PATCH_TOLERANCE]] = False
    return moved

  recorded = []  # the rigid tracking's result, as the tracking made it

  def recording(*args, **kwargs):
    track = track_rigid(*args, **kwargs)
    recorded.append(dataclasses.replace(track, track_pixels=track.track_pixels.copy(),
                                        track_alive=track.track_alive.copy()))
    return with_true_tracks(track, truth) if variant == "truth in the articulation" else track

  if variant == "truth everywhere":
    rigid.advect = true_advect
  elif variant == "appearance-checked":
    rigid.advect = checked_advect
  rigid.track_rigid = recording
  try:
    yield recorded
  finally:
    rigid.advect, rigid.track_rigid = advect, track_rigid


def track_error(track: rigid.RigidTrack, truth: Truth) -> dict:
  """How far a tracking's frame-0 tracks lie from their true projections (px per 256 of image height)."""
  first = np.nonzero(track.track_born == 0)[0]
  per_frame = []
  for t in range(1, len(track.track_pixels)):
    alive = track.track_alive[t, first]
    pix, _ = truth.pixels(t, track.tracks.face[first][alive], track.tracks.bary[first][alive])
    per_frame.append(np.linalg.norm(track.track_pixels[t, first][alive] - pix, axis=-1) * 256.0
                     / truth.camera.height)
  every = np.concatenate(per_frame)
  last = per_frame[-1]

  def stat(values, q):  # None where no track is left
    return float(np.percentile(values, q)) if len(values) else None
  return {"alive_last": int(len(last)), "median_last": stat(last, 50), "p90_last": stat(last, 90),
          "median": stat(every, 50), "p90": stat(every, 90)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--gltf-dir", default="../shared/data/gltf")
  p.add_argument("--synthetic", type=int, default=12)
  p.add_argument("--only", default=None, help="comma-separated window uids")
  p.add_argument("--tracks", default=",".join(VARIANTS), help=f"comma-separated, of: {', '.join(VARIANTS)}")
  p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
  p.add_argument("--out", default="experiments/results/track_bound")
  args = p.parse_args(argv)
  variants = args.tracks.split(",")
  unknown = sorted(set(variants) - set(VARIANTS))
  if unknown:
    p.error(f"unknown track variant(s) {', '.join(unknown)}: choose from {', '.join(VARIANTS)}")
  base = fit_methods.fit_settings(False)
  settings = dataclasses.replace(base, articulation=replaced(base.articulation, args.set))
  rows: dict[str, dict] = {}
  for win in fit_windows(args.gltf_dir, args.synthetic, args.only):
    truth = Truth(win)
    pred = win.prediction
    row = {}
    for variant in variants:
      with tracks_of(variant, truth) as recorded:
        fitted = stage.fit_animation(win.norm[0], win.faces, win.frames, win.masks, pred.rotations,
                                     pred.translations, pred.weights, camera=win.camera, views=win.views,
                                     keep_candidates=True, settings=settings)
      l2 = {name: float(np.linalg.norm(fitted.candidate_vertices(name) - win.norm, axis=-1).mean())
            for name in fitted.costs}
      row[variant] = {"choice": fitted.choice, "kept_l2": l2[fitted.choice], "vertex_l2": l2}
      if variant == "plain":  # the stage's own tracks, from its own run
        row["track_error"] = track_error(recorded[0], truth)
    rows[win.uid] = row
    err = row.get("track_error")
    print(f"{win.uid}: "
          + ("" if err is None else f"tracks off by {err['median']:.2f} px (p90 {err['p90']:.2f}, "
             f"{err['alive_last']} alive in the last frame); ")
          + "; ".join(f"{v} {row[v]['kept_l2']:.4f} ({row[v]['choice']})" for v in variants), flush=True)
  summary = {}
  for group, picked in by_group(rows):
    summary[group] = {v: float(np.mean([r[v]["kept_l2"] for r in picked])) for v in variants}
    if "plain" in variants:
      summary[group].update({f"track error {k}": float(np.mean([r["track_error"][k] for r in picked
                                                                 if r["track_error"][k] is not None]))
                             for k in ("median", "p90")})
    summary[group]["windows"] = len(picked)
    print(f"{group}: " + ", ".join(f"{k} {v:.4f}" for k, v in summary[group].items()))
  write_results(args.out, "experiments/track_bound.py", argv, rows, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
