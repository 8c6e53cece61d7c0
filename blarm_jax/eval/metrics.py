"""ActionBench geometry metrics (CD-3D, CD-4D, CD-Motion), skinning statistics and image metrics.

The ActionBench protocol (its `actionbench/` folder; the BLARM paper, appendix B, follows it):
  * Ground truth: a tracked point cloud per frame, `surfaces.npy` (T, M, 6) = xyz + normal (only xyz is used).
  * Prediction: one mesh per frame with shared faces; 100,000 surface points are drawn per frame by area
    (trimesh's sampler, seed + t for frame t).
  * ICP (`icp.icp_align`) moves the prediction onto the ground truth; it sees 10,000-point subsets of both clouds
    drawn with one seeded permutation shared by all frames.
  * Chamfer (`chamfer`): mean Euclidean NN distance each way, summed; 10,000 query points per side against KD-trees
    of the full clouds.
  * CD-3D: one ICP per frame, chamfer averaged over frames. CD-4D: the frame-0 ICP applied to every frame.
    CD-Motion: the prediction is sampled once more with one set of face indices and barycentric coordinates for
    all frames (tracked points), moved by the frame-0 ICP; NN correspondences between prediction and ground truth
    are found on frame 0 only, both ways; the L2 error of those pairs is averaged over points and frames, and the
    two directions are summed.

Two conventions come out of `score_sequence`:
  * "actionbench": the protocol on the clouds as given, no scale factor (their leaderboard's numbers).
  * "paper": the BLARM paper's numbers. Every frame of both clouds is first moved by the one transform that
    centers the ground truth's frame-0 bounding box at the origin and scales its longest side to 1 (the paper's
    normalization, appendix C, taken from the ground truth so a prediction is never rescaled by its own errors);
    the whole protocol (ICP included, whose Adam steps are in absolute units) is then run again, and the three
    distances are multiplied by 100.

Deviations (documented where they happen): the synchronized (tracked) sampling draws its face indices and
barycentric coordinates with numpy, not torch, so its points differ from the reference code's draw of the same
distribution; the frame-0 ICP used by CD-4D and CD-Motion is the per-frame ICP of frame 0 (the reference code fits
the same problem twice); `Protocol.icp_points` can be lowered where the 10,000-point ICP is too slow (CPU).

Everything here is numpy/scipy except the ICP, which runs in JAX.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os

import jax
import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from blarm_jax.errors import UserError
from blarm_jax.eval.icp import Similarity, icp_align, subset_indices
from blarm_jax.geometry import unit_box_transform


@dataclasses.dataclass(frozen=True)
class Protocol:
  """Sampling and ICP settings; the defaults are ActionBench's."""
  num_samples: int = 100_000  # surface points per predicted frame
  icp_points: int = 10_000  # subset size the ICP sees (one permutation shared by all frames)
  num_queries: int = 10_000  # chamfer query points per side
  icp_iters: int = 200
  icp_lr: float = 0.01
  seed: int = 44


# The protocol with the ICP cut to 256-point subsets, for CPUs: the 10,000-point ICP costs ~1e13 distance
# evaluations per 16-frame sequence (hours on two cores, seconds on an accelerator); 256 points score a sequence in
# seconds. Sampling and chamfer are unchanged. The noisier fit reads high: on the tube of
# experiments/bench/eval_speed.py, CD-3D is ~15% above the 1024-point value (experiments/results/eval_speed.json).
CPU_PROTOCOL = Protocol(icp_points=256)


# ---------------------------------------------------------------------------------------------------------------
# Input checks.


def _points(array, name: str, ndim: int) -> np.ndarray:
  """float64 xyz (the first 3 of >=3 channels) of an array with `ndim` axes; a UserError names `name` otherwise."""
  array = np.asarray(array)
  if array.ndim != ndim or array.shape[-1] < 3:
    raise UserError(f"expected an array of {ndim} axes ending in >= 3 coordinates, got shape {array.shape}", name)
  points = array[..., :3].astype(np.float64)
  if not np.isfinite(points).all():
    raise UserError("contains NaN or infinite coordinates", name)
  if points.shape[-2] == 0:
    raise UserError("has no points", name)
  return points


