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
from blarm_jax.io import limits, mesh as mesh_io, video as video_io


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


def _shrink_mask(mask_HxW: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  return cv2.resize(mask_HxW.astype(np.uint8), size[::-1], interpolation=cv2.INTER_NEAREST) > 0


def _mask_of(rgb: np.ndarray, alpha: np.ndarray | None, threshold: int = 127):
  """A mask image's two readings, as `video.read_masks` chooses between them: its alpha and its brightest channel."""
  return (None if alpha is None else alpha > threshold), rgb.max(axis=-1) > threshold


class _Kept:
  """The frames (and masks) read so far, each read, shrunk and stored once however many output frames take it."""

  def __init__(self, path: str, mask_dir: str | None, max_side: int | None, on_frames):
    self.path, self.mask_dir, self.max_side, self.on_frames = path, mask_dir, max_side, on_frames
    self.entries: dict[int, tuple] = {}  # key -> (rgb, alpha > 127 or None, mask readings or None)
    self.chosen: list[int] = []  # per output frame, the key of its input frame
    self.size = self.shrunk = None
    self.alpha_min = self.mask_alpha_min = 255

  def take(self, key: int, frame, mask_frame) -> None:
    if key in self.entries:
      return
    rgb, alpha = frame.read()
    if self.size is None:
      self.size = rgb.shape[:2]
      self.shrunk = self.size if self.max_side is None else video_io.fit_within(*self.size, self.max_side)
    size, shrunk = self.size, self.shrunk
    if alpha is not None:
      self.alpha_min = min(self.alpha_min, int(alpha.min()))
    readings = None
    if mask_frame is not None:
      mask_rgb, mask_alpha = mask_frame.read()
      if mask_alpha is not None:
        self.mask_alpha_min = min(self.mask_alpha_min, int(mask_alpha.min()))
      if mask_rgb.shape[:2] != size:
        raise UserError(f"masks are {mask_rgb.shape[1]}x{mask_rgb.shape[0]}, the video {size[1]}x{size[0]}",
                        self.mask_dir)
      readings = _mask_of(mask_rgb, mask_alpha)
    if shrunk != size:
      rgb = cv2.resize(rgb, shrunk[::-1], interpolation=cv2.INTER_AREA)
      alpha = None if alpha is None else _shrink_mask(alpha > 127, shrunk)
      if readings is not None:
        readings = tuple(None if m is None else _shrink_mask(m, shrunk) for m in readings)
    elif alpha is not None:
      alpha = alpha > 127
    self.entries[key] = (rgb, alpha, readings)

  def choose(self, key: int, frame, mask_frame) -> None:
    """Output frame `len(self.chosen)` takes this input frame; the budgets count output frames, which is what
    the returned array holds."""
    self.take(key, frame, mask_frame)
    self.chosen.append(key)
    count = len(self.chosen)
    if count > limits.MAX_FRAMES:
      raise UserError(f"more than {limits.MAX_FRAMES} frames at the model's rate (the limit; the video's time stamps "
                      "may be broken); cut it to the part to use", self.path)
    video_io.check_decoded_bytes(count * self.entries[key][0].nbytes, count, self.path)
    if self.on_frames is not None:
      self.on_frames(count, *self.shrunk)


PLATE_FRAMES = 48  # a clip of the empty scene gives its first this many frames' median as the clean plate


@dataclasses.dataclass
class Background:
  """A clean plate (`read_background`)."""

  image: np.ndarray  # (H', W', 3) uint8, shrunk as the video's frames are
  size: tuple[int, int]  # (height, width) as decoded, which must be the video's
  num_frames: int  # the frames whose median it is (1: an image)


def read_background(path: str, max_side: int | None = None) -> Background:
  """A clean plate: an image of the scene without the object, from the video's camera, or a clip of it (a
  video file or a frame folder: the per-pixel median of its first `PLATE_FRAMES` frames, which takes out the
  camera's noise). Shrunk as `read_input_video` shrinks frames to `max_side`."""
  frames, size = [], None
  with video_io.FrameReader(path, max_frames=PLATE_FRAMES) as reader:
    for frame in reader:
      rgb, _ = frame.read()
      if size is None:
        size = rgb.shape[:2]
        shrunk = size if max_side is None else video_io.fit_within(*size, max_side)
      if rgb.shape[:2] != size:
        raise UserError(f"frame size {rgb.shape[1]}x{rgb.shape[0]} differs from the first frame's "
                        f"{size[1]}x{size[0]}", path)
      frames.append(rgb if shrunk == size else cv2.resize(rgb, shrunk[::-1], interpolation=cv2.INTER_AREA))
  if not frames:
    raise UserError("no frames", path)
  image = frames[0] if len(frames) == 1 else np.round(np.median(np.stack(frames), axis=0)).astype(np.uint8)
  return Background(image=image, size=tuple(int(v) for v in size), num_frames=len(frames))


def background_for(plate: Background, video: VideoInput, path: str) -> np.ndarray:
  """The plate at the size of `video.frames`: it must be of the size of the video's decoded frames."""
  height, width = video.input_size
  if plate.size != (height, width):
    raise UserError(f"the background is {plate.size[1]}x{plate.size[0]}, the video's frames {width}x{height}", path)
  shrunk = video.frames.shape[1:3]
  if plate.image.shape[:2] != shrunk:
    return cv2.resize(plate.image, shrunk[::-1], interpolation=cv2.INTER_AREA)
  return plate.image


def read_input_video(path: str, *, fps: float | None = None, start: float | None = None, end: float | None = None,
                     mask_dir: str | None = None, out_fps: float | None = None, max_side: int | None = None,
                     on_frames: Callable[[int, int, int], None] | None = None) -> VideoInput:
  """The frames between `start` and `end` seconds (both included) and their object masks, if any.

  The video is read one frame at a time, and only what is returned is kept: at `out_fps` (output frame j, at
  j / out_fps from the first frame in range, takes the input frame nearest in time, the later one of a tie;
  every frame in range if None), shrunk so that the longer side is at most `max_side` (area-averaged; masks
  nearest). A video file's frames are timed by their stamps (a
  variable frame rate keeps its timing; with `fps`, by their count at that rate, as frame folders are), it seeks
  to `start` where it is a few seconds in (not with `mask_dir`, whose masks are matched to frames by count), and
  reading stops after `end`. `on_frames(count, height, width)` is called as each new frame is kept, and may
  refuse by raising. So a long video costs the memory of the part it keeps, whatever its resolution.
  """
  if fps is not None and not (math.isfinite(fps) and fps > 0):
    raise UserError(f"--fps must be positive, got {fps}")
  for name, value in (("--start", start), ("--end", end)):
    if value is not None and not math.isfinite(value):
      raise UserError(f"{name} must be a finite number of seconds, got {value}")
  if out_fps is not None and not (math.isfinite(out_fps) and out_fps > 0):
    raise UserError(f"the output frame rate must be positive, got {out_fps}")
  tolerance = video_io.TIME_TOLERANCE
  with contextlib.ExitStack() as stack:
    reader = stack.enter_context(video_io.FrameReader(path, folder_fps=fps or video_io.DEFAULT_FOLDER_FPS))
    fps_in = float(fps) if fps is not None else reader.fps
    by_count = fps is not None or reader.files is not None
    mask_frames = None
    if mask_dir is not None:
      mask_frames = iter(stack.enter_context(video_io.FrameReader(mask_dir)))
    frame_iter = reader.frames(from_time=start if (mask_dir is None and not by_count) else None)
    kept = _Kept(path, mask_dir, max_side, on_frames)
    previous = None  # (time from the first frame in range, key, frame, mask frame)
    first_time = last_seen = None
    past_end = False
    num_read = key = j = 0
    for frame in frame_iter:
      t = frame.index / fps_in if by_count else frame.time
      if end is not None and t > end + tolerance:
        past_end = True
        break
      last_seen = t
      num_read += 1
      mask_frame = None
      if mask_frames is not None:
        mask_frame = next(mask_frames, None)
        if mask_frame is None:
          rest = sum(1 for f in frame_iter
                     if end is None or (f.index / fps_in if by_count else f.time) <= end + tolerance)
          raise UserError(f"{num_read - 1} masks for {num_read + rest} video frames", mask_dir)
      if start is not None and t < start - tolerance:
        continue
      if first_time is None:
        first_time = t
      current = (t - first_time, key, frame, mask_frame)
      key += 1
      if out_fps is None:
        kept.choose(*current[1:])
        continue
      while j / out_fps <= current[0] + tolerance:  # the output frames up to this one's time
        tau = j / out_fps
        near = previous if previous is not None and tau - previous[0] < current[0] - tau - tolerance else current
        kept.choose(*near[1:])
        j += 1
      previous = current
    if previous is not None:
      while j / out_fps <= previous[0] + tolerance:  # the output frames after the last one's time but within it
        kept.choose(*previous[1:])
        j += 1
  chosen = kept.chosen
  if not chosen:
    if past_end:
      raise UserError(f"no frame lies between --start {start} and --end {end}", path)
    last = last_seen if last_seen is not None else (reader.last_time or 0.0)  # before a seek's start: the reader's
    raise UserError(f"no frames between --start {start} and --end {end} (the video lasts {last:.3f} s)", path)
  entries = kept.entries
  frames = np.stack([entries[k][0] for k in chosen])
  masks = None
  if mask_dir is not None:
    with_alpha = [entries[k][2][0] for k in chosen]
    if any(m is not None for m in with_alpha) and kept.mask_alpha_min < 255:
      masks = np.stack([np.ones(frames.shape[1:3], bool) if m is None else m for m in with_alpha])
    else:
      masks = np.stack([entries[k][2][1] for k in chosen])
  elif kept.alpha_min < 255:
    masks = np.stack([np.ones(frames.shape[1:3], bool) if entries[k][1] is None else entries[k][1] for k in chosen])
  if masks is not None and not masks.any():
    raise UserError("the object masks are empty in every frame", mask_dir or path)
  return VideoInput(frames=frames, masks=masks, fps=fps_in if out_fps is None else float(out_fps), input_fps=fps_in,
                    input_size=tuple(int(s) for s in kept.size), source=path)


def model_frames(video: VideoInput, size: int) -> np.ndarray:
  """`(T, size, size, 3) uint8`, cropped to the object where masks are known (white background, as the training
  renders) or else to the centered square."""
  if video.masks is not None:
    return video_io.crop_to_object(video.frames, video.masks, size, background=(255, 255, 255))
  return video_io.center_square_crop(video.frames, size)
