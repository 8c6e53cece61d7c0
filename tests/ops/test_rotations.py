"""Rotation ops against scipy's Rotation, a numpy Gram-Schmidt, closed forms and finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from blarm_jax.ops import rotations as _rotations


class rotations:  # noqa: N801  (the module's functions, jitted: fewer dispatches, and jit-ability is tested too)
  rotation_6d_to_matrix = staticmethod(jax.jit(_rotations.rotation_6d_to_matrix))
  matrix_to_rotation_6d = staticmethod(jax.jit(_rotations.matrix_to_rotation_6d))
  matrix_to_quaternion = staticmethod(jax.jit(_rotations.matrix_to_quaternion))
  quaternion_to_matrix = staticmethod(jax.jit(_rotations.quaternion_to_matrix))
  axis_angle_to_matrix = staticmethod(jax.jit(_rotations.axis_angle_to_matrix))


def _x64():
  return jax.enable_x64(True)


def _random_rotations(n: int, seed: int) -> np.ndarray:
  return Rotation.random(n, random_state=seed).as_matrix()


def _numpy_gram_schmidt(r6: np.ndarray) -> np.ndarray:
  """Textbook Gram-Schmidt in float64, columns (b1, b2, b1 x b2)."""
  a1, a2 = r6[..., :3], r6[..., 3:]
  b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
  b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
  b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
  return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def _assert_proper_rotation(rot: np.ndarray, atol: float = 2e-6) -> None:
  rot = np.asarray(rot, np.float64)
  eye = np.broadcast_to(np.eye(3), rot.shape)
  np.testing.assert_allclose(np.swapaxes(rot, -1, -2) @ rot, eye, atol=atol)
  np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=atol)


def _edge_case_6d() -> np.ndarray:
  """Zero, parallel, anti-parallel, nearly parallel, zero-second-column, tiny and huge 6D inputs."""
  rng = np.random.default_rng(3)
  a = rng.normal(size=(4, 3))
  cases = [
      np.zeros(6),
      np.array([1.0, 0, 0, 1, 0, 0]),
      np.array([0.0, 0, 1, 0, 0, -2]),
      np.array([1.0, 2, 3, 0, 0, 0]),
      np.array([0.0, 0, 0, 1, 2, 3]),
      np.concatenate([a[0], a[0] * 3.0]),
      np.concatenate([a[1], a[1] + 1e-7 * a[2]]),
      np.concatenate([a[2], -a[2] + 1e-6 * a[3]]),
      np.concatenate([a[3], a[3] * (1 + 1e-7)]),
      1e-20 * np.concatenate([a[0], a[1]]),
      1e-38 * np.concatenate([a[1], a[2]]),
      np.concatenate([1e-30 * a[0], a[1]]),
      1e30 * np.concatenate([a[2], a[3]]),
  ]
  return np.stack(cases)


def test_6d_matches_numpy_gram_schmidt_and_is_orthonormal():
  r6 = np.random.default_rng(0).normal(size=(4, 5, 6))
  rot = np.asarray(rotations.rotation_6d_to_matrix(jnp.asarray(r6, jnp.float32)))
  assert rot.shape == (4, 5, 3, 3)
  np.testing.assert_allclose(rot, _numpy_gram_schmidt(r6), atol=2e-6)
  _assert_proper_rotation(rot)


def test_6d_edge_cases_give_proper_rotations_and_finite_gradients():
  r6 = jnp.asarray(_edge_case_6d(), jnp.float32)
  rot = np.asarray(rotations.rotation_6d_to_matrix(r6))
  assert np.all(np.isfinite(rot))
  _assert_proper_rotation(rot, atol=3e-6)
  # The first column is the input's direction whenever that exists.
  a1 = _edge_case_6d()[:, :3]
  # Subnormal float32 inputs are flushed to zero on CPU and take the zero-column fallback.
  nonzero = np.max(np.abs(a1), axis=-1) >= np.finfo(np.float32).tiny
  a1 = a1[nonzero]
  np.testing.assert_allclose(rot[nonzero, :, 0], a1 / np.linalg.norm(a1, axis=-1, keepdims=True), atol=1e-6)
  probe = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3)), jnp.float32)
  jac = jax.vmap(jax.jacrev(lambda x: jnp.sum(rotations.rotation_6d_to_matrix(x) * probe)))(r6)
  assert np.all(np.isfinite(np.asarray(jac)))
  assert np.all(np.isfinite(np.asarray(jax.vmap(jax.jacfwd(rotations.rotation_6d_to_matrix))(r6))))


def test_6d_zero_input_falls_back_to_identity():
  np.testing.assert_allclose(rotations.rotation_6d_to_matrix(jnp.zeros(6)), np.eye(3), atol=0)


def test_round_trips_6d_and_quaternion():
  rot = _random_rotations(32, seed=1)
  rot32 = jnp.asarray(rot, jnp.float32)
  np.testing.assert_allclose(rotations.rotation_6d_to_matrix(rotations.matrix_to_rotation_6d(rot32)), rot,
                             atol=2e-6)
  np.testing.assert_allclose(rotations.matrix_to_rotation_6d(rot32), np.concatenate([rot[..., 0], rot[..., 1]], -1),
                             atol=0)
  np.testing.assert_allclose(rotations.quaternion_to_matrix(rotations.matrix_to_quaternion(rot32)), rot, atol=2e-6)
  # 6D -> R -> 6D returns the Gram-Schmidt-normalized columns.
  r6 = np.random.default_rng(2).normal(size=(8, 6))
  back = rotations.matrix_to_rotation_6d(rotations.rotation_6d_to_matrix(jnp.asarray(r6, jnp.float32)))
  ref = _numpy_gram_schmidt(r6)
  np.testing.assert_allclose(back, np.concatenate([ref[..., 0], ref[..., 1]], -1), atol=2e-6)


def _hard_rotations() -> np.ndarray:
  """Identity, 180-degree turns about axes and random axes, and near-180-degree turns (each Shepperd branch)."""
  rng = np.random.default_rng(4)
  axes = np.concatenate([np.eye(3), rng.normal(size=(4, 3))])
  axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
  rotvecs = np.concatenate([np.zeros((1, 3)), np.pi * axes, (np.pi - 1e-3) * axes, 1e-4 * axes])
  return Rotation.from_rotvec(rotvecs).as_matrix()


@pytest.mark.parametrize("which", ["random", "hard"])
def test_matrix_to_quaternion_matches_scipy(which):
  rot = _random_rotations(16, seed=5) if which == "random" else _hard_rotations()
  quat = np.asarray(rotations.matrix_to_quaternion(jnp.asarray(rot, jnp.float32)), np.float64)
  ref = Rotation.from_matrix(rot).as_quat()  # (x, y, z, w)
  ref = np.where(ref[:, 3:] < 0, -ref, ref)
  np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-6)
  assert np.all(quat[:, 3] >= 0)
  # At w == 0 both signs are the same rotation; compare up to sign there.
  sign = np.where(np.sum(quat * ref, axis=-1, keepdims=True) < 0, -1.0, 1.0)
  np.testing.assert_allclose(quat * sign, ref, atol=2e-6)


def test_quaternion_to_matrix_matches_scipy_and_normalizes():
  rng = np.random.default_rng(6)
  quat = rng.normal(size=(3, 4, 4)) * rng.uniform(0.1, 10.0, size=(3, 4, 1))
  rot = rotations.quaternion_to_matrix(jnp.asarray(quat, jnp.float32))
  assert rot.shape == (3, 4, 3, 3)
  ref = Rotation.from_quat(quat.reshape(-1, 4)).as_matrix().reshape(3, 4, 3, 3)
  np.testing.assert_allclose(rot, ref, atol=2e-6)
  np.testing.assert_allclose(rotations.quaternion_to_matrix(jnp.zeros(4)), np.eye(3), atol=0)


def test_axis_angle_matches_scipy_including_small_and_large_angles():
  rng = np.random.default_rng(7)
  axes = rng.normal(size=(10, 3))
  axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
  angles = np.array([0.0, 1e-8, 1e-5, 9.9e-3, 1.01e-2, 0.3, 1.0, np.pi - 1e-4, np.pi, 3 * np.pi])
  rotvec = axes * angles[:, None]
  rot = rotations.axis_angle_to_matrix(jnp.asarray(rotvec, jnp.float32))
  np.testing.assert_allclose(rot, Rotation.from_rotvec(rotvec).as_matrix(), atol=2e-6)
  with _x64():
    rot64 = rotations.axis_angle_to_matrix(jnp.asarray(rotvec))
    np.testing.assert_allclose(rot64, Rotation.from_rotvec(rotvec).as_matrix(), atol=1e-13)


def test_conventions_columns_and_right_hand():
  """A quarter turn about +z maps e_x to e_y in every representation (x' = R @ x, quaternion (x, y, z, w))."""
  e_x, e_y = np.eye(3)[0], np.eye(3)[1]
  from_6d = rotations.rotation_6d_to_matrix(jnp.asarray(np.concatenate([e_y, -e_x]), jnp.float32))
  from_aa = rotations.axis_angle_to_matrix(jnp.asarray([0.0, 0.0, np.pi / 2]))
  s = np.sqrt(0.5)
  from_quat = rotations.quaternion_to_matrix(jnp.asarray([0.0, 0.0, s, s]))
  for rot in (from_6d, from_aa, from_quat):
    np.testing.assert_allclose(np.asarray(rot) @ e_x, e_y, atol=1e-6)
  np.testing.assert_allclose(rotations.matrix_to_quaternion(from_aa), [0.0, 0.0, s, s], atol=1e-6)


def test_axis_angle_derivative_at_zero_is_the_generators():
  """dR/dv_i at v = 0 is skew(e_i) (closed form), and the Jacobian has no NaN there."""
  jac = np.asarray(jax.jacfwd(rotations.axis_angle_to_matrix)(jnp.zeros(3)))
  jac_rev = np.asarray(jax.jacrev(rotations.axis_angle_to_matrix)(jnp.zeros(3)))
  generators = np.zeros((3, 3, 3))
  for i in range(3):
    generators[..., i] = np.cross(np.eye(3)[i], np.eye(3)).T  # column j is e_i x e_j
  np.testing.assert_allclose(jac, generators, atol=1e-7)
  np.testing.assert_allclose(jac_rev, generators, atol=1e-7)


def test_finite_gradients_at_rotation_edge_cases():
  hard = jnp.asarray(_hard_rotations(), jnp.float32)
  assert np.all(np.isfinite(np.asarray(jax.vmap(jax.jacrev(rotations.matrix_to_quaternion))(hard))))
  quats = jnp.asarray([[0.0, 0, 0, 0], [0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 1e-30, 0]], jnp.float32)
  assert np.all(np.isfinite(np.asarray(jax.vmap(jax.jacrev(rotations.quaternion_to_matrix))(quats))))
  vecs = jnp.asarray([[0.0, 0, 0], [1e-20, 0, 0], [0, np.pi, 0], [0, 0, 1e-2]], jnp.float32)
  assert np.all(np.isfinite(np.asarray(jax.vmap(jax.jacrev(rotations.axis_angle_to_matrix))(vecs))))


def _gradient_cases():
  rng = np.random.default_rng(8)
  a = rng.normal(size=3)
  axis = a / np.linalg.norm(a)
  return {
      "6d_random": ("rotation_6d_to_matrix", rng.normal(size=(3, 6)), 1e-6),
      # Nearly (but not numerically) parallel columns: still smooth there.
      "6d_near_parallel": ("rotation_6d_to_matrix", np.concatenate([a, a + 1e-3 * rng.normal(size=3)]), 1e-9),
      # Away from the branch switches of Shepperd's method.
      "quaternion_from_matrix": ("matrix_to_quaternion", _random_rotations(4, seed=9), 1e-6),
      "matrix_from_quaternion": ("quaternion_to_matrix", rng.normal(size=(3, 4)), 1e-6),
      # Both sides of the Taylor switch of Rodrigues' formula, and ordinary angles.
      "axis_angle": ("axis_angle_to_matrix",
                     np.stack([0.005 * axis, 0.02 * axis, 1.3 * axis, rng.normal(size=3)]), 1e-7),
  }


@pytest.mark.parametrize("case", list(_gradient_cases()))
def test_gradients_match_finite_differences(case):
  name, x, eps = _gradient_cases()[case]
  with _x64():
    check_grads(getattr(rotations, name), (jnp.asarray(x),), order=1, modes=("rev",), eps=eps, rtol=1e-5)
