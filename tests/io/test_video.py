"""Video IO checked against OpenCV's own decoder and writer, and crops against numpy slicing."""

from __future__ import annotations

import os

import av
import cv2
import numpy as np
import pytest

from blarm_jax.errors import UserError
from blarm_jax.io import video


def _smooth_frames(num_t, height, width):
  """Smooth gradients that move over time: what a lossy codec keeps well."""
  yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
  frames = [np.stack([128 + 90 * np.sin(xx / 11.0 + t / 3.0), 128 + 90 * np.cos(yy / 9.0 - t / 4.0),
                      128 + 60 * np.sin((xx + yy) / 15.0 + t / 5.0)], axis=-1) for t in range(num_t)]
  return np.clip(np.stack(frames), 0, 255).astype(np.uint8)


def _cv2_decode(path):
  cap = cv2.VideoCapture(str(path))
  fps = cap.get(cv2.CAP_PROP_FPS)
  frames = []
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
  cap.release()
  return np.stack(frames), fps


def test_write_mp4_reads_back_in_opencv(tmp_path):
  frames = _smooth_frames(12, 64, 96)
  path = tmp_path / "clip.mp4"
  video.write_mp4(path, frames, 12.5)
  decoded, fps = _cv2_decode(path)
  assert decoded.shape == frames.shape
  assert fps == pytest.approx(12.5, rel=1e-3)
  # 4:2:0 chroma and the decoder's own YUV->RGB rounding (about 1-2 levels) bound what can come back.
  assert np.abs(decoded.astype(float) - frames).mean() < 3.5
  with av.open(str(path)) as container:  # browsers play H.264 in yuv420p
    stream = container.streams.video[0]
    assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
  assert sorted(os.listdir(tmp_path)) == ["clip.mp4"]  # no temporary left behind


def test_write_mp4_pads_odd_sizes_to_even(tmp_path):
  frames = _smooth_frames(3, 33, 51)
  path = tmp_path / "odd.mp4"
  video.write_mp4(path, frames, 24)
  decoded, _ = _cv2_decode(path)
  assert decoded.shape == (3, 34, 52, 3)
  assert np.abs(decoded[:, :33, :51].astype(float) - frames).mean() < 3.5
  # Flat colors come back within a few levels per channel (catches swapped channels or ranges).
  flat = np.zeros((2, 16, 16, 3), np.uint8) + np.array([200, 128, 50], np.uint8)
  video.write_mp4(tmp_path / "flat.mp4", flat, 24)
  decoded, _ = _cv2_decode(tmp_path / "flat.mp4")
  assert np.abs(decoded.astype(float) - flat).max() <= 3


def test_read_video_matches_opencv_on_files_opencv_wrote(tmp_path):
  frames = _smooth_frames(6, 48, 64)
  path = tmp_path / "mjpg.avi"
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (64, 48))
  for f in frames:
    writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
  writer.release()
  ours, fps = video.read_video(path)
  ref, ref_fps = _cv2_decode(path)
  assert ours.shape == ref.shape == frames.shape and ours.dtype == np.uint8
  assert fps == pytest.approx(ref_fps)
  assert np.abs(ours.astype(float) - ref).mean() < 1.5
  first_two, _ = video.read_video(path, max_frames=2)
  np.testing.assert_array_equal(first_two, ours[:2])


