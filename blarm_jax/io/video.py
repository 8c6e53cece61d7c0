"""Video input and preview output: video files and frame folders in, H.264 mp4 out.

Frames are `(T, H, W, 3) uint8` RGB everywhere. Video files (mp4, mov, avi, webm, mkv, m4v) are decoded with PyAV;
frame folders hold one image per frame (png, jpg, ...), ordered naturally (`frame_2` before `frame_10`); a single
image file is a one-frame video. RGBA frames keep their alpha through `read_frames_with_alpha`. A video's display
rotation (a phone's portrait video) and an image's EXIF orientation are applied, so frames come upright. Previews
are written as H.264 (libx264, yuv420p) mp4 files that browsers play, atomically.

Bounded memory whatever a file declares (`blarm_jax.io.limits`): an image or a video stream of more than
`MAX_IMAGE_PIXELS` pixels is refused before it is decoded, and reading stops with one error line once a video or a
frame folder passes `MAX_FRAMES` frames or the frames kept pass `MAX_VIDEO_BYTES` decoded bytes (the frame count a
container declares is never used to size anything). `FrameReader` reads one frame at a time, so that a caller
keeps only what it uses (`io.inputs.read_input_video`).
"""

from __future__ import annotations

import dataclasses
import fractions
import io
import itertools
import math
import os
import re
from typing import Callable, Iterator

import av
import cv2
import numpy as np
import PIL.Image

from blarm_jax.errors import UserError
from blarm_jax.io import atomic, limits

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".webm", ".mkv", ".m4v")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
DEFAULT_FOLDER_FPS = 24.0
SEEK_AFTER_S = 2.0  # a video read from a later time seeks to it instead of decoding the frames before it
TIME_TOLERANCE = 1e-9  # seconds: frame times this close to a bound count as on it


def natural_key(name: str) -> list:
  """Sort key that orders embedded numbers by value: `frame_2` < `frame_10`."""
  return [(0, int(part), "") if part.isdigit() else (1, 0, part.lower()) for part in re.split(r"(\d+)", name) if part]


def list_frame_files(folder: str | os.PathLike) -> list[str]:
  """The image files of a frame folder, naturally sorted; hidden files are skipped."""
  folder = os.fspath(folder)
  names = [n for n in os.listdir(folder)
           if not n.startswith(".") and os.path.splitext(n)[1].lower() in IMAGE_EXTENSIONS
           and os.path.isfile(os.path.join(folder, n))]
  return [os.path.join(folder, n) for n in sorted(names, key=natural_key)]


def read_image(path: str) -> tuple[np.ndarray, np.ndarray | None]:
  """One image as (H, W, 3) uint8 RGB and its (H, W) uint8 alpha (None without an alpha channel)."""
  try:
    data = np.fromfile(path, dtype=np.uint8)
  except OSError as e:
    raise UserError(f"cannot read the image ({e.strerror})", path) from None
  limits.check_image_size(data.tobytes(), "the image", path)
  image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
  if image is None:
    raise UserError("not a readable image", path)
  if image.dtype == np.uint16:
    image = (image >> 8).astype(np.uint8)
  elif image.dtype != np.uint8:
    raise UserError(f"unsupported image sample type {image.dtype}", path)
  image = _upright(image, data)
  if image.ndim == 2:
    return np.repeat(image[..., None], 3, axis=-1), None
  if image.shape[-1] == 4:
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB), np.ascontiguousarray(image[..., 3])
  if image.shape[-1] == 3:
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), None
  raise UserError(f"unsupported number of channels {image.shape[-1]}", path)


# EXIF orientation (a camera's photos are stored as the sensor saw them, with the turn for viewers to apply) ->
# what turns them upright: np.rot90 turns (counter-clockwise), after a transpose where the tag mirrors.
_ORIENTATION = {2: (False, 0, True), 3: (False, 2, False), 4: (False, 2, True), 5: (True, 0, False),
                6: (False, 3, False), 7: (True, 2, False), 8: (False, 1, False)}


def _upright(image: np.ndarray, data: np.ndarray) -> np.ndarray:
  """The image as viewers show it: turned by its EXIF orientation tag, where it has one (OpenCV reads images
  unchanged, so that alpha and 16-bit samples survive, which also leaves the tag unapplied)."""
  try:
    with PIL.Image.open(io.BytesIO(data.tobytes())) as header:
      orientation = header.getexif().get(0x0112, 1)
  except (OSError, ValueError, SyntaxError, PIL.UnidentifiedImageError):
    return image
  if orientation not in _ORIENTATION:
    return image
  transpose, turns, flip = _ORIENTATION[orientation]
  if transpose:
    image = np.swapaxes(image, 0, 1)
  image = np.rot90(image, turns)
  if flip:
    image = image[:, ::-1]
  return np.ascontiguousarray(image)


