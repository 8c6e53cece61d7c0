"""Lucas-Kanade flow against images whose motion is known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from blarm_jax.backbones.small import FLOW_CLIP_PX, pixel_channels
from blarm_jax.ops.flow import lucas_kanade

H = W = 48


def _pattern(dx: float, dy: float, size: int = H) -> np.ndarray:
  """A smooth image translated by (dx, dy) pixels (x along columns, y along rows), evaluated exactly."""
  yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
  x, y = xx - dx, yy - dy
  return 0.5 + 0.2 * np.sin(0.3 * x + 0.1 * y) + 0.15 * np.cos(0.17 * y - 0.2 * x) + 0.1 * np.sin(0.25 * y)


@pytest.mark.parametrize("dx,dy", [(0.5, -0.3), (-0.8, 0.6), (0.0, 1.0)])
def test_recovers_a_known_subpixel_translation(dx, dy):
  flow = np.asarray(lucas_kanade(_pattern(0, 0)[None], _pattern(dx, dy)[None]))[0]
  inner = flow[8:-8, 8:-8]
  np.testing.assert_allclose(inner[..., 0], dx, atol=0.1)
  np.testing.assert_allclose(inner[..., 1], dy, atol=0.1)
  assert abs(np.mean(inner[..., 0]) - dx) < 0.03 and abs(np.mean(inner[..., 1]) - dy) < 0.03


def test_rotation_gives_the_rotational_field():
  # A small rotation by theta about the image centre moves (x, y) by theta * (-(y - c), x - c).
  size, theta = 48, np.radians(2.0)
  c = (size - 1) / 2
  yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
  def img(angle):
    cos, sin = np.cos(-angle), np.sin(-angle)
    x = cos * (xx - c) - sin * (yy - c)
    y = sin * (xx - c) + cos * (yy - c)
    return 0.5 + 0.2 * np.sin(0.3 * x + 0.1 * y) + 0.15 * np.cos(0.17 * y - 0.2 * x) + 0.1 * np.sin(0.25 * y)
  flow = np.asarray(lucas_kanade(img(0.0)[None], img(theta)[None]))[0]
  basis = np.stack([-(yy - c), xx - c], axis=-1)  # the field of a unit rotation
  inner = (slice(10, -10), slice(10, -10))
  # Pixel by pixel the estimate is noisy where the pattern is locally one-directional; the field as a whole is
  # the rotation's: its least-squares angle, and the median error against theta * basis.
  theta_hat = np.sum(flow[inner] * basis[inner]) / np.sum(basis[inner] ** 2)
  assert abs(theta_hat - theta) < 0.1 * theta
  assert np.median(np.linalg.norm(flow[inner] - theta * basis[inner], axis=-1)) < 0.15


def test_a_still_image_has_no_flow_and_leading_axes_are_independent():
  a, b = _pattern(0, 0), _pattern(0.5, 0)
  flow = np.asarray(lucas_kanade(np.stack([a, a]), np.stack([a, b])))
  np.testing.assert_allclose(flow[0], 0.0, atol=1e-6)
  single = np.asarray(lucas_kanade(a[None], b[None]))[0]
  np.testing.assert_allclose(flow[1], single, atol=1e-6)
  with pytest.raises(ValueError, match="odd"):
    lucas_kanade(a[None], b[None], window=4)


def test_pixel_channels_carry_the_flow_from_the_previous_frame():
  # Frames translated by 0.5 px per frame along x: flow channels ~ (0.5, 0) / 2 from frame 1 on, zero at frame 0.
  gray = np.stack([_pattern(0.5 * t, 0.0) for t in range(4)])
  frames = np.clip(np.round(np.repeat(gray[..., None], 3, axis=-1) * 255), 0, 255).astype(np.uint8)[None]
  ch = np.asarray(pixel_channels(frames, frame_difference=True, flow=True))
  assert ch.shape == (1, 4, H, W, 8)
  np.testing.assert_array_equal(ch[0, 0, ..., 6:], 0.0)
  inner = ch[0, 1:, 8:-8, 8:-8, 6:]
  # The damping (FLOW_DAMPING) shrinks the estimate a little: within 20% of the shift.
  assert abs(np.median(inner[..., 0]) - 0.25) < 0.05 and abs(np.median(inner[..., 1])) < 0.03
  assert np.abs(ch[..., 6:]).max() <= FLOW_CLIP_PX / 2
  # The first six channels are those without flow.
  np.testing.assert_array_equal(ch[..., :6], np.asarray(pixel_channels(frames, frame_difference=True)))
