"""ActionBench metrics against closed forms, brute-force numpy and OpenCV; skinning statistics; image metrics."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from blarm_jax.errors import UserError
from blarm_jax.eval import icp, metrics
from blarm_jax.geometry import unit_box_transform

# ICP on 200-point subsets, as in test_icp.py: the jitted ICP compiles once for the whole session.
SMALL = metrics.Protocol(num_samples=600, icp_points=200, num_queries=300)


def _brute_nn(queries_Qx3: np.ndarray, points_Px3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  dist_QxP = np.linalg.norm(queries_Qx3[:, None, :] - points_Px3[None, :, :], axis=-1)
  return dist_QxP.min(axis=1), dist_QxP.argmin(axis=1)


def _brute_chamfer(a_Nx3: np.ndarray, b_Mx3: np.ndarray) -> float:
  return float(_brute_nn(a_Nx3, b_Mx3)[0].mean() + _brute_nn(b_Mx3, a_Nx3)[0].mean())


def _brute_motion(pred_TxNx3: np.ndarray, gt_TxMx3: np.ndarray) -> float:
  pred_of_gt = _brute_nn(gt_TxMx3[0], pred_TxNx3[0])[1]
  gt_of_pred = _brute_nn(pred_TxNx3[0], gt_TxMx3[0])[1]
  gt_side = np.mean([np.linalg.norm(pred_TxNx3[t, pred_of_gt] - gt_TxMx3[t], axis=-1) for t in range(len(gt_TxMx3))])
  pred_side = np.mean([np.linalg.norm(gt_TxMx3[t, gt_of_pred] - pred_TxNx3[t], axis=-1)
                       for t in range(len(gt_TxMx3))])
  return float(gt_side + pred_side)


def _asymmetric_frames(num_frames: int, num_points: int, seed: int) -> np.ndarray:
  """A rigid, asymmetric cloud that rotates and drifts over time (tracked): TxNx3."""
  rng = np.random.default_rng(seed)
  cloud = rng.uniform(-0.5, 0.5, (num_points, 3)) * np.array([1.0, 0.6, 0.3])
  frames = []
  for t in range(num_frames):
    rot = Rotation.from_euler("zy", [12.0 * t, 5.0 * t], degrees=True).as_matrix()
    frames.append(cloud @ rot.T + np.array([0.03 * t, 0.0, -0.02 * t]))
  return np.stack(frames)


def _similarity(points_Nx3: np.ndarray, rotation, scale, translation) -> np.ndarray:
  return (points_Nx3 * scale) @ rotation.T + translation


def _plane_grid(spacing: float, size: int, z: float) -> np.ndarray:
  xs = np.arange(size) * spacing
  gx, gy = np.meshgrid(xs, xs, indexing="ij")
  return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)


# --- chamfer and motion chamfer --------------------------------------------------------------------------------


def test_chamfer_of_parallel_grids_is_twice_the_offset():
  # Every point's nearest neighbour on the other plane is the one straight across (offset < spacing).
  grid_a, grid_b = _plane_grid(0.1, 30, 0.0), _plane_grid(0.1, 30, 0.037)
  assert metrics.chamfer(grid_a, grid_b, num_queries=200) == pytest.approx(2 * 0.037, rel=1e-9)
  assert metrics.chamfer(grid_a, grid_a) == 0.0


def test_chamfer_matches_brute_force():
  rng = np.random.default_rng(0)
  a, b = rng.normal(size=(300, 3)), rng.normal(size=(250, 3)) * 1.3 + 0.2
  assert metrics.chamfer(a, b, num_queries=0) == pytest.approx(_brute_chamfer(a, b), rel=1e-9)
  # With fewer queries, each side's queries are a seeded subset of its points, searched against the *full* other.
  pred_q, gt_q = a[icp.subset_indices(300, 100, 7)], b[icp.subset_indices(250, 100, 8)]
  expected = _brute_nn(gt_q, a)[0].mean() + _brute_nn(pred_q, b)[0].mean()
  assert metrics.chamfer(a, b, num_queries=100, seed=7) == pytest.approx(expected, rel=1e-9)


def test_motion_chamfer_matches_brute_force_and_closed_form():
  rng = np.random.default_rng(1)
  pred = rng.normal(size=(4, 60, 3))
  gt = rng.normal(size=(4, 45, 3))
  assert metrics.motion_chamfer(pred, gt) == pytest.approx(_brute_motion(pred, gt), rel=1e-9)
  # The same tracked points, drifting by v_t: frame-0 correspondences are exact, each error is |v_t| both ways.
  offsets_T = np.array([0.0, 0.1, 0.25, 0.4])
  moved = gt + offsets_T[:, None, None] * np.array([0.0, 0.6, 0.8])
  assert metrics.motion_chamfer(moved, gt) == pytest.approx(2 * offsets_T.mean(), rel=1e-9)


# --- CD-3D, CD-4D, CD-Motion ------------------------------------------------------------------------------------


def test_identical_sequences_score_zero():
  frames = _asymmetric_frames(3, 400, seed=2)
  assert metrics.cd_3d(frames, frames, protocol=SMALL) < 1e-3
  assert metrics.cd_4d(frames, frames, protocol=SMALL) < 1e-3
  assert metrics.cd_motion(frames, frames, protocol=SMALL) < 1e-3


def test_a_copy_moved_by_a_similarity_scores_zero_after_alignment():
  gt = _asymmetric_frames(3, 400, seed=3)
  rotation = Rotation.from_rotvec(np.deg2rad(30.0) * np.array([0.36, -0.48, 0.8])).as_matrix()
  scale, translation = np.array([1.15, 1.15, 1.15]), np.array([0.1, 0.2, -0.15])
  # The prediction is the ground truth seen through the inverse transform: the ICP has to find (R, s, t).
  pred = np.stack([((g - translation) @ rotation) / scale for g in gt])
  assert metrics.chamfer(pred[0], gt[0]) > 0.1
  assert metrics.cd_3d(pred, gt, protocol=SMALL) < 2e-3
  assert metrics.cd_4d(pred, gt, protocol=SMALL) < 2e-3
  assert metrics.cd_motion(pred, gt, protocol=SMALL) < 2e-3


def test_cd_4d_and_motion_see_drift_that_cd_3d_aligns_away():
  gt = _asymmetric_frames(3, 400, seed=4)
  drift_Tx3 = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.08, 0.06]])
  pred = gt + drift_Tx3[:, None, :]
  # Per-frame ICP removes each frame's translation; the frame-0 ICP (the identity here) leaves the drift.
  assert metrics.cd_3d(pred, gt, protocol=SMALL) < 2e-3
  expected_4d = np.mean([_brute_chamfer(p, g) for p, g in zip(pred, gt)])
  assert metrics.cd_4d(pred, gt, protocol=SMALL) == pytest.approx(expected_4d, rel=2e-2, abs=1e-3)
  expected_motion = 2 * np.linalg.norm(drift_Tx3, axis=1).mean()
  assert metrics.cd_motion(pred, gt, protocol=SMALL) == pytest.approx(expected_motion, rel=2e-2, abs=1e-3)


def test_cd_3d_matches_brute_force_given_its_alignments():
  gt = _asymmetric_frames(2, 300, seed=5)
  pred = gt * 0.97 + 0.01 * np.random.default_rng(6).normal(size=gt.shape)
  sims = metrics.frame_icps(pred, gt, SMALL)
  expected = np.mean([_brute_chamfer(np.asarray(icp.apply_similarity(s, p), np.float64), g)
                      for s, p, g in zip(sims, pred, gt)])
  exhaustive = dataclasses.replace(SMALL, num_queries=0)
  assert metrics.cd_3d(pred, gt, protocol=exhaustive) == pytest.approx(expected, rel=1e-5)


# --- sampling and score_sequence --------------------------------------------------------------------------------


def _two_triangles(area_ratio: float) -> tuple[np.ndarray, np.ndarray]:
  verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3 + area_ratio, 0, 0], [3, 1, 0]], np.float64)
  return verts, np.array([[0, 1, 2], [3, 4, 5]])


def test_barycentric_samples_are_area_weighted_and_uniform():
  verts, faces = _two_triangles(3.0)
  face_idx, bary = metrics.barycentric_samples(verts, faces, 40_000, seed=0)
  assert np.mean(face_idx == 1) == pytest.approx(0.75, abs=0.01)
  np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
  assert np.all(bary >= 0)
  # Uniform on a triangle: each barycentric coordinate has mean 1/3 and variance 1/18.
  np.testing.assert_allclose(bary.mean(axis=0), 1 / 3, atol=0.01)
  np.testing.assert_allclose(bary.var(axis=0), 1 / 18, atol=0.003)


def test_tracked_samples_follow_a_rigid_motion():
  mesh = trimesh.creation.box(extents=[1.0, 0.5, 0.2])
  rot = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix()
  verts = np.stack([mesh.vertices, mesh.vertices @ rot.T + 1.0])
  tracked = metrics.sample_tracked(verts, mesh.faces, 500, seed=1)
  np.testing.assert_allclose(tracked[1], tracked[0] @ rot.T + 1.0, atol=1e-12)
  # The points lie on the box's surface: one coordinate sits on a face plane.
  on_face = np.isclose(np.abs(tracked[0]) / (np.array([1.0, 0.5, 0.2]) / 2), 1.0, atol=1e-9).any(axis=1)
  assert on_face.all()


def test_sample_frames_seeds_each_frame_like_the_protocol():
  mesh = trimesh.creation.icosphere(subdivisions=1)
  verts = np.stack([mesh.vertices, mesh.vertices])
  frames = metrics.sample_frames(verts, mesh.faces, 100, seed=44)
  for t in range(2):
    expected, _ = trimesh.sample.sample_surface(mesh, 100, seed=44 + t)
    np.testing.assert_allclose(frames[t], expected, atol=1e-12)
  assert not np.allclose(frames[0], frames[1])


def test_surfaces_from_mesh_gives_tracked_points_and_unit_normals():
  verts, faces = _two_triangles(1.0)
  surfaces = metrics.surfaces_from_mesh(np.stack([verts, verts + [0, 0, 2.0]]), faces, 50, seed=0)
  assert surfaces.shape == (2, 50, 6)
  np.testing.assert_allclose(surfaces[1, :, :3] - surfaces[0, :, :3], np.tile([0, 0, 2.0], (50, 1)), atol=1e-6)
  np.testing.assert_allclose(np.abs(surfaces[..., 5]), 1.0, atol=1e-6)


def _bent_box_sequence(num_frames: int) -> tuple[np.ndarray, np.ndarray]:
  mesh = trimesh.creation.box(extents=[1.0, 0.4, 0.2]).subdivide().subdivide()
  rest = np.asarray(mesh.vertices) + np.array([0.5, 0.0, 0.0])
  rest[:, 1] += 0.3 * rest[:, 0] ** 2  # asymmetric
  frames = []
  for t in range(num_frames):
    angle = np.deg2rad(15.0 * t) * np.clip(rest[:, 0] - 0.4, 0, None)
    x, y = rest[:, 0], rest[:, 1]
    frames.append(np.stack([x * np.cos(angle) - y * np.sin(angle), x * np.sin(angle) + y * np.cos(angle),
                            rest[:, 2]], axis=1))
  return np.stack(frames), np.asarray(mesh.faces)


def test_score_sequence_paper_convention_is_the_unit_box_times_100():
  verts, faces = _bent_box_sequence(3)
  gt = metrics.surfaces_from_mesh(verts, faces, 600, seed=9)
  # The same sequence with the ground truth's frame 0 in the unit box: its raw numbers are the paper's / 100.
  center, scale = unit_box_transform(gt[0, :, :3])
  verts_unit = (verts - center) * scale
  gt_unit = np.concatenate([(gt[..., :3] - center) * scale, gt[..., 3:]], axis=-1)
  pred_unit = verts_unit.copy()
  pred_unit[1:] += np.array([0.0, 0.08, 0.0])
  unit = metrics.score_sequence(pred_unit, faces, gt_unit, protocol=SMALL, conventions=("actionbench",))
  assert unit["cd_4d"] > 1.2 * unit["cd_3d"]
  # The original, 7x larger and shifted: different raw numbers, the paper's numbers are those of the unit box.
  pred = pred_unit / scale * 7.0 + 3.0
  big_gt = np.concatenate([gt_unit[..., :3] / scale * 7.0 + 3.0, gt_unit[..., 3:]], axis=-1)
  scores = metrics.score_sequence(pred, faces, big_gt, protocol=SMALL)
  for name in ("cd_3d", "cd_4d", "cd_motion"):
    assert scores[f"paper_{name}"] == pytest.approx(100 * unit[name], rel=2e-3), name
    assert scores[name] > 2 * unit[name], name
  paper_only = metrics.score_sequence(pred, faces, big_gt, protocol=SMALL, conventions=("paper",))
  assert paper_only == {k: v for k, v in scores.items() if k.startswith("paper_")}


def test_score_sequence_of_the_ground_truth_mesh_is_at_the_sampling_floor():
  verts, faces = _bent_box_sequence(3)
  gt = metrics.surfaces_from_mesh(verts, faces, 600, seed=9)
  scores = metrics.score_sequence(verts, faces, gt, protocol=SMALL, conventions=("actionbench",))
  # Two independent 600-point samplings of one surface: their chamfer is the sampling floor, and the tracked
  # points of an identical animation keep their frame-0 partners, so CD-4D and CD-Motion stay there too.
  floor = metrics.chamfer(metrics.sample_surface(verts[0], faces, 600, seed=1), gt[0], num_queries=0)
  for name in ("cd_3d", "cd_4d", "cd_motion"):
    assert scores[name] < 1.5 * floor, name
  assert set(scores) == {"cd_3d", "cd_4d", "cd_motion"}


def test_score_sequence_rejects_bad_inputs():
  verts, faces = _bent_box_sequence(2)
  gt = metrics.surfaces_from_mesh(verts, faces, 100, seed=0)
  with pytest.raises(UserError, match="frames"):
    metrics.score_sequence(verts, faces, gt[:1], protocol=SMALL)
  with pytest.raises(UserError, match="face indices"):
    metrics.score_sequence(verts, faces + 1000, gt, protocol=SMALL)
  with pytest.raises(UserError, match="conventions"):
    metrics.score_sequence(verts, faces, gt, protocol=SMALL, conventions=("other",))


# --- skinning statistics ----------------------------------------------------------------------------------------


def test_active_component_counts():
  weights = np.array([
      [1.0, 0.0, 0.0, 0.0],
      [0.5, 0.495, 0.005, 0.0],  # 0.005 is below the threshold
      [0.0, 0.98, 0.02, 0.0],
  ])
  assert metrics.active_components_per_vertex(weights) == pytest.approx((1 + 2 + 2) / 3)
  assert metrics.active_components_per_shape(weights) == 3  # components 0, 1, 2; never component 3
  batch = np.stack([weights, np.eye(4)[[0, 0, 0]]])
  np.testing.assert_allclose(metrics.active_components_per_vertex(batch), [5 / 3, 1.0])
  np.testing.assert_array_equal(metrics.active_components_per_shape(batch), [3, 1])


# --- images -----------------------------------------------------------------------------------------------------


def _noisy_pair(shape, seed: int) -> tuple[np.ndarray, np.ndarray]:
  rng = np.random.RandomState(seed)
  a = rng.randint(0, 256, shape).astype(np.uint8)
  b = np.clip(a.astype(int) + rng.randint(-40, 41, shape), 0, 255).astype(np.uint8)
  return a, b


def test_psnr_closed_form_and_opencv():
  a = np.full((8, 9, 3), 100, np.uint8)
  assert metrics.psnr(a, a + 5) == pytest.approx(20 * np.log10(255 / 5))
  assert metrics.psnr(a, a) == np.inf
  x, y = _noisy_pair((20, 24, 3), seed=0)
  assert metrics.psnr(x, y) == pytest.approx(cv2.PSNR(x, y), rel=1e-9)
  np.testing.assert_allclose(metrics.psnr(np.stack([x, x]), np.stack([y, x])), [cv2.PSNR(x, y), np.inf])


def _structured_pair(seed: int) -> tuple[np.ndarray, np.ndarray]:
  """A smooth image and a copy with noise growing left to right: SSIM depends on the window's size and weights."""
  rng = np.random.RandomState(seed)
  image = cv2.resize(rng.randint(0, 256, (6, 5, 3)).astype(np.uint8), (36, 40), interpolation=cv2.INTER_CUBIC)
  amplitude = np.linspace(0, 60, 36)[None, :, None]
  noisy = np.clip(image + rng.normal(size=image.shape) * amplitude, 0, 255).astype(np.uint8)
  return image, noisy


