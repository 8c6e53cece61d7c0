"""`io.inputs.read_input_video`, which reads a video one frame at a time and keeps only what inference uses, against
the whole video read first and then cut, resampled and shrunk with OpenCV (the reading it replaced)."""

from __future__ import annotations

import fractions

import av
import cv2
import numpy as np
import pytest

import infer_testing as it
from blarm_jax.errors import UserError
from blarm_jax.io import limits
from blarm_jax.io import video as video_io
from blarm_jax.io.inputs import read_background, read_input_video


def _nearest(times, fps_out: float) -> np.ndarray:
  """Brute force: for output frame j at j / fps_out from the first time, the index of the nearest time (ties: the
  later), while j / fps_out lies within the times' span."""
  span = np.asarray(times, np.float64) - times[0]
  out = []
  while len(out) / fps_out <= span[-1] + 1e-9:
    distance = np.abs(span - len(out) / fps_out)
    out.append(int(np.flatnonzero(distance <= distance.min() + 1e-9)[-1]))
  return np.asarray(out, np.int64)


def _whole(path, fps_in, start, end, fps_out, max_side, masks=None):
  """The reference: every frame decoded at full size, then the time range, the nearest frames, and the shrink."""
  frames, alpha, _ = video_io.read_frames_with_alpha(path)
  if masks is None and alpha is not None:
    masks = alpha > 127
  t = np.arange(len(frames)) / fps_in
  keep = (t >= start - 1e-9) & (t <= end + 1e-9)
  index = _nearest(t[keep], fps_out)
  frames = frames[keep][index]
  height, width = frames.shape[1:3]
  factor = max_side / max(height, width)
  size = (round(width * factor), round(height * factor))
  out = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
  if masks is None:
    return out, None
  masks = masks[:len(t)][keep][index]
  return out, np.stack([cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0 for m in masks])


def _write_masks(folder, masks):
  folder.mkdir()
  for i, m in enumerate(masks):
    cv2.imwrite(str(folder / f"m_{i}.png"), m.astype(np.uint8) * 255)


@pytest.mark.parametrize("fps_out", [10.0, 24.0, 45.0])  # fewer, about as many, more frames than the video's 30 fps
def test_streamed_frames_and_masks_match_the_whole_video_cut_and_shrunk(tmp_path, fps_out):
  frames = it.synthetic_frames(24, 90, 150)
  path = video_io.write_mp4(str(tmp_path / "v.mp4"), frames, 30.0)
  masks = frames.min(axis=-1) < 250  # the disc
  masks[:, :3] = True  # and a band that nearest resizing must keep in place
  _write_masks(tmp_path / "masks", masks[:22])  # the last two frames lie past --end and need no mask
  counts = []
  got = read_input_video(path, start=0.1, end=0.7, mask_dir=str(tmp_path / "masks"), out_fps=fps_out, max_side=64,
                         on_frames=lambda count, height, width: counts.append(count))
  want_frames, want_masks = _whole(path, 30.0, 0.1, 0.7, fps_out, 64, masks=masks)
  assert counts == list(range(1, len(want_frames) + 1))  # called as each output frame is kept
  assert got.frames.shape == want_frames.shape and got.frames.shape[1:3] == (38, 64)
  np.testing.assert_array_equal(got.frames, want_frames)
  np.testing.assert_array_equal(got.masks, want_masks)
  assert (got.fps, got.input_fps, got.input_size) == (fps_out, 30.0, (90, 150))


def test_rgba_folder_alpha_becomes_the_masks(tmp_path):
  frames = it.synthetic_frames(7, 40, 30, seed=3)
  alpha = np.where(frames.min(axis=-1) < 250, 255, 0).astype(np.uint8)
  folder = tmp_path / "frames"
  folder.mkdir()
  for i in range(len(frames)):
    cv2.imwrite(str(folder / f"f_{i}.png"), cv2.cvtColor(np.dstack([frames[i], alpha[i]]), cv2.COLOR_RGBA2BGRA))
  got = read_input_video(str(folder), fps=12.0, start=0.0, end=10.0, out_fps=8.0, max_side=20)
  want_frames, want_masks = _whole(str(folder), 12.0, 0.0, 10.0, 8.0, 20)
  np.testing.assert_array_equal(got.frames, want_frames)
  np.testing.assert_array_equal(got.masks, want_masks)