def _reason(error: Exception) -> str:
  """The decoder's own words, without the path it repeats."""
  return getattr(error, "strerror", None) or type(error).__name__


def check_decoded_bytes(decoded_bytes: int, num_frames: int, path: str) -> None:
  """Refuses a video or frame folder once the frames kept from it pass `limits.MAX_VIDEO_BYTES`."""
  if decoded_bytes > limits.MAX_VIDEO_BYTES:
    raise UserError(f"the video decodes to more than {limits.MAX_VIDEO_BYTES} bytes after {num_frames - 1} frames "
                    "(the limit); cut it to the part to use", path)


class FrameReader:
  """A video file, a frame folder or one image, opened to be read one frame at a time.

  Iterating yields one `Frame` per frame, in order, without decoding its pixels: `Frame.read()` converts it to
  `(rgb HxWx3 uint8, alpha HxW uint8 or None)`. A frame folder's skipped frames are never read; a video's are
  decoded (a stream decodes in order) but not converted. `fps` is the video's own rate, or `folder_fps` for
  folders and images. The budgets of `limits` on pixels and frame count are checked as frames come; the
  decoded-bytes budget is the caller's (`check_decoded_bytes`), on what it keeps. `max_frames` stops it early.
  """

  def __init__(self, path: str | os.PathLike, *, folder_fps: float = DEFAULT_FOLDER_FPS,
               max_frames: int | None = None):
    self.path = path = os.fspath(path)
    self.max_frames = max_frames
    self.last_time: float | None = None  # the time of the last frame reached, yielded or not
    self._container = None
    self.files: list[str] | None = None
    if not os.path.exists(path):
      raise UserError("no such file or folder", path)
    if os.path.isdir(path):
      try:
        self.files = list_frame_files(path)
      except OSError as e:
        raise UserError(f"cannot list the frame folder ({e.strerror})", path) from None
      if not self.files:
        raise UserError(f"no frames (no {', '.join(IMAGE_EXTENSIONS)} files)", path)
    elif os.path.splitext(path)[1].lower() in IMAGE_EXTENSIONS:
      self.files = [path]
    if self.files is not None:
      self.files = self.files[:max_frames]
      if len(self.files) > limits.MAX_FRAMES:
        raise UserError(f"{len(self.files)} frames, more than the limit of {limits.MAX_FRAMES}", path)
      self.fps = float(folder_fps)
      return
    try:
      self._container = av.open(path)
    except (av.FFmpegError, OSError, UnicodeDecodeError) as e:
      raise UserError(f"not a readable video ({_reason(e)})", path) from None
    if not self._container.streams.video:
      self.close()
      raise UserError("no frames (the file has no video stream)", path)
    self._stream = stream = self._container.streams.video[0]
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    self.fps = float(rate) if rate else DEFAULT_FOLDER_FPS
    width, height = stream.codec_context.width or 0, stream.codec_context.height or 0
    if width * height > limits.MAX_IMAGE_PIXELS:
      self.close()
      raise UserError(f"the video is {width}x{height} pixels, more than the limit of {limits.MAX_IMAGE_PIXELS}", path)
    fmt = av.VideoFormat(stream.codec_context.pix_fmt) if stream.codec_context.pix_fmt else None
    self._has_alpha = fmt is not None and len(fmt.components) in (2, 4) and not fmt.has_palette

  def __enter__(self) -> FrameReader:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def close(self) -> None:
    if self._container is not None:
      self._container.close()
      self._container = None

  def __iter__(self) -> Iterator[Frame]:
    return self.frames()

  def frames(self, from_time: float | None = None) -> Iterator[Frame]:
    """The frames in order; from `from_time` seconds on, where given. A video file then seeks to the key frame
    before that time instead of decoding what lies before (and `Frame.index` is None: the count is unknown)."""
    if self.files is not None:
      first: list[tuple[int, int]] = []
      for i, file in enumerate(self.files):
        self.last_time = i / self.fps
        if from_time is None or i / self.fps >= from_time - TIME_TOLERANCE:
          yield Frame(lambda file=file: self._read_file(file, first), i / self.fps, i)
      return
    decoded = self._decoded()
    first_frame = next(decoded)
    # Times from the frames' own stamps, so that a variable frame rate keeps its timing (from the count where a
    # stream has none), counted from the first frame's.
    stamped = first_frame.pts is not None and first_frame.time is not None
    origin = first_frame.time if stamped else 0.0
    counted = True
    if stamped and from_time is not None and from_time > SEEK_AFTER_S:
      seeked = self._seek(origin + from_time)
      landed = next(seeked, None) if seeked is not None else None
      if landed is not None and landed.time is not None and landed.time - origin <= from_time + TIME_TOLERANCE:
        decoded, counted = itertools.chain([landed], seeked), False
      else:  # the seek missed (past the time, or no stamps after it): decode from the start instead
        self.close()
        self._container = av.open(self.path)
        self._stream = self._container.streams.video[0]
        decoded = self._decoded()
    else:
      decoded = itertools.chain([first_frame], decoded)
    time = -1.0 / self.fps
    for count, frame in enumerate(decoded):
      stamp = frame.time if (stamped and frame.pts is not None) else None
      # A stamp missing, repeated or going back is the last time plus one frame at the average rate.
      step = time + 1.0 / self.fps
      time = float(stamp - origin) if stamp is not None and stamp - origin > time else step
      self.last_time = time
      if from_time is not None and time < from_time - TIME_TOLERANCE:
        continue
      yield Frame(lambda frame=frame: self._convert(frame), time, count if counted else None)
      if self.max_frames is not None and count + 1 >= self.max_frames:
        break

  def _seek(self, seconds: float):
    """The decoded frames from the key frame at or before `seconds` of the stream's stamps, or None where the
    container cannot seek."""
    try:
      self._container.seek(int(seconds / self._stream.time_base), backward=True, stream=self._stream)
    except av.FFmpegError:
      return None
    return self._decoded(after_seek=True)

  def _decoded(self, after_seek: bool = False):
    """The stream's frames as PyAV decodes them, within the budgets; a damaged tail ends it."""
    count = 0
    try:
      for frame in self._container.decode(self._stream):
        count += 1
        if frame.width * frame.height > limits.MAX_IMAGE_PIXELS:
          raise UserError(f"a frame is {frame.width}x{frame.height} pixels, more than the limit of "
                          f"{limits.MAX_IMAGE_PIXELS}", self.path)
        if count > limits.MAX_FRAMES:
          raise UserError(f"the video has more than {limits.MAX_FRAMES} frames (the limit); cut it to the part to "
                          "use", self.path)
        yield frame
    except av.FFmpegError as e:
      if not count and not after_seek:
        raise UserError(f"not a readable video ({_reason(e)})", self.path) from None
      # A damaged tail: keep the frames that decoded.
    if not count and not after_seek:
      raise UserError("no frames (the video stream decodes to nothing)", self.path)

  def _read_file(self, file: str, first: list[tuple[int, int]]):
    rgb, alpha = read_image(file)
    if not first:
      first.append(rgb.shape[:2])
    elif rgb.shape[:2] != first[0]:
      raise UserError(f"frame size {rgb.shape[1]}x{rgb.shape[0]} differs from the first frame's "
                      f"{first[0][1]}x{first[0][0]}", file)
    return rgb, alpha

  def _convert(self, frame):
    # Upright, as players show it: a phone's portrait video is stored on its side with a display rotation
    # (counter-clockwise degrees; np.rot90 turns the same way). Its flips, where it has any, are not applied.
    turns = round(frame.rotation / 90) % 4
    if self._has_alpha:
      rgba = np.rot90(frame.to_ndarray(format="rgba"), turns)
      return np.ascontiguousarray(rgba[..., :3]), np.ascontiguousarray(rgba[..., 3])
    return np.ascontiguousarray(np.rot90(frame.to_ndarray(format="rgb24"), turns)), None


