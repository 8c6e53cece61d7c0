"""The inputs of inference, read and checked: the static mesh to animate and the video of the object moving, and the
video's frames as the model sees them."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Callable

import cv2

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
  """The frames of the chosen time range at the chosen rate, shrunk to the chosen size, and their object masks."""

  frames: np.ndarray  # (T, H, W, 3) uint8, at `fps`
  masks: np.ndarray | None  # (T, H, W) bool object masks (from --mask-dir or the frames' alpha)
  fps: float  # the rate of `frames`
  input_fps: float  # the video's own rate (or --fps)
  input_size: tuple[int, int]  # (height, width) of the video's frames as decoded
  source: str


class _Resampler:
  """Which frames of a stream, counted from the first one kept, are nearest in time to the output frames j / fps_out
  (`video.resample_indices`), decided frame by frame: every frame that some output frame could take."""

  def __init__(self, fps_in: float, fps_out: float | None):
    self.ratio = 1.0 if fps_out is None else fps_in / fps_out
    self.j = 0

  def wanted(self, r: int) -> bool:
    index = lambda j: math.floor(j * self.ratio + 0.5 + 1e-9)
    while index(self.j) < r:
      self.j += 1
    return index(self.j) == r


def _shrink_mask(mask_HxW: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  return cv2.resize(mask_HxW.astype(np.uint8), size[::-1], interpolation=cv2.INTER_NEAREST) > 0


def _mask_of(rgb: np.ndarray, alpha: np.ndarray | None, threshold: int = 127):
  """A mask image's two readings, as `video.read_masks` chooses between them: its alpha and its brightest channel."""
  return (None if alpha is None else alpha > threshold), rgb.max(axis=-1) > threshold


def read_input_video(path: str, *, fps: float | None = None, start: float | None = None, end: float | None = None,
                     mask_dir: str | None = None, out_fps: float | None = None, max_side: int | None = None,
                     on_frames: Callable[[int, int, int], None] | None = None) -> VideoInput:
  """The frames between `start` and `end` seconds (both included) and their object masks, if any.

  The video is read one frame at a time, and only what is returned is kept: at `out_fps` (each output frame the
  input frame nearest in time, `video.resample_indices`; the video's own rate if None), shrunk so that the
  longer side is at most `max_side` (area-averaged; masks nearest). Reading
  stops after `end`. `on_frames(count, height, width)` is called as each new frame is kept, and may refuse by
  raising. So a long video costs the memory of the part it keeps, whatever its resolution.
  """
  if fps is not None and not (math.isfinite(fps) and fps > 0):
    raise UserError(f"--fps must be positive, got {fps}")
  with contextlib.ExitStack() as stack:
    reader = stack.enter_context(video_io.FrameReader(path, folder_fps=fps or video_io.DEFAULT_FOLDER_FPS))
    fps_in = float(fps) if fps is not None else reader.fps
    mask_frames = None
    if mask_dir is not None:
      mask_frames = iter(stack.enter_context(video_io.FrameReader(mask_dir)))
    resample = _Resampler(fps_in, out_fps)
    kept: dict[int, tuple] = {}  # counted from the first frame in range: (frame, alpha, mask readings)
    num_read = num_in_range = num_out = 0
    size = shrunk = None
    decoded_bytes = 0
    alpha_min = mask_alpha_min = 255
    frame_iter = iter(reader)
    for frame in frame_iter:
      t = num_read / fps_in
      if end is not None and t > end + 1e-9:
        break
      num_read += 1
      mask_frame = None
      if mask_frames is not None:
        mask_frame = next(mask_frames, None)
        if mask_frame is None:
          rest = sum(1 for i, _ in enumerate(frame_iter, num_read) if end is None or i / fps_in <= end + 1e-9)
          raise UserError(f"{num_read - 1} masks for {num_read + rest} video frames", mask_dir)
      if start is not None and t < start - 1e-9:
        continue
      r = num_in_range
      num_in_range += 1
      if not resample.wanted(r):
        continue
      rgb, alpha = frame.read()
      if size is None:
        size = rgb.shape[:2]
        shrunk = size if max_side is None else video_io.fit_within(*size, max_side)
      if alpha is not None:
        alpha_min = min(alpha_min, int(alpha.min()))
      readings = None
      if mask_frame is not None:
        mask_rgb, mask_alpha = mask_frame.read()
        if mask_alpha is not None:
          mask_alpha_min = min(mask_alpha_min, int(mask_alpha.min()))
        if mask_rgb.shape[:2] != size:
          raise UserError(f"masks are {mask_rgb.shape[1]}x{mask_rgb.shape[0]}, the video {size[1]}x{size[0]}",
                          mask_dir)
        readings = _mask_of(mask_rgb, mask_alpha)
      if shrunk != size:
        rgb = cv2.resize(rgb, shrunk[::-1], interpolation=cv2.INTER_AREA)
        alpha = None if alpha is None else _shrink_mask(alpha > 127, shrunk)
        if readings is not None:
          readings = tuple(None if m is None else _shrink_mask(m, shrunk) for m in readings)
      elif alpha is not None:
        alpha = alpha > 127
      kept[r] = (rgb, alpha, readings)
      decoded_bytes += rgb.nbytes
      video_io.check_decoded_bytes(decoded_bytes, len(kept), path)
      num_out += 1
      if on_frames is not None:
        on_frames(num_out, *shrunk)
  if not kept:
    last = (num_read - 1) / fps_in
    raise UserError(f"no frames between --start {start} and --end {end} (the video lasts {last:.3f} s)", path)
  index = video_io.resample_indices(num_in_range, fps_in, fps_in if out_fps is None else out_fps)
  index = [r if r in kept else max(kept) for r in index]  # the last output frame, where rounding ends the span
  frames = np.stack([kept[r][0] for r in index])
  masks = None
  if mask_dir is not None:
    with_alpha = [kept[r][2][0] for r in index]
    if any(m is not None for m in with_alpha) and mask_alpha_min < 255:
      masks = np.stack([np.ones(frames.shape[1:3], bool) if m is None else m for m in with_alpha])
    else:
      masks = np.stack([kept[r][2][1] for r in index])
  elif alpha_min < 255:
    masks = np.stack([np.ones(frames.shape[1:3], bool) if kept[r][1] is None else kept[r][1] for r in index])
  if masks is not None and not masks.any():
    raise UserError("the object masks are empty in every frame", mask_dir or path)
  return VideoInput(frames=frames, masks=masks, fps=fps_in if out_fps is None else float(out_fps), input_fps=fps_in,
                    input_size=tuple(int(s) for s in size), source=path)


def model_frames(video: VideoInput, size: int) -> np.ndarray:
  """`(T, size, size, 3) uint8`, cropped to the object where masks are known (white background, as the training
  renders) or else to the centered square."""
  if video.masks is not None:
    return video_io.crop_to_object(video.frames, video.masks, size, background=(255, 255, 255))
  return video_io.center_square_crop(video.frames, size)