def test_frames_outside_the_time_range_are_never_read(tmp_path):
  """A frame folder whose files before --start and after --end, and between the frames the model's rate takes,
  are not images: only the frames used are read."""
  folder = tmp_path / "frames"
  folder.mkdir()
  frames = it.synthetic_frames(10, 16, 16)
  for i in range(10):
    if 3 <= i <= 6:
      cv2.imwrite(str(folder / f"f_{i}.png"), cv2.cvtColor(frames[i], cv2.COLOR_RGB2BGR))
    else:
      (folder / f"f_{i}.png").write_bytes(b"not a png")
  got = read_input_video(str(folder), fps=10.0, start=0.3, end=0.6)
  np.testing.assert_array_equal(got.frames, frames[3:7])
  (folder / "f_4.png").write_bytes(b"not a png")
  (folder / "f_6.png").write_bytes(b"not a png")
  got = read_input_video(str(folder), fps=10.0, start=0.3, end=0.6, out_fps=5.0)
  np.testing.assert_array_equal(got.frames, frames[[3, 5]])
  with pytest.raises(UserError, match="not a readable image") as info:
    read_input_video(str(folder), fps=10.0, start=0.3)
  assert info.value.path == str(folder / "f_4.png")


def test_a_large_video_is_held_at_the_size_kept(tmp_path, monkeypatch):
  """The decoded-bytes budget counts what is kept: a video over it at full size reads shrunk, and reading stops
  at the first frame that `on_frames` refuses."""
  path = video_io.write_mp4(str(tmp_path / "v.mp4"), it.synthetic_frames(12, 96, 128), 24.0)
  monkeypatch.setattr(limits, "MAX_VIDEO_BYTES", 5 * 96 * 128 * 3)
  with pytest.raises(UserError, match="decodes to more than"):
    video_io.read_video(path)
  assert read_input_video(path, max_side=32).frames.shape == (12, 24, 32, 3)
  seen = []

  def refuse_the_fourth(count, height, width):
    seen.append((count, height, width))
    if count == 4:
      raise UserError("too many", path)

  with pytest.raises(UserError, match="too many"):
    read_input_video(path, max_side=32, on_frames=refuse_the_fourth)
  assert seen == [(1, 24, 32), (2, 24, 32), (3, 24, 32), (4, 24, 32)]


def test_too_few_masks_counts_the_frames_in_range(tmp_path):
  frames = it.synthetic_frames(6, 16, 16)
  path = video_io.write_mp4(str(tmp_path / "v.mp4"), frames, 10.0)
  _write_masks(tmp_path / "masks", frames[:3].min(axis=-1) < 250)
  with pytest.raises(UserError, match="3 masks for 6 video frames"):
    read_input_video(path, mask_dir=str(tmp_path / "masks"))
  with pytest.raises(UserError, match="3 masks for 5 video frames"):
    read_input_video(path, mask_dir=str(tmp_path / "masks"), end=0.4)
  assert read_input_video(path, mask_dir=str(tmp_path / "masks"), end=0.2).masks.shape == (3, 16, 16)


def _write_stamped(path: str, times_ms, gop: int = 12) -> str:
  """Flat grey frames, frame i at level 8 i (mod 248), shown at `times_ms` (a variable frame rate where the steps
  vary)."""
  with av.open(path, "w") as container:
    stream = container.add_stream("libx264", rate=30, options={"g": str(gop)})
    stream.width, stream.height, stream.pix_fmt = 32, 32, "yuv420p"
    stream.codec_context.time_base = fractions.Fraction(1, 1000)
    for i, ms in enumerate(times_ms):
      frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 8 * i % 248, np.uint8), format="rgb24")
      frame.pts, frame.time_base = int(ms), fractions.Fraction(1, 1000)
      for packet in stream.encode(frame):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)
  return path