@dataclasses.dataclass(frozen=True)
class Frame:
  """One frame of a `FrameReader`, decoded only when read."""

  read: Callable[[], tuple[np.ndarray, np.ndarray | None]]
  time: float  # seconds from the video's start (a frame folder's: index / fps)
  index: int | None  # the count from the first frame (None after a seek)


def read_frames_with_alpha(path: str | os.PathLike, *, max_frames: int | None = None,
                           folder_fps: float = DEFAULT_FOLDER_FPS) -> tuple[np.ndarray, np.ndarray | None, float]:
  """Reads a video file, a frame folder or one image, whole (`FrameReader` reads one frame at a time).

  Returns:
    `(frames_TxHxWx3 uint8 RGB, alpha_TxHxW uint8 or None, fps)`. Folders and images have no frame rate of their
    own and report `folder_fps`. Alpha is present when the frames carry it (RGBA images, video with an alpha pixel
    format); folder frames without alpha then count as opaque.
  """
  path = os.fspath(path)
  if max_frames is not None and max_frames < 1:
    raise UserError(f"max_frames must be at least 1, got {max_frames}", path)
  frames, alphas, decoded_bytes = [], [], 0
  with FrameReader(path, folder_fps=folder_fps, max_frames=max_frames) as reader:
    for frame in reader:
      rgb, alpha = frame.read()
      decoded_bytes += rgb.nbytes
      check_decoded_bytes(decoded_bytes, len(frames) + 1, path)
      frames.append(rgb)
      alphas.append(alpha)
  alpha = None
  if any(a is not None for a in alphas):
    full = np.full(frames[0].shape[:2], 255, np.uint8)
    alpha = np.stack([full if a is None else a for a in alphas])
  return np.stack(frames), alpha, reader.fps