def _same_frames(pred_TxNx3: np.ndarray, gt_TxMx3: np.ndarray) -> None:
  if pred_TxNx3.shape[0] != gt_TxMx3.shape[0]:
    raise UserError(f"prediction has {pred_TxNx3.shape[0]} frames, ground truth {gt_TxMx3.shape[0]}", "prediction")


def _mesh_frames(verts_TxVx3, faces_Fx3, name: str) -> tuple[np.ndarray, np.ndarray]:
  verts_TxVx3 = _points(verts_TxVx3, name, 3)
  faces_Fx3 = np.asarray(faces_Fx3)
  if faces_Fx3.ndim != 2 or faces_Fx3.shape[1] != 3 or len(faces_Fx3) == 0:
    raise UserError(f"faces must be a non-empty (F, 3) array, got shape {faces_Fx3.shape}", name)
  if faces_Fx3.min() < 0 or faces_Fx3.max() >= verts_TxVx3.shape[1]:
    raise UserError(f"face indices outside [0, {verts_TxVx3.shape[1]})", name)
  return verts_TxVx3, faces_Fx3.astype(np.int64)


# ---------------------------------------------------------------------------------------------------------------
# Surface sampling.


def sample_surface(verts_Vx3, faces_Fx3, num_points: int, seed: int) -> np.ndarray:
  """Area-weighted surface samples of one mesh with trimesh's sampler (as the protocol draws them): Nx3."""
  mesh = trimesh.Trimesh(np.asarray(verts_Vx3, np.float64), np.asarray(faces_Fx3), process=False)
  points, _ = trimesh.sample.sample_surface(mesh, count=num_points, seed=seed)
  return np.asarray(points)


def sample_frames(verts_TxVx3, faces_Fx3, num_points: int, seed: int) -> np.ndarray:
  """Independent samples of every frame (frame t seeded with seed + t): TxNx3."""
  verts_TxVx3, faces_Fx3 = _mesh_frames(verts_TxVx3, faces_Fx3, "prediction")
  return np.stack([sample_surface(v, faces_Fx3, num_points, seed + t) for t, v in enumerate(verts_TxVx3)])