@pytest.mark.parametrize("pair", [_noisy_pair((40, 36, 3), seed=1), _structured_pair(seed=2)])
def test_ssim_matches_opencv_on_the_valid_region(pair):
  a, b = pair
  quality = cv2.quality.QualitySSIM_create(a)
  quality.compute(b)
  # OpenCV's map covers the whole image (reflected borders); the window fits inside from 5 pixels in.
  opencv_map = quality.getQualityMap()[5:-5, 5:-5]
  assert metrics.ssim(a, b) == pytest.approx(float(opencv_map.mean()), abs=1e-5)


def test_ssim_closed_forms():
  # Constant images a and b: the structure terms are C2 / C2, so SSIM = (2ab + C1) / (a^2 + b^2 + C1).
  c1 = (0.01 * 255) ** 2
  a, b = np.full((16, 16, 1), 90, np.uint8), np.full((16, 16, 1), 140, np.uint8)
  assert metrics.ssim(a, b) == pytest.approx((2 * 90 * 140 + c1) / (90 ** 2 + 140 ** 2 + c1))
  x, _ = _noisy_pair((20, 20, 3), seed=2)
  assert metrics.ssim(x, x) == pytest.approx(1.0)
  assert metrics.ssim(x, 255 - x) < 0


def test_mask_iou_closed_form():
  a = np.zeros((10, 10), bool)
  b = np.zeros((10, 10), bool)
  a[0:4, 0:5] = True  # 20 pixels
  b[2:6, 3:8] = True  # 20 pixels, overlap rows 2-3, cols 3-4: 4 pixels
  assert metrics.mask_iou(a, b) == pytest.approx(4 / 36)
  assert metrics.mask_iou(a, a) == 1.0
  assert metrics.mask_iou(np.zeros_like(a), np.zeros_like(a)) == 1.0
  np.testing.assert_allclose(metrics.mask_iou(np.stack([a, a]), np.stack([b, ~a])), [4 / 36, 0.0])