def read_video(path: str | os.PathLike, *, max_frames: int | None = None,
               folder_fps: float = DEFAULT_FOLDER_FPS) -> tuple[np.ndarray, float]:
  """`(frames_TxHxWx3 uint8 RGB, fps)` of a video file, a frame folder or one image (see `read_frames_with_alpha`)."""
  frames, _, fps = read_frames_with_alpha(path, max_frames=max_frames, folder_fps=folder_fps)
  return frames, fps


def read_masks(path: str | os.PathLike, *, max_frames: int | None = None, threshold: int = 127) -> np.ndarray:
  """Object masks `(T, H, W) bool` from a folder of mask images (or a mask video).

  A pixel is inside where its alpha (RGBA images) or else its brightest channel exceeds `threshold`.
  """
  frames, alpha, _ = read_frames_with_alpha(path, max_frames=max_frames)
  if alpha is not None and int(alpha.min()) < 255:
    return alpha > threshold
  return frames.max(axis=-1) > threshold


# ----------------------------------------------------------------------------------------------- crops


def fit_within(height: int, width: int, max_side: int) -> tuple[int, int]:
  """(height, width) shrunk, if needed, so that the longer side is at most `max_side`, each side rounded."""
  factor = max_side / max(height, width)
  if factor >= 1.0:
    return int(height), int(width)
  return max(1, round(height * factor)), max(1, round(width * factor))


def union_box(masks_TxHxW: np.ndarray) -> tuple[int, int, int, int] | None:
  """`(top, bottom, left, right)` (ends exclusive) of the union over time of the masks, or None where it is empty."""
  union_HxW = np.asarray(masks_TxHxW).astype(bool).any(axis=0)
  rows, cols = np.flatnonzero(union_HxW.any(axis=1)), np.flatnonzero(union_HxW.any(axis=0))
  if rows.size == 0:
    return None
  return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def object_box(masks_TxHxW: np.ndarray, margin: float = 0.1) -> tuple[int, int, int]:
  """A square `(top, left, side)` around the union over time of the masks' bounding boxes.

  The side is the longer side of the union box plus `margin` of it on each end; the square is centered on the
  box and may reach past the image (`crop_square` pads there).
  """
  masks_TxHxW = np.asarray(masks_TxHxW)
  if masks_TxHxW.ndim != 3:
    raise UserError(f"masks must have shape (T, H, W), got {masks_TxHxW.shape}")
  box = union_box(masks_TxHxW)
  if box is None:
    raise UserError("the object masks are empty in every frame")
  y0, y1, x0, x1 = box
  side = max(1, int(math.ceil(max(y1 - y0, x1 - x0) * (1.0 + 2.0 * margin))))
  top = int(math.floor((y0 + y1) / 2.0 - side / 2.0))
  left = int(math.floor((x0 + x1) / 2.0 - side / 2.0))
  return top, left, side


def _resize(image: np.ndarray, size: int) -> np.ndarray:
  if image.shape[0] == size and image.shape[1] == size:
    return image
  interp = cv2.INTER_AREA if image.shape[0] > size else cv2.INTER_LINEAR
  out = cv2.resize(image, (size, size), interpolation=interp)
  return out.reshape((size, size) + image.shape[2:])