def barycentric_samples(verts_Vx3, faces_Fx3, num_points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
  """Face indices (N,) drawn by area and uniform barycentric coordinates (N, 3) on one mesh.

  Uses the square-root trick: for u, v ~ U(0, 1), (1 - sqrt(u), sqrt(u) (1 - v), sqrt(u) v) is uniform on the
  triangle.
  """
  verts_Vx3 = np.asarray(verts_Vx3, np.float64)
  faces_Fx3 = np.asarray(faces_Fx3, np.int64)
  tri_Fx3x3 = verts_Vx3[faces_Fx3]
  areas_F = 0.5 * np.linalg.norm(np.cross(tri_Fx3x3[:, 1] - tri_Fx3x3[:, 0], tri_Fx3x3[:, 2] - tri_Fx3x3[:, 0]), axis=1)
  if not areas_F.sum() > 0:
    raise UserError("the mesh has zero surface area", "prediction")
  rng = np.random.default_rng(seed)
  face_idx_N = rng.choice(len(faces_Fx3), size=num_points, p=areas_F / areas_F.sum())
  u_N, v_N = rng.random(num_points), rng.random(num_points)
  root_N = np.sqrt(u_N)
  bary_Nx3 = np.stack([1.0 - root_N, root_N * (1.0 - v_N), root_N * v_N], axis=1)
  return face_idx_N, bary_Nx3


def points_on_frames(verts_TxVx3, faces_Fx3, face_idx_N, bary_Nx3) -> np.ndarray:
  """The points with fixed face indices and barycentric coordinates on every frame: TxNx3."""
  corners_TxNx3x3 = np.asarray(verts_TxVx3, np.float64)[:, np.asarray(faces_Fx3)[face_idx_N]]
  return np.einsum("tnkd,nk->tnd", corners_TxNx3x3, bary_Nx3)


def sample_tracked(verts_TxVx3, faces_Fx3, num_points: int, seed: int) -> np.ndarray:
  """Tracked surface points: one draw on frame 0 (by its areas) carried to every frame: TxNx3."""
  verts_TxVx3, faces_Fx3 = _mesh_frames(verts_TxVx3, faces_Fx3, "prediction")
  face_idx_N, bary_Nx3 = barycentric_samples(verts_TxVx3[0], faces_Fx3, num_points, seed)
  return points_on_frames(verts_TxVx3, faces_Fx3, face_idx_N, bary_Nx3)


def surfaces_from_mesh(verts_TxVx3, faces_Fx3, num_points: int = 100_000, seed: int = 0) -> np.ndarray:
  """Ground truth in ActionBench's `surfaces.npy` layout from an animated mesh: tracked xyz + unit normal, TxNx6."""
  verts_TxVx3, faces_Fx3 = _mesh_frames(verts_TxVx3, faces_Fx3, "ground truth")
  face_idx_N, bary_Nx3 = barycentric_samples(verts_TxVx3[0], faces_Fx3, num_points, seed)
  points_TxNx3 = points_on_frames(verts_TxVx3, faces_Fx3, face_idx_N, bary_Nx3)
  tri_TxNx3x3 = verts_TxVx3[:, faces_Fx3[face_idx_N]]
  normals_TxNx3 = np.cross(tri_TxNx3x3[:, :, 1] - tri_TxNx3x3[:, :, 0], tri_TxNx3x3[:, :, 2] - tri_TxNx3x3[:, :, 0])
  norms_TxNx1 = np.linalg.norm(normals_TxNx3, axis=-1, keepdims=True)
  normals_TxNx3 = normals_TxNx3 / np.where(norms_TxNx1 > 0, norms_TxNx1, 1.0)
  return np.concatenate([points_TxNx3, normals_TxNx3], axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# Distances.


def _mean_nn_distance(queries_Qx3: np.ndarray, tree: cKDTree) -> float:
  distances_Q, _ = tree.query(queries_Qx3, workers=-1)
  return float(np.mean(distances_Q))


def _chamfer_trees(pred_Nx3, gt_Mx3, pred_tree: cKDTree, gt_tree: cKDTree, num_queries: int, seed: int) -> float:
  # As the protocol: prediction queries from a seed-`seed` permutation, ground-truth queries from seed + 1.
  pred_queries = pred_Nx3[subset_indices(len(pred_Nx3), num_queries, seed)]
  gt_queries = gt_Mx3[subset_indices(len(gt_Mx3), num_queries, seed + 1)]
  return _mean_nn_distance(gt_queries, pred_tree) + _mean_nn_distance(pred_queries, gt_tree)


def chamfer(pred_Nx3, gt_Mx3, *, num_queries: int = 10_000, seed: int = 44) -> float:
  """Chamfer score: mean Euclidean NN distance of query points of each cloud to the *full* other cloud, summed.

  Each side contributes `num_queries` query points (all if it has no more; <= 0 means all), drawn by seeded
  permutations (seed for the prediction, seed + 1 for the ground truth).
  """
  pred_Nx3 = _points(pred_Nx3, "prediction", 2)
  gt_Mx3 = _points(gt_Mx3, "ground truth", 2)
  return _chamfer_trees(pred_Nx3, gt_Mx3, cKDTree(pred_Nx3), cKDTree(gt_Mx3), num_queries, seed)


def motion_chamfer(pred_tracked_TxNx3, gt_tracked_TxMx3) -> float:
  """Tracked error of frame-0 NN correspondences, both ways, averaged over points and frames and summed (no ICP)."""
  pred_TxNx3 = _points(pred_tracked_TxNx3, "prediction", 3)
  gt_TxMx3 = _points(gt_tracked_TxMx3, "ground truth", 3)
  _same_frames(pred_TxNx3, gt_TxMx3)
  _, pred_of_gt_M = cKDTree(pred_TxNx3[0]).query(gt_TxMx3[0], workers=-1)
  _, gt_of_pred_N = cKDTree(gt_TxMx3[0]).query(pred_TxNx3[0], workers=-1)
  gt_side = np.linalg.norm(pred_TxNx3[:, pred_of_gt_M] - gt_TxMx3, axis=-1).mean()
  pred_side = np.linalg.norm(gt_TxMx3[:, gt_of_pred_N] - pred_TxNx3, axis=-1).mean()
  return float(gt_side + pred_side)


def _moved(sim: Similarity, points_Nx3: np.ndarray) -> np.ndarray:
  """`apply_similarity` in numpy (float64): eager jnp would compile for every new cloud shape."""
  rotation_3x3, translation_3, scale_3 = (np.asarray(x, np.float64) for x in sim[:3])
  # einsum, not @: a (N, 3) x (3, 3) product gains nothing from BLAS threads, which stall on a busy machine.
  return np.einsum("...j,ij->...i", points_Nx3 * scale_3, rotation_3x3) + translation_3


def _fit(pred_Nx3: np.ndarray, gt_Mx3: np.ndarray, protocol: Protocol) -> Similarity:
  return icp_align(pred_Nx3, gt_Mx3, num_iters=protocol.icp_iters, lr=protocol.icp_lr)


def frame_icps(pred_frames_TxNx3, gt_frames_TxMx3, protocol: Protocol = Protocol()) -> list[Similarity]:
  """One ICP per frame on the protocol's subsets (one permutation of each cloud shared by all frames)."""
  pred_TxNx3 = _points(pred_frames_TxNx3, "prediction", 3)
  gt_TxMx3 = _points(gt_frames_TxMx3, "ground truth", 3)
  _same_frames(pred_TxNx3, gt_TxMx3)
  pred_sub = subset_indices(pred_TxNx3.shape[1], protocol.icp_points, protocol.seed)
  gt_sub = subset_indices(gt_TxMx3.shape[1], protocol.icp_points, protocol.seed)
  pairs = [(p[pred_sub], g[gt_sub]) for p, g in zip(pred_TxNx3, gt_TxMx3)]
  # Frame 0 alone first (it compiles the ICP once); then the frames run side by side, one per core, since a
  # small ICP keeps about one core busy.
  first = _fit(*pairs[0], protocol)
  with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(len(pairs) - 1, os.cpu_count() or 1))) as pool:
    rest = list(pool.map(lambda pair: jax.block_until_ready(_fit(*pair, protocol)), pairs[1:]))
  return [first] + rest