def _levels(frames) -> list[int]:
  return [int(round(f.mean() / 8)) for f in frames]


def test_a_variable_frame_rate_keeps_its_timing(tmp_path):
  """Frames 33 ms apart, then 50, then 33: each output frame takes the frame nearest its time by the stamps (brute
  force over the known times, ties to the later), not by the count at the average rate."""
  times_ms = np.cumsum([0] + [33] * 10 + [50] * 10 + [33] * 10)
  path = _write_stamped(str(tmp_path / "vfr.mp4"), times_ms)
  got = read_input_video(path, start=0.2, end=0.95, out_fps=24.0)
  times = times_ms / 1000.0
  in_range = np.flatnonzero((times >= 0.2 - 1e-9) & (times <= 0.95 + 1e-9))
  want = in_range[_nearest(times[in_range], 24.0)].tolist()
  assert _levels(got.frames) == want
  # Timed by the count at the average rate instead (`fps` given), other frames would be taken.
  average = (len(times) - 1) / times[-1]
  assert _levels(read_input_video(path, fps=average, start=0.2, end=0.95, out_fps=24.0).frames) != want


def test_a_late_start_seeks_and_gives_the_frames_decoding_from_the_start_gives(tmp_path, monkeypatch):
  path = _write_stamped(str(tmp_path / "long.mp4"), np.arange(300) * 1000 / 30, gop=30)
  with video_io.FrameReader(path) as reader:
    frames = list(reader.frames(from_time=7.3))
    assert frames[0].index is None and frames[0].time == pytest.approx(7.3 + 1 / 60, abs=1 / 60)  # it seeked
  got = read_input_video(path, start=7.3, end=8.0, out_fps=10.0)
  whole, _, _ = video_io.read_frames_with_alpha(path)
  t = np.arange(len(whole)) / 30.0
  in_range = np.flatnonzero((t >= 7.3 - 1e-9) & (t <= 8.0 + 1e-9))
  np.testing.assert_array_equal(got.frames, whole[in_range][_nearest(t[in_range], 10.0)])
  # A seek that lands past the time (a container that seeks badly) is caught: the frames are decoded from the start.
  seek = video_io.FrameReader._seek
  monkeypatch.setattr(video_io.FrameReader, "_seek", lambda self, seconds: seek(self, seconds + 1.0))
  np.testing.assert_array_equal(read_input_video(path, start=7.3, end=8.0, out_fps=10.0).frames, got.frames)


@pytest.mark.parametrize("fps_in,fps_out,num",
                         [(30, 10, 31), (24, 10, 50), (10, 24, 7), (25, 25, 9), (29.97, 12, 40)])
def test_nearest_frame_in_time_brute_force(tmp_path, fps_in, fps_out, num):
  """A frame folder at `fps_in` read at `fps_out`: frame i holds the level i, so the levels are the choice."""
  folder = tmp_path / "frames"
  folder.mkdir()
  for i in range(num):
    cv2.imwrite(str(folder / f"f_{i}.png"), np.full((4, 4, 3), i, np.uint8))
  got = read_input_video(str(folder), fps=fps_in, out_fps=fps_out)
  np.testing.assert_array_equal(got.frames[:, 0, 0, 0], _nearest(np.arange(num) / fps_in, fps_out))


class _StampedFrame:
  """What the reader uses of a decoded PyAV frame: its stamp, and its pixels (level `value`)."""

  def __init__(self, time, value):
    self.pts, self.time, self.rotation, self.value = (None if time is None else 1), time, 0, value

  def to_ndarray(self, format):
    return np.full((4, 4, 3), self.value, np.uint8)


