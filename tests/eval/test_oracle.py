"""The oracle fit against hand-built sequences: exactly rigid parts, soft skinning, closed-form rigid motions."""

from __future__ import annotations

import numpy as np
import pytest

from blarm_jax import geometry
from blarm_jax.eval import oracle

NUM_FRAMES = 8  # the fit compiles once per (J, frames, vertex bucket): every test here shares these sizes


def _rodrigues(axis_3, angle: float) -> np.ndarray:
  k = np.asarray(axis_3, np.float64) / np.linalg.norm(axis_3)
  kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
  return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx @ kx


def _parts_rest(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
  """Three separated blobs of 16 points: rest positions (48, 3) and the part of each point."""
  rng = np.random.default_rng(seed)
  rest = np.concatenate([rng.uniform(-0.15, 0.15, (16, 3)) + [0.5 * p, 0.1 * p, 0.0] for p in range(3)])
  return rest, np.repeat(np.arange(3), 16)


def _rigid_sequence(scale: float = 3.0, offset=(2.0, -1.0, 0.5)) -> tuple[np.ndarray, np.ndarray]:
  """Each part moves rigidly on its own (rotation about its own pivot + drift); the object is scaled and moved away
  from the unit box so the un-normalization is exercised."""
  rest, part = _parts_rest()
  frames = []
  for t in range(NUM_FRAMES):
    frame = np.empty_like(rest)
    for p in range(3):
      rot = _rodrigues([0.2, 1.0, 0.3 * p], 0.25 * t * (p - 1) + 0.05 * t)
      pivot = rest[part == p].mean(axis=0)
      frame[part == p] = (rest[part == p] - pivot) @ rot.T + pivot + np.array([0.03 * t * p, 0.02 * t, 0.0])
    frames.append(frame)
  return (np.stack(frames) * scale + np.asarray(offset)).astype(np.float32), part


def _blend_numpy(rot_TxJx3x3, trans_TxJx3, weights_VxK, rest_Vx3) -> np.ndarray:
  """x_hat = R_root (sum_i w_i (R_i x + t_i)) + t_root, in plain numpy loops over components."""
  out = []
  for rot, trans in zip(rot_TxJx3x3.astype(np.float64), trans_TxJx3.astype(np.float64)):
    blended = sum(weights_VxK[:, [i]] * (rest_Vx3 @ rot[i + 1].T + trans[i + 1]) for i in range(weights_VxK.shape[1]))
    out.append(blended @ rot[0].T + trans[0])
  return np.stack(out)


def test_rigid_fit_recovers_a_known_motion_and_never_reflects():
  rng = np.random.default_rng(1)
  src = rng.normal(size=(20, 3))
  rots = np.stack([_rodrigues(rng.normal(size=3), a) for a in (0.3, 2.0, np.pi - 1e-3)])
  trans = rng.normal(size=(3, 3))
  dst = np.einsum("tij,nj->tni", rots, src) + trans[:, None]
  got_rot, got_trans = geometry.rigid_fit(src, dst)
  np.testing.assert_allclose(got_rot, rots, atol=1e-9)
  np.testing.assert_allclose(got_trans, trans, atol=1e-9)
  # A mirrored target has no rotation reaching it: the fit stays a proper rotation.
  mirrored = dst * np.array([1.0, 1.0, -1.0])
  np.testing.assert_allclose(np.linalg.det(geometry.rigid_fit(src, mirrored)[0]), 1.0, atol=1e-9)


def test_affine_motion_fit_is_exact_for_blended_affine_motions_and_least_squares_otherwise():
  rng = np.random.default_rng(7)
  n, k, frames = 60, 3, 4
  x = rng.normal(size=(n, 3))
  w = rng.dirichlet(np.ones(k), size=n)
  a = rng.normal(size=(frames, k, 3, 3))
  b = rng.normal(size=(frames, k, 3))
  y = np.einsum("nk,tkij,nj->tni", w, a, x) + np.einsum("nk,tki->tni", w, b)
  np.testing.assert_allclose(oracle.affine_motion_fit(w, x, y), y, atol=1e-9)
  # Noisy targets: the residual is orthogonal to every column of the design (the normal equations), so no
  # other choice of maps does better; checked against random perturbations of the fit.
  noisy = y + rng.normal(scale=0.3, size=y.shape)
  fit = oracle.affine_motion_fit(w, x, noisy)
  design = (w[:, :, None] * np.concatenate([x, np.ones((n, 1))], 1)[:, None, :]).reshape(n, -1)
  for t in range(frames):
    np.testing.assert_allclose(design.T @ (noisy[t] - fit[t]), 0.0, atol=1e-9)
  best = np.sum((fit - noisy) ** 2)
  for _ in range(5):
    other = fit + np.einsum("nc,tcd->tnd", design, rng.normal(scale=1e-2, size=(frames, 4 * k, 3)))
    assert np.sum((other - noisy) ** 2) > best
  # One column of ones: a single affine motion of the whole object (exact for a globally affine sequence).
  glob = np.einsum("tij,nj->tni", a[:, 0], x) + b[:, None, 0]
  np.testing.assert_allclose(oracle.affine_motion_fit(np.ones((n, 1)), x, glob), glob, atol=1e-9)
  assert np.abs(oracle.affine_motion_fit(np.ones((n, 1)), x, y) - y).max() > 0.1


def test_clustering_finds_the_rigid_parts():
  traj, part = _rigid_sequence()
  labels = oracle.cluster_trajectories(traj, 3, seed=0)
  # The same partition up to renaming: each part maps to one label and the labels are distinct.
  mapping = {p: set(labels[part == p]) for p in range(3)}
  assert all(len(v) == 1 for v in mapping.values()), mapping
  assert len(set.union(*mapping.values())) == 3


def test_oracle_fits_an_exactly_rigid_sequence_to_near_zero():
  traj, _ = _rigid_sequence()
  fit = oracle.fit_oracle(traj, oracle.OracleConfig(num_components=4, num_iters=300))
  extent = float((traj[0].max(0) - traj[0].min(0)).max())
  # Error in the unit box of frame 0 (the fit's own measure) and in the input's coordinates.
  assert fit.error < 1e-4, fit.error
  assert np.abs(fit.vertices - traj).max() < 1e-3 * extent
  np.testing.assert_allclose(fit.weights.sum(-1), 1.0, atol=1e-5)
  # The returned transforms are in the input's coordinates: blending them reproduces the returned vertices.
  np.testing.assert_allclose(_blend_numpy(fit.rotations, fit.translations, fit.weights, traj[0]), fit.vertices,
                             atol=2e-5 * extent)
  # Hard weights: every point of a part follows one component.
  assert np.mean(fit.weights.max(-1) > 0.99) == 1.0


def test_too_few_components_cannot_fit_three_parts():
  traj, _ = _rigid_sequence()
  fit = oracle.fit_oracle(traj, oracle.OracleConfig(num_components=2, num_iters=300))
  # One non-root component + the root is one rigid motion for all points: far from three independent ones.
  assert fit.error > 1e-2, fit.error


def test_optimization_improves_on_the_clustering_for_soft_weights():
  rest, _ = _parts_rest(seed=2)
  # Two bones with weights that blend smoothly along x (no point is rigid to either): the clustering start has
  # hard weights and must be refined.
  u = np.clip((rest[:, 0] - 0.1) / 0.9, 0.0, 1.0)
  weights = np.stack([1.0 - u, u], axis=1)
  frames = []
  for t in range(NUM_FRAMES):
    a = _rodrigues([0.0, 0.0, 1.0], 0.2 * t) @ rest.T
    b = (_rodrigues([0.0, 1.0, 0.0], -0.3 * t) @ (rest - [1.0, 0.0, 0.0]).T).T + [1.0, 0.05 * t, 0.0]
    frames.append(weights[:, :1] * a.T + weights[:, 1:] * b)
  traj = np.stack(frames).astype(np.float32)
  fit = oracle.fit_oracle(traj, oracle.OracleConfig(num_components=4, num_iters=1000))
  # The exact answer (two of the three components, the root fixed) is in the representation: the fit gets close.
  assert fit.error < 0.1 * fit.init_error and fit.error < 5e-3, (fit.init_error, fit.error)


def test_config_is_checked():
  with pytest.raises(ValueError, match="num_components"):
    oracle.OracleConfig(num_components=1).validate()
  with pytest.raises(ValueError, match="init"):
    oracle.OracleConfig(init="nearest").validate()


def test_articulation_oracle_is_exact_on_its_own_blend_and_the_global_fit_with_one_component():
  from scipy.spatial.transform import Rotation
  from blarm_jax.eval.fit_methods import articulation_oracle
  rng = np.random.default_rng(3)
  points = rng.normal(size=(40, 3))
  # Every position twice (a seam), the copies with different weights: the oracle takes their average.
  faces = np.stack([np.arange(38), np.arange(1, 39), np.arange(2, 40)], axis=1)
  faces = np.concatenate([faces, faces + 40])
  raw = rng.dirichlet(np.ones(3), size=80)
  shared = (raw[:40] + raw[40:]) / 2
  rots = Rotation.from_rotvec(rng.normal(0.0, 0.4, (5, 3, 3)).reshape(-1, 3)).as_matrix().reshape(5, 3, 3, 3)
  trans = rng.normal(0.0, 0.2, (5, 3, 3))
  rots[0], trans[0] = np.eye(3), 0.0
  truth = np.einsum("vk,tkvi->tvi", shared, np.einsum("tkij,vj->tkvi", rots, points) + trans[:, :, None])
  out, weights = articulation_oracle(np.concatenate([truth, truth], axis=1), faces, raw)
  np.testing.assert_allclose(weights, np.concatenate([shared, shared]), atol=1e-12)
  np.testing.assert_allclose(out, np.concatenate([truth, truth], axis=1), atol=2e-5)  # recovered to 4e-6 here
  # One component: the best rigid motion of the whole object per frame.
  out, _ = articulation_oracle(np.concatenate([truth, truth], axis=1), faces, np.ones((80, 1)))
  rot, tr = geometry.rigid_fit(points, truth)
  np.testing.assert_allclose(out[:, :40], np.einsum("tij,vj->tvi", rot, points) + tr[:, None], atol=2e-5)