def _aligned_chamfers(pred_TxNx3, gt_TxMx3, sims: list[Similarity], protocol: Protocol,
                      gt_trees: list | None = None) -> list[float]:
  """Per-frame chamfer scores of the moved prediction (the trees of the ground truth can be passed in)."""
  gt_trees = gt_trees or [cKDTree(g) for g in gt_TxMx3]
  scores = []
  for pred_Nx3, gt_Mx3, sim, gt_tree in zip(pred_TxNx3, gt_TxMx3, sims, gt_trees):
    moved_Nx3 = _moved(sim, pred_Nx3)
    scores.append(_chamfer_trees(moved_Nx3, gt_Mx3, cKDTree(moved_Nx3), gt_tree, protocol.num_queries,
                                 protocol.seed))
  return scores


@dataclasses.dataclass(frozen=True)
class _NormalizedTree:
  """NN queries against (raw - center) * scale answered by the tree of the raw cloud (saves rebuilding it)."""
  tree: cKDTree
  center_3: np.ndarray
  scale: float

  def query(self, queries_Qx3: np.ndarray, workers: int = 1):
    distances_Q, index_Q = self.tree.query(queries_Qx3 / self.scale + self.center_3, workers=workers)
    return distances_Q * self.scale, index_Q


def cd_3d(pred_frames_TxNx3, gt_frames_TxMx3, *, protocol: Protocol = Protocol()) -> float:
  """CD-3D: a separate ICP per frame, then the chamfer score averaged over frames."""
  pred_TxNx3 = _points(pred_frames_TxNx3, "prediction", 3)
  gt_TxMx3 = _points(gt_frames_TxMx3, "ground truth", 3)
  return float(np.mean(_aligned_chamfers(pred_TxNx3, gt_TxMx3, frame_icps(pred_TxNx3, gt_TxMx3, protocol), protocol)))


