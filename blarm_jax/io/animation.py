"""`Animation`, a rigged animation of a static mesh in the mesh's own coordinates, and `export_all`, which writes it
in every output format of inference.

The model runner makes an Animation (`runner.Runner.predict`); anything that improves one (a fit to the video)
takes one and returns one; `export_all` writes one. Files, each written atomically:
- `animation.npz`: `rotations (T,J,3,3)`, `translations (T,J,3)` (component 0 the root), `weights (V,J-1)`,
  `vertices (T,V,3)`, `faces`, `fps`, plus `window_starts (W,)`, `window_weights (W,V,J-1)`,
  `normalization_center (3,)` and `normalization_scale ()` (the unit-box transform of the input mesh).
- `animated_morph.glb`: one morph target per frame: the vertices exactly at key times.
- `mesh_00.glb`, ...: one static mesh per frame (ActionBench's layout).
- `animated_skinned.glb`: a real rig with the animation's weights (top-k influences per vertex). Its bones are the
  animation's transforms; in frames after the first window they are refitted by least squares to the vertices
  (`refit_bone_transforms`) wherever that fits better. Its reported error is the top-k error against the exact
  blend of its bones plus, after the first window, the refit error against the vertices.
- `preview.mp4` (H.264): the input frames | the animated mesh in its own appearance | the mesh colored by its
  dominant component (`render.preview`).
- `viewer.html`: the input frames and `animated_skinned.glb` side by side in a browser (`io.viewer`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from typing import Any, Callable

import numpy as np

from blarm_jax import geometry
from blarm_jax.io import export, video as video_io
from blarm_jax.io.inputs import MeshInput
from blarm_jax.geometry import unit_box_transform
from blarm_jax.io.rig_export import write_rig_glb
from blarm_jax.io.viewer import write_viewer
from blarm_jax.render.preview import DEFAULT_PREVIEW_VIEW, component_palette, outline_overlay, render_preview
from blarm_jax.timings import Timings

FORMATS = ("skinned", "morph", "frames", "npz", "preview", "viewer")


@dataclasses.dataclass
class Animation:
  """A rigged animation of a static mesh over a whole video, in the input mesh's coordinates.

  Blending `rotations`/`translations` with `weights` by root-relative LBS gives `vertices` exactly over the first
  window, and approximately after it (each window has its own weights, `window_weights`; `runner` explains).
  """

  vertices: np.ndarray  # (T, V, 3) float32
  rotations: np.ndarray  # (T, J, 3, 3) root-relative transforms, component 0 the root
  translations: np.ndarray  # (T, J, 3)
  weights: np.ndarray  # (V, J-1) float32, the first window's
  window_starts: np.ndarray  # (W,) int64, the first frame of each window
  window_weights: np.ndarray  # (W, V, J-1) float32
  fps: float

  @property
  def num_frames(self) -> int:
    return int(self.vertices.shape[0])


def skinned_bones(anim: Animation, rest_Vx3: np.ndarray) -> tuple[tuple, tuple, np.ndarray]:
  """Root and world bones (T) of the skinned export for the animation's weights, and the per-frame refit error.

  Frames of the first window use the animation's transforms (exact). Later frames take those or a least-squares
  refit to the vertices, whichever blends closer to them.
  """
  (root_rot, root_trans), (world_rot, world_trans) = geometry.world_from_relative(anim.rotations, anim.translations)
  world_rot, world_trans = world_rot.copy(), world_trans.copy()
  rest = np.asarray(rest_Vx3, np.float64)

  def frame_errors(rot, trans, frames):
    blended = geometry.blend_world(rot, trans, anim.weights, rest)
    return np.linalg.norm(blended - anim.vertices[frames], axis=-1).max(axis=1)

  num_t = anim.num_frames
  first_end = min(num_t, int(anim.window_starts[1]) + 1) if len(anim.window_starts) > 1 else num_t
  errors_T = np.zeros(num_t)
  errors_T[:first_end] = frame_errors(world_rot[:first_end], world_trans[:first_end], slice(0, first_end))
  if first_end < num_t:
    later = slice(first_end, num_t)
    composed_err = frame_errors(world_rot[later], world_trans[later], later)
    refit_rot, refit_trans = geometry.refit_bone_transforms(rest, anim.weights, anim.vertices[later])
    refit_err = frame_errors(refit_rot, refit_trans, later)
    better = refit_err < composed_err
    idx = np.arange(first_end, num_t)[better]
    world_rot[idx], world_trans[idx] = refit_rot[better], refit_trans[better]
    errors_T[later] = np.where(better, refit_err, composed_err)
  return (root_rot, root_trans), (world_rot, world_trans), errors_T


def export_all(folder: str, anim: Animation, mesh: MeshInput, formats: Sequence[str], *,
               input_frames: np.ndarray | None = None, max_influences: int = 4, preview_size: int = 256,
               preview_view: tuple[float, float] = DEFAULT_PREVIEW_VIEW, timings: Timings | None = None,
               npz_extra: dict[str, np.ndarray] | None = None, silhouettes: np.ndarray | None = None,
               silhouette_iou: Sequence[float] | None = None, rig: str = "flat",
               log: Callable[[str], None] = print) -> dict[str, Any]:
  """Writes the requested `FORMATS` of `anim` (on `mesh`'s faces and appearance) into `folder`; returns what was
  written and the skinned export's errors. The preview and the viewer need `input_frames` (T', H, W, 3) uint8.

  `npz_extra` adds arrays to `animation.npz`; `silhouettes` (T, H, W) bool, the animation's outline in each input
  frame (from a fit to the video), is drawn over the preview's frames and shown by the viewer with
  `silhouette_iou` (T,). `rig` "tree" writes the skinned GLB's bones at the joints, in a hierarchy
  (`blarm_jax.rig`); "flat" one bone per component."""
  unknown = [f for f in formats if f not in FORMATS]
  if unknown:
    raise ValueError(f"unknown formats {unknown} (choose from {FORMATS})")
  if ("preview" in formats or "viewer" in formats) and input_frames is None:
    raise ValueError("the preview and the viewer need the input frames")
  timings = Timings() if timings is None else timings
  appearance = dict(vertex_colors=mesh.vertex_colors, uv=mesh.uv, texture=mesh.texture)
  written: dict[str, Any] = {}
  lo, hi = anim.vertices.reshape(-1, 3).min(axis=0), anim.vertices.reshape(-1, 3).max(axis=0)
  diagonal = float(np.linalg.norm(hi.astype(np.float64) - lo))
  center_3, scale = unit_box_transform(mesh.verts)

  def timed(name: str, fn: Callable[[], Any]) -> Any:
    with timings(f"export_{name}"):
      return fn()

  if "npz" in formats:
    path = os.path.join(folder, "animation.npz")
    timed("npz", lambda: export.write_animation_npz(
        path, anim.rotations.astype(np.float32), anim.translations.astype(np.float32), anim.weights,
        anim.vertices, mesh.faces, anim.fps, window_starts=anim.window_starts, window_weights=anim.window_weights,
        normalization_center=np.asarray(center_3, np.float32), normalization_scale=np.float64(scale),
        **(npz_extra or {})))
    written["npz"] = "animation.npz"
  if "morph" in formats:
    timed("morph", lambda: export.write_morph_glb(os.path.join(folder, "animated_morph.glb"), anim.vertices,
                                                  mesh.faces, anim.fps, name="blarm", **appearance))
    written["morph"] = "animated_morph.glb"
  if "frames" in formats:
    paths = timed("frames", lambda: export.write_frame_meshes(folder, anim.vertices, mesh.faces, **appearance))
    written["frames"] = {"count": len(paths), "first": os.path.basename(paths[0]),
                         "last": os.path.basename(paths[-1])}
  if "skinned" in formats:
    def skinned():
      (root_rot, root_trans), (world_rot, world_trans), errors_T = skinned_bones(anim, mesh.verts)
      if rig == "tree":  # bones at the joints, in a hierarchy (blarm_jax.rig); "flat": one bone per component
        return write_rig_glb(os.path.join(folder, "animated_skinned.glb"), mesh.verts, mesh.faces, anim.weights,
                             world_rot, world_trans, anim.fps, max_influences=max_influences, name="blarm",
                             **appearance)[0], errors_T
      report = export.write_skinned_glb(
          os.path.join(folder, "animated_skinned.glb"), mesh.verts, mesh.faces, anim.weights, world_rot,
          world_trans, anim.fps, max_influences=max_influences, root_rot_Tx3x3=root_rot,
          root_trans_Tx3=root_trans, name="blarm", **appearance)
      return report, errors_T
    report, errors_T = timed("skinned", skinned)
    refit = float(errors_T.max())
    written["skinned"] = "animated_skinned.glb"
    written["skinned_report"] = {
        "bones": report.num_bones, "max_influences": report.max_influences,
        "topk_max_error": report.topk_max_error, "topk_relative_error": report.relative_error,
        "refit_max_error": refit, "refit_relative_error": refit / diagonal if diagonal > 0 else refit,
        "max_error_bound": report.topk_max_error + refit, "bbox_diagonal": diagonal}
    log(f"animated_skinned.glb: {report.num_bones} bones, {report.max_influences} influences per vertex; "
        f"max vertex error of the top-{report.max_influences} rig vs exact blending {report.topk_max_error:.3g} "
        f"({100 * report.relative_error:.3g}% of the diagonal of the animation's bounding box over all frames)")
    if len(anim.window_starts) > 1:
      log(f"animated_skinned.glb: one weight set for {len(anim.window_starts)} windows; max distance of the "
          f"rig's exact blend from the predicted vertices {refit:.3g} ({100 * refit / max(diagonal, 1e-30):.3g}%)")
  if "preview" in formats:
    def preview():
      shown = input_frames if silhouettes is None else outline_overlay(input_frames, silhouettes)
      frames = render_preview(anim.vertices, mesh.faces, anim.weights, shown, preview_size, preview_view,
                              center_3=center_3, scale=scale, **appearance)
      video_io.write_mp4(os.path.join(folder, "preview.mp4"), frames, anim.fps)
    timed("preview", preview)
    written["preview"] = "preview.mp4"
  if "viewer" in formats:  # after the skinned GLB, which the page shows
    palette_Kx3 = component_palette(anim.weights.shape[1])
    written["viewer"] = timed("viewer", lambda: write_viewer(
        folder, input_frames, anim.weights, palette_Kx3, fps=anim.fps, fit_masks_TxHxW=silhouettes,
        fit_iou_T=None if silhouette_iou is None else [float(v) for v in silhouette_iou]))
  return written