def test_frame_folder_order_is_natural_and_alpha_is_kept(tmp_path):
  folder = tmp_path / "frames"
  folder.mkdir()
  numbers = [10, 2, 1, 33, 3]
  expected = {}
  for n in numbers:
    rgba = np.zeros((8, 10, 4), np.uint8)
    rgba[..., 0], rgba[..., 1], rgba[..., 2] = n, 2 * n, 255 - n
    rgba[..., 3] = 0
    rgba[2:6, 3:7, 3] = 200 + n
    expected[n] = rgba
    cv2.imwrite(str(folder / f"frame_{n}.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
  (folder / "notes.txt").write_text("not a frame")
  frames, alpha, fps = video.read_frames_with_alpha(folder, folder_fps=30.0)
  order = sorted(numbers)
  assert fps == 30.0
  np.testing.assert_array_equal(frames, np.stack([expected[n][..., :3] for n in order]))
  np.testing.assert_array_equal(alpha, np.stack([expected[n][..., 3] for n in order]))
  rgb_only, _ = video.read_video(folder)
  np.testing.assert_array_equal(rgb_only[:, 0, 0, 0], order)
  masks = video.read_masks(folder)
  np.testing.assert_array_equal(masks, np.stack([expected[n][..., 3] > 127 for n in order]))


def test_natural_key_sorts_numbers_by_value():
  names = ["img10.jpg", "img2.jpg", "img1.jpg", "Img3.jpg", "img02b.jpg"]
  assert sorted(names, key=video.natural_key) == ["img1.jpg", "img2.jpg", "img02b.jpg", "Img3.jpg", "img10.jpg"]


def test_grayscale_masks_and_jpeg_frames(tmp_path):
  folder = tmp_path / "masks"
  folder.mkdir()
  rng = np.random.default_rng(0)
  ref = []
  for t in range(3):
    m = (rng.random((12, 16)) > 0.5).astype(np.uint8) * 255
    cv2.imwrite(str(folder / f"{t:04d}.png"), m)
    ref.append(m > 127)
  np.testing.assert_array_equal(video.read_masks(folder), np.stack(ref))
  jpgs = tmp_path / "jpg"
  jpgs.mkdir()
  frames = _smooth_frames(2, 32, 32)
  for t, f in enumerate(frames):
    cv2.imwrite(str(jpgs / f"f{t}.jpg"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
  got, _ = video.read_video(jpgs)
  assert np.abs(got.astype(float) - frames).mean() < 3.0


# ----------------------------------------------------------------------------------------------- crops and rates


def test_crop_to_object_is_the_padded_square_slice():
  rng = np.random.default_rng(1)
  frames = rng.integers(0, 256, (2, 80, 100, 3)).astype(np.uint8)
  masks = np.zeros((2, 80, 100), bool)
  masks[0, 10:30, 20:40] = True
  masks[1, 15:25, 40:60] = True  # union: rows 10..30, cols 20..60 -> 20 x 40, center (20, 40)
  # Margin 0: a 40-pixel square from row 0, col 20; no resizing when size == side.
  np.testing.assert_array_equal(video.crop_to_object(frames, masks, 40, margin=0.0), frames[:, 0:40, 20:60])
  # Margin 0.25: a 60-pixel square from row -10, col 10, zero-padded above the image.
  padded = np.pad(frames, ((0, 0), (10, 0), (0, 0), (0, 0)))
  np.testing.assert_array_equal(video.crop_to_object(frames, masks, 60, margin=0.25), padded[:, 0:60, 10:70])
  # A white background replaces everything outside the masks, padding included.
  white = video.crop_to_object(frames, masks, 60, margin=0.25, background=(255, 255, 255))
  inside = np.pad(masks, ((0, 0), (10, 0), (0, 0)))[:, 0:60, 10:70]
  np.testing.assert_array_equal(white[inside], padded[:, 0:60, 10:70][inside])
  assert np.all(white[~inside] == 255)
  small = video.crop_to_object(frames, masks, 20, margin=0.0)
  ref = np.stack([cv2.resize(f, (20, 20), interpolation=cv2.INTER_AREA) for f in frames[:, 0:40, 20:60]])
  np.testing.assert_array_equal(small, ref)
  with pytest.raises(UserError):
    video.crop_to_object(frames, np.zeros_like(masks), 32)


def test_center_square_crop():
  frames = np.random.default_rng(2).integers(0, 256, (3, 40, 60, 3)).astype(np.uint8)
  np.testing.assert_array_equal(video.center_square_crop(frames, 40), frames[:, :, 10:50])
  tall = np.swapaxes(frames, 1, 2)
  np.testing.assert_array_equal(video.center_square_crop(tall, 40), tall[:, 10:50])


@pytest.mark.parametrize("fps_in,fps_out,num", [(30, 10, 31), (24, 10, 50), (10, 24, 7), (25, 25, 9), (29.97, 12, 40)])
def test_resample_nearest_in_time_brute_force(fps_in, fps_out, num):
  frames = np.arange(num)
  got = video.resample_frames(frames, fps_in, fps_out)
  t_in = np.arange(num) / fps_in
  expected = []
  j = 0
  while j / fps_out <= t_in[-1] + 1e-12:
    dist = np.abs(t_in - j / fps_out)
    expected.append(int(np.flatnonzero(dist <= dist.min() + 1e-12)[-1]))  # ties: the later frame
    j += 1
  np.testing.assert_array_equal(got, expected)


# ----------------------------------------------------------------------------------------------- errors


def test_bad_inputs_give_clear_errors(tmp_path):
  missing = tmp_path / "missing.mp4"
  with pytest.raises(UserError, match="no such file") as info:
    video.read_video(missing)
  assert str(missing) in str(info.value)

  text = tmp_path / "notes.mp4"
  text.write_text("this is not a video")
  with pytest.raises(UserError, match="not a readable video"):
    video.read_video(text)

  audio = tmp_path / "sound.m4a"
  with av.open(str(audio), "w") as container:
    stream = container.add_stream("aac", rate=16000)
    frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
    frame.sample_rate = 16000
    for packet in list(stream.encode(frame)) + list(stream.encode()):
      container.mux(packet)
  with pytest.raises(UserError, match="no frames"):
    video.read_video(audio)

  empty = tmp_path / "empty"
  empty.mkdir()
  with pytest.raises(UserError, match="no frames"):
    video.read_video(empty)

  broken = tmp_path / "broken"
  broken.mkdir()
  cv2.imwrite(str(broken / "f_1.png"), np.zeros((4, 4, 3), np.uint8))
  (broken / "f_2.png").write_bytes(b"\x89PNG truncated")
  with pytest.raises(UserError, match="not a readable image") as info:
    video.read_video(broken)
  assert "f_2.png" in str(info.value)

  mixed = tmp_path / "mixed"
  mixed.mkdir()
  cv2.imwrite(str(mixed / "a1.png"), np.zeros((4, 4, 3), np.uint8))
  cv2.imwrite(str(mixed / "a2.png"), np.zeros((5, 4, 3), np.uint8))
  with pytest.raises(UserError, match="differs"):
    video.read_video(mixed)

  with pytest.raises(UserError):
    video.write_mp4(tmp_path / "bad.mp4", np.zeros((2, 8, 8, 3), np.float32), 24)
  with pytest.raises(UserError):
    video.write_mp4(tmp_path / "bad.mp4", np.zeros((0, 8, 8, 3), np.uint8), 24)
  assert not (tmp_path / "bad.mp4").exists()