def cd_4d(pred_frames_TxNx3, gt_frames_TxMx3, *, protocol: Protocol = Protocol(),
          similarity: Similarity | None = None) -> float:
  """CD-4D: one ICP fitted on frame 0 (or the given one) applied to every frame, chamfer averaged over frames."""
  pred_TxNx3 = _points(pred_frames_TxNx3, "prediction", 3)
  gt_TxMx3 = _points(gt_frames_TxMx3, "ground truth", 3)
  _same_frames(pred_TxNx3, gt_TxMx3)
  if similarity is None:
    similarity = frame_icps(pred_TxNx3[:1], gt_TxMx3[:1], protocol)[0]
  return float(np.mean(_aligned_chamfers(pred_TxNx3, gt_TxMx3, [similarity] * len(pred_TxNx3), protocol)))


def cd_motion(pred_tracked_TxNx3, gt_tracked_TxMx3, *, protocol: Protocol = Protocol(),
              similarity: Similarity | None = None) -> float:
  """CD-Motion: tracked prediction points moved by the frame-0 ICP (fitted here unless given), `motion_chamfer`.

  `pred_tracked_TxNx3` must be tracked (same barycentric coordinates on every frame, e.g. `sample_tracked`);
  the protocol fits the frame-0 ICP on the independently sampled frame 0 and passes it as `similarity`.
  """
  pred_TxNx3 = _points(pred_tracked_TxNx3, "prediction", 3)
  gt_TxMx3 = _points(gt_tracked_TxMx3, "ground truth", 3)
  _same_frames(pred_TxNx3, gt_TxMx3)
  if similarity is None:
    similarity = frame_icps(pred_TxNx3[:1], gt_TxMx3[:1], protocol)[0]
  return motion_chamfer(_moved(similarity, pred_TxNx3), gt_TxMx3)


def _score(pred_TxNx3, pred_tracked_TxPx3, gt_TxMx3, protocol: Protocol, gt_trees: list) -> dict[str, float]:
  sims = frame_icps(pred_TxNx3, gt_TxMx3, protocol)
  per_frame_3d = _aligned_chamfers(pred_TxNx3, gt_TxMx3, sims, protocol, gt_trees)
  # The frame-0 ICP of CD-4D and CD-Motion is the per-frame ICP of frame 0 (the same inputs, the same fit), so
  # frame 0 of CD-4D is frame 0 of CD-3D.
  per_frame_4d = per_frame_3d[:1] + _aligned_chamfers(pred_TxNx3[1:], gt_TxMx3[1:], [sims[0]] * (len(sims) - 1),
                                                      protocol, gt_trees[1:])
  return {
      "cd_3d": float(np.mean(per_frame_3d)),
      "cd_4d": float(np.mean(per_frame_4d)),
      "cd_motion": motion_chamfer(_moved(sims[0], pred_tracked_TxPx3), gt_TxMx3),
  }


