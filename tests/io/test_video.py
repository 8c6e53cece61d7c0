"""Video IO checked against OpenCV's own decoder and writer, and crops against numpy slicing."""

from __future__ import annotations

import json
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


def _turned_video(path: str, degrees: int) -> str:
  """Two 96x48 frames with a white block in the top-left corner, stored with a display rotation of `degrees`."""
  stored = np.zeros((48, 96, 3), np.uint8)
  stored[:16, :32] = 255
  with av.open(path, "w") as container:
    stream = container.add_stream("libx264", rate=24)
    stream.width, stream.height, stream.pix_fmt = 96, 48, "yuv420p"
    stream.set_display_rotation(degrees)
    for _ in range(2):
      for packet in stream.encode(av.VideoFrame.from_ndarray(stored, format="rgb24")):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)
  return path


def _block(path: str) -> tuple[int, int, float, float, int]:
  """(width, height, mean row, mean column, count) of the white pixels of the video's first frame as read here."""
  frames, _ = video.read_video(path)
  rows, cols = np.nonzero(frames[0].mean(axis=-1) > 127)
  return frames.shape[2], frames.shape[1], float(rows.mean()), float(cols.mean()), int(rows.size)


@pytest.mark.parametrize("degrees, corner", [(90, (1, 0)), (-90, (0, 1)), (180, (1, 1)), (0, (0, 0))])
def test_a_display_rotation_is_applied(tmp_path, degrees, corner):
  """A phone's portrait video is stored on its side with a display rotation (counter-clockwise degrees): frames
  come out as players show them. The stored top-left block lands in the corner that turn takes it to ((row,
  column): 1 = bottom or right)."""
  width, height, row, col, count = _block(_turned_video(str(tmp_path / "turned.mp4"), degrees))
  assert (width, height) == ((48, 96) if degrees % 180 else (96, 48))
  assert (row > height / 2, col > width / 2) == tuple(bool(c) for c in corner)
  assert count == pytest.approx(16 * 32, rel=0.05)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Chromium is started by fork and exec
def test_display_rotation_matches_chromium(tmp_path):
  """The frames read here against the same videos drawn upright by Chromium's <video> (a player of its own)."""
  import http.server
  import functools
  import threading

  import browser_testing as bt

  executable = bt.find_chromium()
  if executable is None:
    pytest.skip("Chromium is not installed (make system-deps installs Debian's chromium)")
  names = [os.path.basename(_turned_video(str(tmp_path / f"turned_{d}.mp4"), d)) for d in (90, -90, 180)]
  (tmp_path / "page.html").write_text("""<canvas id=c></canvas><script>
window.blocks = {};
(async () => { for (const name of %s) {
  const v = document.createElement("video"); v.muted = true; v.src = name;
  await new Promise(r => v.addEventListener("loadeddata", r));
  const c = document.getElementById("c"); c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext("2d");
  let sy = 0, sx = 0, n = 0;
  // On a loaded machine the first frame can be drawn before it is painted (all black): draw again until the
  // block shows, for up to 10 s.
  for (let attempt = 0; attempt < 100 && n == 0; attempt++) {
    if (attempt) await new Promise(r => setTimeout(r, 100));
    g.drawImage(v, 0, 0);
    const d = g.getImageData(0, 0, c.width, c.height).data;
    for (let y = 0; y < c.height; y++) for (let x = 0; x < c.width; x++)
      if ((d[4 * (y * c.width + x)] + d[4 * (y * c.width + x) + 1] + d[4 * (y * c.width + x) + 2]) / 3 > 127) {
        sy += y; sx += x; n++; }
  }
  window.blocks[name] = [v.videoWidth, v.videoHeight, sy / n, sx / n, n]; } window.done = true; })();
</script>""" % json.dumps(names))
  class Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
      pass

  handler = functools.partial(Quiet, directory=str(tmp_path))
  server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
  threading.Thread(target=server.serve_forever, daemon=True).start()
  browser = bt.Chromium(executable)
  try:
    page = browser.page(200, 200)
    page.goto(f"http://127.0.0.1:{server.server_address[1]}/page.html")
    page.wait_for("window.done")
    shown = page.evaluate("window.blocks")
  finally:
    browser.close()
    server.shutdown()
  for name in names:
    width, height, row, col, count = _block(str(tmp_path / name))
    assert shown[name][:2] == [width, height], name
    np.testing.assert_allclose(shown[name][2:4], [row, col], atol=0.5, err_msg=name)
    assert shown[name][4] == pytest.approx(count, rel=0.05)


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_exif_orientation_is_applied_as_pillow_applies_it(tmp_path, suffix):
  """A camera's image stored as the sensor saw it, with an EXIF orientation tag: read upright, against Pillow's
  `ImageOps.exif_transpose` of the same file, for all eight tags."""
  import PIL.Image
  import PIL.ImageOps

  rng = np.random.default_rng(0)
  stored = cv2.resize(rng.integers(0, 255, (6, 10, 3), np.uint8), (40, 24), interpolation=cv2.INTER_NEAREST)
  for orientation in range(1, 9):
    path = str(tmp_path / f"o{orientation}{suffix}")
    image = PIL.Image.fromarray(stored)
    exif = image.getexif()
    exif[0x0112] = orientation
    image.save(path, exif=exif.tobytes(), **({"quality": 95} if suffix == ".jpg" else {}))
    with PIL.Image.open(path) as opened:
      want = np.asarray(PIL.ImageOps.exif_transpose(opened).convert("RGB")).astype(int)
    got, _ = video.read_video(path)
    assert got.shape[1:] == want.shape, orientation
    tolerance = 0 if suffix == ".png" else 8  # two JPEG decoders
    assert np.abs(got[0].astype(int) - want).max() <= tolerance, orientation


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
