"""`python -m blarm_jax.infer`: a static mesh + a video of the object moving -> animated mesh files.

  python -m blarm_jax.infer --mesh fox.glb --video fox.mp4 --out results/fox

`run` is the whole command:
1. Video (`io.inputs`): a video file or a frame folder, read one frame at a time and kept only between `--start`
   and `--end` (seconds), at the model's frame rate (nearest frame in time), with the longer side at most
   `fit.observe.MAX_SIDE` pixels (so a long or large video costs only what is kept); then cropped to a square:
   around the object where masks are known (RGBA frames, `--mask-dir`, or found where the frames differ from
   `--background`, a clean plate: `fit.observe.plate_mask`; the background becomes white, as in the training
   renders), else the centered square, unless the fit runs and the object it finds against a plain
   background (`fit.observe.find_masks`) is not framed by that square as the training renders frame it
   (`io.video.center_square_frames`): then around that object; resized to the model's `image_size`.
2. Mesh (`io.inputs`): any format `io.mesh.load_mesh` reads; its vertex order, coordinates and appearance are kept.
3. The model (`runner.Runner`): overlapping windows of the model's `max_frames`, each in the unit box of its
   canonical mesh, composed into one `Animation` in the input mesh's coordinates.
4. The fit (`fit.stage`, unless `--no-fit`): the video's frames at the model's rate (longer side at most
   `fit.observe.MAX_SIDE` pixels) decide the motion: the camera (`--camera` or estimated), the whole object
   tracked from frame 0, then every component and one weight set for the whole video; the model, no motion and
   the fits compete on image evidence alone. See docs/FITTING.md.
5. Outputs (`io.animation.export_all`): skinned GLB, morph-target GLB, one mesh per frame, `animation.npz`, a preview
   video, `viewer.html`, and `report.json` (the settings, the skinned export's errors and the seconds each stage
   took). The folder is staged beside OUT and renamed into place at the end (`io.atomic.staging_folder`), so a
   failure leaves nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any, Callable

import numpy as np

from blarm_jax import compile_cache
from blarm_jax.errors import UserError, run_cli
from blarm_jax.fit import observe
from blarm_jax.fit.camera import FOV_RANGE_DEG, read_camera
from blarm_jax.fit.stage import FitSettings, fit_animation
from blarm_jax.io import atomic, video as video_io
from blarm_jax.io.animation import FORMATS, Animation, export_all
from blarm_jax.io.inputs import background_for, load_input_mesh, model_frames, read_background, read_input_video
from blarm_jax.render.preview import DEFAULT_PREVIEW_VIEW
from blarm_jax.runner import Runner
from blarm_jax.timings import Timings


def parse_formats(text: str) -> tuple[str, ...]:
  names = [f.strip() for f in text.split(",") if f.strip()]
  unknown = [f for f in names if f not in FORMATS]
  if unknown or not names:
    problem = f"unknown format {unknown[0]!r}" if unknown else "no format given"
    raise UserError(f"--formats: {problem} (choose from {','.join(FORMATS)})")
  return tuple(f for f in FORMATS if f in names)


def run(mesh_path: str, video_path: str, out_dir: str, *, checkpoint: str | None = None,
        formats: Sequence[str] = FORMATS, fps: float | None = None, start: float | None = None, end: float | None = None,
        overwrite: bool = False, mask_dir: str | None = None, background: str | None = None,
        max_influences: int = 4, preview_size: int = 256,
        preview_view: tuple[float, float] = DEFAULT_PREVIEW_VIEW, runner: Runner | None = None,
        fit: bool = True, fit_steps: int | None = None, camera_path: str | None = None, fov: float | None = None,
        rig: str = "tree",
        log: Callable[[str], None] = print, progress: Callable[[str, int, int], None] | None = None
        ) -> dict[str, Any]:
  """The whole command: returns the report it also writes as `report.json`."""
  t_start, cpu_start = time.perf_counter(), time.process_time()
  timings = Timings()
  formats = tuple(f for f in FORMATS if f in formats)
  if not formats:
    raise UserError(f"no output format chosen (choose from {','.join(FORMATS)})")
  if max_influences not in (4, 8):
    raise UserError(f"--influences must be 4 or 8, got {max_influences}")
  if rig not in ("tree", "flat"):
    raise UserError(f"--rig must be tree or flat, got {rig!r}")
  if start is not None and end is not None and end < start:
    raise UserError(f"--end {end} lies before --start {start}")
  if fit_steps is not None and not 0 <= fit_steps <= 100_000:
    raise UserError(f"--fit-steps must lie in [0, 100000], got {fit_steps}")
  low, high = FOV_RANGE_DEG
  if fov is not None and not (math.isfinite(fov) and low <= fov <= high):
    raise UserError(f"--fov must lie in [{low:g}, {high:g}] degrees, got {fov}")
  if fov is not None and camera_path is not None:
    raise UserError("--fov and --camera both given: the camera file holds the field of view", camera_path)
  if background is not None and mask_dir is not None:
    raise UserError("--background and --mask-dir both given: each says where the object is; pass one", background)
  if background is not None and os.path.exists(background) and os.path.exists(video_path) and os.path.samefile(
      background, video_path):
    raise UserError("--background is the video itself; it must show the scene without the object (a frame or a "
                    "clip of it)", background)
  atomic.check_output_folder(os.path.abspath(out_dir), overwrite)
  camera = read_camera(camera_path) if (fit and camera_path is not None) else None
  plate = None if background is None else read_background(background, observe.MAX_SIDE)
  if runner is None:
    checkpoint_label = os.path.abspath(checkpoint) if checkpoint else "bundled"
  else:
    checkpoint_label = "given"
  with timings("mesh_load"):
    mesh = load_input_mesh(mesh_path)
  if runner is None:
    with timings("model_load"):
      runner = Runner.from_checkpoint(checkpoint)
  # A video too long to fit here is refused as soon as its frames pass what would fit.
  on_frames = observe.fit_memory_check(video_path, runner.fps) if fit else None
  with timings("video_decode"):
    video = read_input_video(video_path, fps=fps, start=start, end=end, mask_dir=mask_dir, out_fps=runner.fps,
                             max_side=observe.MAX_SIDE, on_frames=on_frames)
  with timings("video_preprocess"):
    # The fit finds the object against a plain background where no masks are given (`fit.observe.find_masks`,
    # here, so a background that is not plain stops the command before the model runs). Where the frame's centered
    # square does not frame that object as the training renders do (it cuts it, or the object is small in it), the
    # model's crop is centered on the object as with given masks (`experiments/model_crop.py`). Without the fit,
    # the model sees the frame's centered square.
    # Where the object's masks come from, for the report.
    mask_source = ("mask_dir" if mask_dir is not None else "alpha" if video.masks is not None
                   else "background" if plate is not None
                   else "border colours" if fit else None)
    shake_px = None  # with a clean plate: the largest motion of a frame's corner taken out
    if plate is not None:
      # A clean plate finds the object over any background; its masks then serve as given ones, and the frames
      # and masks are seen from the plate's view (a hand's shake taken out).
      if video.masks is not None:
        raise UserError("the frames' alpha channel already gives the object; --background is not needed",
                        video_path)
      frames_still, masks_still, shake_px = observe.stabilized_plate_masks(
          video.frames, background_for(plate, video, background), video_path)
      video = dataclasses.replace(video, frames=frames_still, masks=masks_still)
    masks = video.masks
    if masks is None and fit:
      masks = observe.find_masks(video.frames, video_path)
      framing = video if video_io.center_square_frames(masks) else dataclasses.replace(video, masks=masks)
    else:
      framing = video
    frames = model_frames(framing, runner.config.image_size)
  log(f"{len(frames)} frames at {runner.fps:g} fps (the video {video.input_size[1]}x{video.input_size[0]} at "
      f"{video.input_fps:.4g} fps), mesh of {len(mesh.verts)} "
      f"vertices and {len(mesh.faces)} faces")
  anim = runner.predict(frames, mesh.verts, mesh.faces, timings=timings, log=log)
  fitted, shown_frames, export_extra = None, frames, {}
  if fit:
    with timings("fit"):
      settings = FitSettings()
      if fit_steps is not None:
        settings = dataclasses.replace(settings, articulation=dataclasses.replace(settings.articulation,
                                                                                  steps=fit_steps))
      fitted = fit_animation(mesh.verts, mesh.faces, video.frames, masks, anim.rotations, anim.translations,
                             anim.weights, camera=camera, views=runner.views, settings=settings,
                             source=mask_dir or video_path, log=log, progress=progress, fov_deg=fov,
                             appearance={"vertex_colors": mesh.vertex_colors, "uv": mesh.uv, "texture": mesh.texture})
    model_anim = anim
    anim = Animation(vertices=fitted.vertices, rotations=fitted.rotations, translations=fitted.translations,
                     weights=fitted.weights, window_starts=np.zeros(1, np.int64), window_weights=fitted.weights[None],
                     fps=anim.fps)
    shown_frames = video.frames
    export_extra = dict(
        npz_extra={"camera_world_to_camera": fitted.camera.view_4x4.astype(np.float32),
                   "camera_fov_y_deg": np.float64(fitted.camera.fov_y_deg),
                   "camera_size": np.asarray([fitted.camera.width, fitted.camera.height], np.int64),
                   "model_vertices": model_anim.vertices, "model_weights": model_anim.weights,
                   "fit_iou_model": fitted.iou_model.astype(np.float32),
                   "fit_iou": fitted.iou_fitted.astype(np.float32), **fitted.arrays()},
        silhouettes=fitted.silhouettes, silhouette_iou=fitted.iou_fitted)
    log(f"fit: silhouette IoU {fitted.iou_model.mean():.3f} (model) -> {fitted.iou_fitted.mean():.3f} "
        f"('{fitted.choice}'), {timings.wall['fit']:.1f} s")
  with atomic.staging_folder(out_dir, overwrite) as folder:
    written = export_all(folder, anim, mesh, formats, input_frames=shown_frames, max_influences=max_influences,
                         preview_size=preview_size, preview_view=preview_view, timings=timings, log=log,
                         rig=rig, **export_extra)
    report = {
        "mesh": os.path.abspath(mesh_path), "video": os.path.abspath(video_path), "checkpoint": checkpoint_label,
        "num_frames": anim.num_frames, "fps": anim.fps, "input_fps": video.input_fps,
        "input_size": [int(video.input_size[1]), int(video.input_size[0])],
        "num_vertices": int(mesh.verts.shape[0]), "num_faces": int(mesh.faces.shape[0]),
        "num_components": int(anim.rotations.shape[1]), "window_starts": anim.window_starts.tolist(),
        "outputs": written, "masks": mask_source,
        "background_shake_px": None if shake_px is None else round(shake_px, 3),
        "fit": None if fitted is None else fitted.report(),
        "seconds": {k: round(v, 4) for k, v in timings.wall.items()},
        "cpu_seconds": {k: round(v, 4) for k, v in timings.cpu.items()},
    }
    report["seconds"]["total"] = round(time.perf_counter() - t_start, 4)
    report["cpu_seconds"]["total"] = round(time.process_time() - cpu_start, 4)
    atomic.write_text(os.path.join(folder, "report.json"), json.dumps(report, indent=1))
  for key in ("skinned", "morph", "npz", "preview", "viewer"):
    if key in written:
      log(f"wrote {os.path.join(out_dir, written[key])}")
  if "frames" in written:
    log(f"wrote {os.path.join(out_dir, written['frames']['first'])} .. {written['frames']['last']}")
  return report


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m blarm_jax.infer",
      description="Animate a static mesh from a video of the object moving: predicts rigid motion components and "
                  "skinning weights and writes the animated mesh.",
      epilog="Outputs in OUT: animated_skinned.glb (rigged), animated_morph.glb (one morph target per frame), "
             "mesh_00.glb... (one mesh per frame), animation.npz (transforms, weights, vertices), preview.mp4, "
             "viewer.html (a page to look at them in a browser), report.json. Errors print one line and exit with status 2; nothing is left half-written.")
  p.add_argument("--mesh", required=True, help="the static mesh to animate (.glb, .gltf, .obj or .ply); outputs "
                                                "keep its vertex order, coordinates, texture and colors")
  p.add_argument("--video", required=True, help="a video file (.mp4, .mov, .avi, .webm) or a folder of frame "
                                                 "images; RGBA frames are cropped to the object")
  p.add_argument("--out", required=True, help="output folder; must not exist or be empty unless --overwrite")
  p.add_argument("--checkpoint", default=None, help="model bundle folder or training workdir (default: the "
                                                     "bundled demo model)")
  p.add_argument("--formats", default=",".join(FORMATS), help="comma-separated outputs among "
                                                              f"{','.join(FORMATS)} (default: all)")
  p.add_argument("--fps", type=float, default=None, help="frame rate of the input: needed for frame folders "
                                                          "(default 24) and overrides a video file's own timing; "
                                                          "frames are resampled to the model's rate")
  p.add_argument("--start", type=float, default=None, help="first second of the video to use (default: 0)")
  p.add_argument("--end", type=float, default=None, help="last second of the video to use (default: its end)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing output folder (only once the new "
                                                          "one is complete)")
  p.add_argument("--mask-dir", default=None, help="folder of object masks, one image per video frame (white or "
                                                  "opaque = object): frames are cropped to the object and the "
                                                  "background is made white")
  p.add_argument("--background", default=None, help="an image of the scene without the object, from the video's "
                 "camera (still, or held by hand) at its frames' size (a clean plate), or a clip of it (the median "
                 "of its first frames): the object is found where the frames differ from it, over any background; "
                 "then as with --mask-dir")
  p.add_argument("--no-fit", action="store_true", help="skip the fitting stage: write the model's prediction "
                                                       "as it is")
  p.add_argument("--fit-steps", type=int, default=None, help="optimizer steps of each articulation of all frames "
                                                              f"(default {FitSettings().articulation.steps})")
  p.add_argument("--camera", default=None, help="camera file (JSON: fov_y_deg or fy, width, height, "
                                                "world_to_camera in the mesh's coordinates; see docs/FITTING.md); "
                                                "default: estimated from the first frame")
  p.add_argument("--fov", type=float, default=None, help="field of view of the video's camera across the frame's "
                 "shorter side, in degrees, for the camera estimated from the first frame (default 40)")
  p.add_argument("--influences", type=int, default=4, choices=(4, 8), help="bone influences per vertex in the "
                                                                           "skinned GLB (default 4)")
  p.add_argument("--rig", default="tree", choices=("tree", "flat"), help="bones of the skinned GLB: tree (default: "
                 "bones at the joints, in a hierarchy, only those that deform) or flat (one bone per component)")
  p.add_argument("--preview-size", type=int, default=256, help="side in pixels of each preview panel")
  p.add_argument("--preview-view", type=float, nargs=2, default=DEFAULT_PREVIEW_VIEW,
                 metavar=("AZIMUTH", "ELEVATION"), help="orbit camera of the preview, in degrees "
                                                        f"(default {DEFAULT_PREVIEW_VIEW[0]:g} "
                                                        f"{DEFAULT_PREVIEW_VIEW[1]:g})")
  return p


def progress_bar(stage: str, done: int, total: int, width: int = 30) -> None:
  """A one-line progress bar on the terminal (stderr), redrawn in place; a new line when a stage completes."""
  filled = int(width * done / max(total, 1))
  sys.stderr.write(f"\rfit: {stage:<12} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}")
  if done >= total:
    sys.stderr.write("\n")
  sys.stderr.flush()


def main(argv: Sequence[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  if args.preview_size < 16:
    raise UserError(f"--preview-size must be at least 16, got {args.preview_size}")
  run(args.mesh, args.video, args.out, checkpoint=args.checkpoint, formats=parse_formats(args.formats),
      fps=args.fps, start=args.start, end=args.end, overwrite=args.overwrite, mask_dir=args.mask_dir,
      background=args.background,
      max_influences=args.influences, preview_size=args.preview_size, preview_view=tuple(args.preview_view),
      fit=not args.no_fit, fit_steps=args.fit_steps, camera_path=args.camera, fov=args.fov, rig=args.rig,
      log=lambda line: print(line, file=sys.stderr), progress=progress_bar if sys.stderr.isatty() else None)
  return 0


if __name__ == "__main__":
  compile_cache.enable()
  run_cli(main)