def test_broken_time_stamps(tmp_path, monkeypatch):
  """A stamp repeated, going back or missing counts as one frame at the average rate after the last; stamps that
  leap ahead cannot make the returned frames grow past the frame limit."""
  path = video_io.write_mp4(str(tmp_path / "v.mp4"), it.synthetic_frames(2, 16, 16), 10.0)
  stamps = [0.0, 0.1, 0.1, 0.05, None, 0.6, 0.7]
  fake = lambda self, after_seek=False: iter([_StampedFrame(t, 10 * i) for i, t in enumerate(stamps)])
  monkeypatch.setattr(video_io.FrameReader, "_decoded", fake)
  with video_io.FrameReader(path) as reader:
    assert [round(f.time, 9) for f in reader] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.6, 0.7]
  got = read_input_video(path, out_fps=10.0)
  assert got.frames[:, 0, 0, 0].tolist() == [0, 10, 20, 30, 40, 50, 50, 60]  # 0.5 s ties 0.4 and 0.6: the later
  monkeypatch.setattr(limits, "MAX_FRAMES", 5)
  with pytest.raises(UserError, match="more than 5 frames at the model's rate"):
    read_input_video(path, out_fps=10.0)


def test_a_range_with_no_frames_says_how_long_the_video_is(tmp_path):
  path = _write_stamped(str(tmp_path / "long.mp4"), np.arange(300) * 1000 / 30, gop=30)  # the last at 9966 ms
  # Seeking (the stamps' 9.966 s), and timed by the count at 30 fps (299 / 30 s).
  cases = ((dict(start=20.0), "9.966"), (dict(start=9.99), "9.966"), (dict(start=9.99, fps=30.0), "9.967"))
  for kwargs, lasts in cases:
    with pytest.raises(UserError, match=rf"--start \S+ and --end None \(the video lasts {lasts} s\)"):
      read_input_video(path, **kwargs)
  folder = tmp_path / "frames"
  folder.mkdir()
  for i in range(5):
    cv2.imwrite(str(folder / f"f_{i}.png"), np.full((4, 4, 3), i, np.uint8))
  with pytest.raises(UserError, match=r"the video lasts 0.400 s"):
    read_input_video(str(folder), fps=10.0, start=1.0)
  with pytest.raises(UserError, match="no frame lies between --start 0.31 and --end 0.39"):
    read_input_video(str(folder), fps=10.0, start=0.31, end=0.39)


@pytest.mark.parametrize("bound", ["start", "end"])
def test_a_bound_that_is_not_a_number_is_refused(tmp_path, bound):
  path = video_io.write_mp4(str(tmp_path / "v.mp4"), it.synthetic_frames(3, 16, 16), 10.0)
  with pytest.raises(UserError, match=f"--{bound} must be a finite number of seconds, got nan"):
    read_input_video(path, **{bound: float("nan")})


def test_a_clip_of_the_empty_scene_gives_its_median_and_an_image_itself(tmp_path):
  """`read_background`: a frame folder's first `PLATE_FRAMES` frames reduce to their per-pixel median (the camera's
  noise taken out: nearer the scene than any one frame), shrunk as the video's frames are (area-averaged); an image
  is the plate as it is."""
  rng = np.random.default_rng(4)
  scene = rng.integers(40, 216, (60, 80, 3)).astype(np.float32)
  folder = tmp_path / "empty"
  folder.mkdir()
  noisy = [np.clip(scene + rng.normal(0, 8, scene.shape), 0, 255).astype(np.uint8) for _ in range(9)]
  for i, frame in enumerate(noisy):
    cv2.imwrite(str(folder / f"f_{i}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
  plate = read_background(str(folder))
  assert plate.size == (60, 80) and plate.num_frames == 9
  np.testing.assert_array_equal(plate.image, np.round(np.median(np.stack(noisy), axis=0)).astype(np.uint8))
  assert np.abs(plate.image - scene).mean() < 0.6 * np.abs(noisy[0] - scene).mean()
  shrunk = read_background(str(folder), max_side=40)
  assert shrunk.size == (60, 80) and shrunk.image.shape == (30, 40, 3)
  expected = np.median(np.stack([cv2.resize(f, (40, 30), interpolation=cv2.INTER_AREA) for f in noisy]), axis=0)
  np.testing.assert_array_equal(shrunk.image, np.round(expected).astype(np.uint8))
  one = read_background(str(folder / "f_3.png"))
  assert one.num_frames == 1
  np.testing.assert_array_equal(one.image, noisy[3])
