"""Farthest point sampling against a brute-force numpy loop."""

from __future__ import annotations

import numpy as np
import pytest

from blarm_jax.backbones.sampling import farthest_point_sampling


def numpy_fps(points_Nx3: np.ndarray, num_samples: int, start: int = 0) -> np.ndarray:
  """Plain greedy loop: the point farthest from everything chosen so far, ties to the lowest index."""
  chosen = [start]
  for _ in range(1, num_samples):
    dists = np.array([min(float(np.sum((p - points_Nx3[c]) ** 2)) for c in chosen) for p in points_Nx3])
    chosen.append(int(np.argmax(dists)))
  return np.array(chosen)


@pytest.mark.parametrize("num_points,num_samples", [(50, 10), (120, 40), (7, 7)])
def test_matches_bruteforce_loop(num_points, num_samples):
  rng = np.random.default_rng(num_points)
  points_Nx3 = rng.normal(size=(num_points, 3)).astype(np.float32)
  got = np.asarray(farthest_point_sampling(points_Nx3, num_samples))
  np.testing.assert_array_equal(got, numpy_fps(points_Nx3.astype(np.float64), num_samples))


def test_batched_and_start_index():
  rng = np.random.default_rng(3)
  points_2x3xNx3 = rng.uniform(-1, 1, size=(2, 3, 40, 3)).astype(np.float32)
  got = np.asarray(farthest_point_sampling(points_2x3xNx3, 12, start_index=5))
  assert got.shape == (2, 3, 12) and got.dtype == np.int32
  for i in range(2):
    for j in range(3):
      np.testing.assert_array_equal(got[i, j], numpy_fps(points_2x3xNx3[i, j].astype(np.float64), 12, 5))


def test_duplicates_and_ties_pick_lowest_index():
  # A square's corners, each twice: after corner 0 the opposite corner (2) is farthest, then 1 and 3 tie and the
  # lower index wins; then every point is at distance 0 and the loop, like torch_cluster's, returns index 0.
  square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
  points = np.concatenate([square, square])
  got = np.asarray(farthest_point_sampling(points, 6))
  np.testing.assert_array_equal(got, [0, 2, 1, 3, 0, 0])
  np.testing.assert_array_equal(got, numpy_fps(points.astype(np.float64), 6))


def test_rejects_too_many_samples():
  with pytest.raises(ValueError):
    farthest_point_sampling(np.zeros((4, 3), np.float32), 5)