def score_sequence(pred_verts_TxVx3, pred_faces_Fx3, gt_surfaces_TxMx3, *, protocol: Protocol = Protocol(),
                   conventions: tuple[str, ...] = ("actionbench", "paper")) -> dict[str, float]:
  """CD-3D, CD-4D and CD-Motion of a predicted mesh sequence against tracked ground-truth points.

  Args:
    pred_verts_TxVx3: predicted vertices per frame (fixed topology).
    pred_faces_Fx3: their faces.
    gt_surfaces_TxMx3: tracked ground-truth points, TxMx3 or ActionBench's TxMx6 (xyz + normal).
    protocol: sampling and ICP settings.
    conventions: "actionbench" gives `cd_3d`, `cd_4d`, `cd_motion` (raw); "paper" gives `paper_cd_3d`, ... (unit
      box of the ground truth's frame 0, x100); see the module docstring.

  Returns:
    A dict of floats with the requested keys.
  """
  unknown = set(conventions) - {"actionbench", "paper"}
  if unknown:
    raise UserError(f"unknown conventions {sorted(unknown)} (known: actionbench, paper)")
  pred_verts_TxVx3, pred_faces_Fx3 = _mesh_frames(pred_verts_TxVx3, pred_faces_Fx3, "prediction")
  gt_TxMx3 = _points(gt_surfaces_TxMx3, "ground truth", 3)
  _same_frames(pred_verts_TxVx3, gt_TxMx3)
  pred_TxNx3 = sample_frames(pred_verts_TxVx3, pred_faces_Fx3, protocol.num_samples, protocol.seed)
  pred_tracked_TxPx3 = sample_tracked(pred_verts_TxVx3, pred_faces_Fx3, protocol.num_samples, protocol.seed)
  gt_trees = [cKDTree(g) for g in gt_TxMx3]
  scores = {}
  if "actionbench" in conventions:
    scores.update(_score(pred_TxNx3, pred_tracked_TxPx3, gt_TxMx3, protocol, gt_trees))
  if "paper" in conventions:
    # Area sampling commutes with a uniform scale and a translation, so normalizing the samples equals sampling
    # the normalized meshes.
    center_3, scale = unit_box_transform(gt_TxMx3[0])
    center_3 = center_3.astype(np.float64)
    if "actionbench" in conventions and np.abs(center_3).max() < 1e-6 and abs(scale - 1.0) < 1e-6:
      # The ground truth is in the unit box already: the normalized run would repeat the raw one.
      paper = {k: scores[k] for k in ("cd_3d", "cd_4d", "cd_motion")}
    else:
      normalize = lambda x: (x - center_3) * scale  # noqa: E731
      paper_trees = [_NormalizedTree(tree, center_3, scale) for tree in gt_trees]
      paper = _score(normalize(pred_TxNx3), normalize(pred_tracked_TxPx3), normalize(gt_TxMx3), protocol,
                     paper_trees)
    scores.update({f"paper_{k}": 100.0 * v for k, v in paper.items()})
  return scores


# ---------------------------------------------------------------------------------------------------------------
# Skinning statistics (the paper's Lat./Vtx. and Lat./Shape, appendix A).


def _weights(weights_VxK) -> np.ndarray:
  weights_VxK = np.asarray(weights_VxK)
  if weights_VxK.ndim < 2:
    raise UserError(f"skinning weights must be (..., V, K), got shape {weights_VxK.shape}", "weights")
  return weights_VxK


def active_components_per_vertex(weights_VxK, threshold: float = 0.01):
  """Lat./Vtx.: the number of components whose weight exceeds `threshold`, averaged over vertices.

  `weights_VxK` holds the non-root weights (..., V, K); leading axes (shapes) are kept in the result.
  """
  counts = np.sum(_weights(weights_VxK) > threshold, axis=-1)
  return np.mean(counts, axis=-1) if counts.ndim > 1 else float(np.mean(counts))


def active_components_per_shape(weights_VxK, threshold: float = 0.01):
  """Lat./Shape: the number of non-root components active (weight > `threshold`) on at least one vertex of a shape.

  One number per shape ((..., V, K) -> (...)); the paper's table reports its average over the benchmark's shapes.
  """
  active = np.any(_weights(weights_VxK) > threshold, axis=-2)
  counts = np.sum(active, axis=-1)
  return counts if np.ndim(counts) else int(counts)


# ---------------------------------------------------------------------------------------------------------------
# Image metrics. Images are channel-last (..., H, W, C); leading axes (frames, views) are kept in the result.