def crop_square(frames: np.ndarray, box: tuple[int, int, int], size: int, fill=0) -> np.ndarray:
  """Crops the square `(top, left, side)` out of every frame (`(T,H,W,C)` or `(T,H,W)`), padding with `fill`
  where it leaves the image, and resizes it to `size` x `size`."""
  frames = np.asarray(frames)
  top, left, side = box
  height, width = frames.shape[1:3]
  y0, y1 = max(top, 0), min(top + side, height)
  x0, x1 = max(left, 0), min(left + side, width)
  out = []
  for frame in frames:
    square = np.empty((side, side) + frame.shape[2:], frame.dtype)
    square[...] = fill
    if y1 > y0 and x1 > x0:
      square[y0 - top:y1 - top, x0 - left:x1 - left] = frame[y0:y1, x0:x1]
    out.append(_resize(square, size))
  return np.stack(out)


def crop_to_object(frames_TxHxWx3: np.ndarray, masks_TxHxW: np.ndarray, size: int, margin: float = 0.1, *,
                   background: tuple[int, int, int] | None = None) -> np.ndarray:
  """A square crop around the object (`object_box` of the masks), resized to `size`; one box for all frames.

  With `background` (an RGB color), pixels outside the masks and the padding take that color.
  """
  frames_TxHxWx3 = np.asarray(frames_TxHxWx3)
  masks_TxHxW = np.asarray(masks_TxHxW)
  if masks_TxHxW.shape != frames_TxHxWx3.shape[:3]:
    raise UserError(f"masks {masks_TxHxW.shape} do not match frames {frames_TxHxWx3.shape[:3]}")
  box = object_box(masks_TxHxW, margin)
  fill = 0
  if background is not None:
    fill = np.asarray(background, np.uint8)
    frames_TxHxWx3 = np.where(masks_TxHxW.astype(bool)[..., None], frames_TxHxWx3, fill)
  return crop_square(frames_TxHxWx3, box, size, fill)


def center_square_crop(frames_TxHxWx3: np.ndarray, size: int) -> np.ndarray:
  """The centered square of side min(H, W) of every frame, resized to `size`."""
  frames_TxHxWx3 = np.asarray(frames_TxHxWx3)
  height, width = frames_TxHxWx3.shape[1:3]
  side = min(height, width)
  return crop_square(frames_TxHxWx3, ((height - side) // 2, (width - side) // 2, side), size)


def center_square_frames(masks_TxHxW: np.ndarray, min_fill: float = 0.5) -> bool:
  """Whether the frames' centered square (`center_square_crop`) frames the object as the training renders do: it
  holds the union over time of the masks' bounding boxes, whose longer side is at least `min_fill` of its side (the
  demo's renders, framed as the training data is, fill 0.70-0.78 of it)."""
  height, width = np.shape(masks_TxHxW)[1:3]
  side = min(height, width)
  top, left = (height - side) // 2, (width - side) // 2
  box = union_box(masks_TxHxW)
  if box is None:
    return False
  y0, y1, x0, x1 = box
  inside = top <= y0 and y1 <= top + side and left <= x0 and x1 <= left + side
  return inside and max(y1 - y0, x1 - x0) >= min_fill * side


# ----------------------------------------------------------------------------------------------- writing


def write_mp4(path: str | os.PathLike, frames_TxHxWx3: np.ndarray, fps: float, *, crf: int = 18) -> str:
  """Writes H.264 (libx264, yuv420p) mp4 atomically; odd sizes get their last row/column repeated (yuv420p needs
  even sizes)."""
  path = os.fspath(path)
  frames = np.asarray(frames_TxHxWx3)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
    raise UserError(f"frames must have shape (T>=1, H, W, 3), got {frames.shape}", path)
  if frames.dtype != np.uint8:
    raise UserError(f"frames must be uint8, got {frames.dtype}", path)
  if not (np.isfinite(fps) and fps > 0):
    raise UserError(f"fps must be positive, got {fps}", path)
  height, width = frames.shape[1:3]
  pad_h, pad_w = height % 2, width % 2
  rate = fractions.Fraction(fps).limit_denominator(10000)
  with atomic.atomic_path(path) as tmp:
    with av.open(tmp, mode="w", format="mp4") as container:
      stream = container.add_stream("libx264", rate=rate)
      stream.width, stream.height = width + pad_w, height + pad_h
      stream.pix_fmt = "yuv420p"
      stream.options = {"crf": str(int(crf))}
      for frame in frames:
        if pad_h or pad_w:
          frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
        video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        for packet in stream.encode(video_frame):
          container.mux(packet)
      for packet in stream.encode():
        container.mux(packet)
  return path
