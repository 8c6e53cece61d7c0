"""The inputs of inference, read and checked: the static mesh to animate and the video of the object moving, and the
video's frames as the model sees them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.io import mesh as mesh_io, video as video_io


@dataclasses.dataclass
class MeshInput:
  """A static mesh in its file's coordinates and vertex order, with its appearance."""

  verts: np.ndarray  # (V, 3) float32, input coordinates
  faces: np.ndarray  # (F, 3) int32
  vertex_colors: np.ndarray | None = None
  uv: np.ndarray | None = None
  texture: np.ndarray | None = None


def load_input_mesh(path: str) -> MeshInput:
  """The static mesh (glb/gltf/obj/ply, and what else `io.mesh.load_mesh` reads), vertex order kept."""
  verts, faces, extras = mesh_io.load_mesh(path)
  lo, hi = verts.min(axis=0), verts.max(axis=0)
  if not np.any(hi > lo):
    raise UserError("all vertices lie at one point", path)
  return MeshInput(verts=verts, faces=faces, **extras)


@dataclasses.dataclass
class VideoInput:
  frames: np.ndarray  # (T, H, W, 3) uint8, the chosen time range at the video's own rate
  masks: np.ndarray | None  # (T, H, W) bool object masks (from --mask-dir or the frames' alpha)
  fps: float
  source: str


def read_input_video(path: str, *, fps: float | None = None, start: float | None = None, end: float | None = None,
                     mask_dir: str | None = None) -> VideoInput:
  """The frames between `start` and `end` seconds (both included) and their object masks, if any."""
  if fps is not None and not (math.isfinite(fps) and fps > 0):
    raise UserError(f"--fps must be positive, got {fps}")
  frames, alpha, fps_in = video_io.read_frames_with_alpha(path, folder_fps=fps or video_io.DEFAULT_FOLDER_FPS)
  if fps is not None:
    fps_in = float(fps)
  masks = None
  if mask_dir is not None:
    masks = video_io.read_masks(mask_dir)
    if masks.shape[0] < frames.shape[0]:
      raise UserError(f"{masks.shape[0]} masks for {frames.shape[0]} video frames", mask_dir)
    masks = masks[:frames.shape[0]]
    if masks.shape[1:] != frames.shape[1:3]:
      raise UserError(f"masks are {masks.shape[2]}x{masks.shape[1]}, the video {frames.shape[2]}x{frames.shape[1]}",
                      mask_dir)
  elif alpha is not None and int(alpha.min()) < 255:
    masks = alpha > 127
  times_T = np.arange(frames.shape[0]) / fps_in
  keep = np.ones(frames.shape[0], bool)
  if start is not None:
    keep &= times_T >= start - 1e-9
  if end is not None:
    keep &= times_T <= end + 1e-9
  if not keep.any():
    raise UserError(f"no frames between --start {start} and --end {end} (the video lasts "
                    f"{(frames.shape[0] - 1) / fps_in:.3f} s)", path)
  if masks is not None:
    masks = masks[keep]
    if not masks.any():
      raise UserError("the object masks are empty in every frame", mask_dir or path)
  return VideoInput(frames=frames[keep], masks=masks, fps=fps_in, source=path)


def model_frames(video: VideoInput, size: int, fps: float) -> np.ndarray:
  """`(T', size, size, 3) uint8` at `fps` (nearest frame in time), cropped to the object where masks are known
  (white background, as the training renders) or else to the centered square."""
  index = video_io.resample_indices(video.frames.shape[0], video.fps, fps)
  frames = video.frames[index]
  if video.masks is not None:
    return video_io.crop_to_object(frames, video.masks[index], size, background=(255, 255, 255))
  return video_io.center_square_crop(frames, size)