def _image_pair(image_a, image_b, data_range: float | None) -> tuple[np.ndarray, np.ndarray, float]:
  image_a, image_b = np.asarray(image_a), np.asarray(image_b)
  if image_a.shape != image_b.shape or image_a.ndim < 3:
    raise UserError(f"images must share one (..., H, W, C) shape, got {image_a.shape} and {image_b.shape}", "images")
  if data_range is None:
    data_range = float(np.iinfo(image_a.dtype).max) if np.issubdtype(image_a.dtype, np.integer) else 1.0
  return image_a.astype(np.float64), image_b.astype(np.float64), float(data_range)


def psnr(image_a, image_b, *, data_range: float | None = None):
  """Peak signal-to-noise ratio in dB per image over all pixels and channels (inf for identical images).

  `data_range` defaults to the integer dtype's maximum (255 for uint8) and to 1 for floats.
  """
  a, b, data_range = _image_pair(image_a, image_b, data_range)
  mse = np.mean(np.square(a - b), axis=(-3, -2, -1))
  with np.errstate(divide="ignore"):
    value = 10.0 * np.log10(data_range ** 2 / mse)
  return value if np.ndim(value) else float(value)


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
  offsets = np.arange(size) - (size - 1) / 2.0
  window = np.exp(-0.5 * np.square(offsets / sigma))
  return window / window.sum()


def _filter_valid(image_HxWxC: np.ndarray, window_K: np.ndarray) -> np.ndarray:
  """Separable correlation over the axes -3, -2 (H, W) of (..., H, W, C), kept where the window fits ('valid')."""
  radius = (len(window_K) - 1) // 2
  out = image_HxWxC
  for axis in (-3, -2):
    # Zero padding only touches the border rows that are cut off below.
    out = ndimage.correlate1d(out, window_K, axis=axis, mode="constant")
  return out[..., radius:out.shape[-3] - radius, radius:out.shape[-2] - radius, :]


def ssim(image_a, image_b, *, data_range: float | None = None, window_size: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03):
  """Structural similarity (Wang et al. 2004) per image: Gaussian window 11, sigma 1.5, K1 = 0.01, K2 = 0.03.

  Computed on each channel separately and averaged over channels (as skimage's `channel_axis`): local means,
  variances and covariance are Gaussian-weighted (population, not sample, statistics), the SSIM map is taken only
  where the window fits inside the image ('valid', as the original code; H and W must be >= `window_size`) and
  averaged. `data_range` defaults as in `psnr`.
  """
  a, b, data_range = _image_pair(image_a, image_b, data_range)
  if min(a.shape[-3], a.shape[-2]) < window_size:
    raise UserError(f"images of {a.shape[-3]}x{a.shape[-2]} are smaller than the {window_size}-pixel window",
                    "images")
  window = _gaussian_window(window_size, sigma)
  mu_a, mu_b = _filter_valid(a, window), _filter_valid(b, window)
  var_a = _filter_valid(a * a, window) - mu_a * mu_a
  var_b = _filter_valid(b * b, window) - mu_b * mu_b
  cov = _filter_valid(a * b, window) - mu_a * mu_b
  c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
  ssim_map = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
  value = np.mean(ssim_map, axis=(-3, -2, -1))
  return value if np.ndim(value) else float(value)


def mask_iou(mask_a, mask_b):
  """Intersection over union of boolean masks per image over the last two axes (H, W); 1 when both are empty."""
  mask_a, mask_b = np.asarray(mask_a).astype(bool), np.asarray(mask_b).astype(bool)
  if mask_a.shape != mask_b.shape or mask_a.ndim < 2:
    raise UserError(f"masks must share one (..., H, W) shape, got {mask_a.shape} and {mask_b.shape}", "masks")
  inter = np.sum(mask_a & mask_b, axis=(-2, -1))
  union = np.sum(mask_a | mask_b, axis=(-2, -1))
  value = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
  return value if np.ndim(value) else float(value)
