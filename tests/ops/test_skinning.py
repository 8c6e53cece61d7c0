"""Skinning ops against a brute-force numpy evaluation of the paper's equation, rigidity and finite differences."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from blarm_jax.ops import skinning


@functools.partial(jax.jit, static_argnames="chunk_size")
def _root_relative(rot, trans, weights, verts, chunk_size=None):
  return skinning.blend_root_relative(rot, trans, weights, verts, chunk_size=chunk_size)


@functools.partial(jax.jit, static_argnames="chunk_size")
def _world(rot, trans, weights, verts, chunk_size=None):
  world_rot, world_trans = skinning.component_world_transforms(rot, trans)
  return skinning.blend_world(world_rot, world_trans, weights, verts, chunk_size=chunk_size)


def _motion(num_frames: int, num_components: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
  rng = np.random.default_rng(seed)
  rot = Rotation.random(num_frames * num_components, random_state=seed).as_matrix()
  return rot.reshape(num_frames, num_components, 3, 3), rng.normal(size=(num_frames, num_components, 3))


def _softmax_weights(num_verts: int, num_components: int, seed: int) -> np.ndarray:
  logits = np.random.default_rng(seed).normal(size=(num_verts, num_components)) * 2.0
  w = np.exp(logits)
  return w / w.sum(-1, keepdims=True)


def _numpy_paper_equation(rot, trans, weights, verts):
  """x_hat = R_1 (sum_{i>=2} w_i (R_i x + t_i)) + t_1, vertex by vertex, frame by frame."""
  num_frames, num_verts = rot.shape[0], verts.shape[0]
  out = np.zeros((num_frames, num_verts, 3))
  for t in range(num_frames):
    for n in range(num_verts):
      local = sum(weights[n, i - 1] * (rot[t, i] @ verts[n] + trans[t, i]) for i in range(1, rot.shape[1]))
      out[t, n] = rot[t, 0] @ local + trans[t, 0]
  return out


def _f32(*arrays):
  return tuple(jnp.asarray(a, jnp.float32) for a in arrays)


@pytest.mark.parametrize("normalized", [True, False])
def test_root_relative_matches_brute_force_equation(normalized):
  rot, trans = _motion(3, 4, seed=0)
  weights = _softmax_weights(7, 3, seed=1)
  if not normalized:
    weights = weights * np.random.default_rng(2).uniform(0.2, 2.0, size=(7, 1))
  verts = np.random.default_rng(3).normal(size=(7, 3))
  out = _root_relative(*_f32(rot, trans, weights, verts))
  assert out.shape == (3, 7, 3)
  np.testing.assert_allclose(out, _numpy_paper_equation(rot, trans, weights, verts), atol=2e-5)


def test_single_component_is_the_composed_rigid_transform():
  rot, trans = _motion(4, 2, seed=4)
  verts = np.random.default_rng(5).normal(size=(9, 3))
  out = np.asarray(_root_relative(*_f32(rot, trans, np.ones((9, 1)), verts)), np.float64)
  expected = np.einsum("tab,vb->tva", rot[:, 0] @ rot[:, 1], verts) + (
      np.einsum("tab,tb->ta", rot[:, 0], trans[:, 1]) + trans[:, 0])[:, None]
  np.testing.assert_allclose(out, expected, atol=2e-5)
  # Rigid: all pairwise distances are those of the rest shape.
  rest = np.linalg.norm(verts[:, None] - verts[None], axis=-1)
  np.testing.assert_allclose(np.linalg.norm(out[:, :, None] - out[:, None], axis=-1),
                             np.broadcast_to(rest, (4, 9, 9)), atol=3e-5)


def test_one_hot_weights_move_each_part_rigidly_with_its_world_bone():
  rot, trans = _motion(3, 4, seed=6)
  part = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 2])
  weights = np.eye(3)[part]
  verts = np.random.default_rng(7).normal(size=(10, 3))
  out = np.asarray(_root_relative(*_f32(rot, trans, weights, verts)), np.float64)
  for k in range(3):
    sel = part == k
    world_r = rot[:, 0] @ rot[:, k + 1]
    world_t = np.einsum("tab,tb->ta", rot[:, 0], trans[:, k + 1]) + trans[:, 0]
    np.testing.assert_allclose(out[:, sel], np.einsum("tab,vb->tva", world_r, verts[sel]) + world_t[:, None],
                               atol=2e-5)
    rest = np.linalg.norm(verts[sel][:, None] - verts[sel][None], axis=-1)
    moved = np.linalg.norm(out[:, sel][:, :, None] - out[:, sel][:, None], axis=-1)
    np.testing.assert_allclose(moved, np.broadcast_to(rest, moved.shape), atol=3e-5)


def test_identity_transforms_return_the_input():
  weights = _softmax_weights(6, 3, seed=8)
  verts = np.random.default_rng(9).normal(size=(6, 3))
  rot = np.broadcast_to(np.eye(3), (2, 4, 3, 3))
  out = _root_relative(*_f32(rot, np.zeros((2, 4, 3)), weights, verts))
  np.testing.assert_allclose(out, np.broadcast_to(verts, (2, 6, 3)), atol=1e-6)


def test_world_form_equals_root_relative_form_for_normalized_weights():
  rot, trans = _motion(3, 5, seed=10)
  weights = _softmax_weights(11, 4, seed=11)
  verts = np.random.default_rng(12).normal(size=(11, 3))
  args = _f32(rot, trans, weights, verts)
  np.testing.assert_allclose(_world(*args), _root_relative(*args), atol=2e-5)
  world_rot, world_trans = skinning.component_world_transforms(*args[:2])
  np.testing.assert_allclose(world_rot, rot[:, :1] @ rot[:, 1:], atol=1e-6)
  np.testing.assert_allclose(world_trans, np.einsum("tab,tkb->tka", rot[:, 0], trans[:, 1:]) + trans[:, :1],
                             atol=2e-6)


@pytest.mark.parametrize("chunk_size", [1, 3, 4, 7, 13, 50])
def test_chunked_equals_unchunked(chunk_size):
  rot, trans = _motion(2, 4, seed=13)
  weights = _softmax_weights(13, 3, seed=14)
  verts = np.random.default_rng(15).normal(size=(13, 3))
  args = _f32(rot, trans, weights, verts)
  np.testing.assert_allclose(_root_relative(*args, chunk_size=chunk_size), _root_relative(*args), atol=1e-6)
  np.testing.assert_allclose(_world(*args, chunk_size=chunk_size), _world(*args), atol=1e-6)


def test_leading_batch_axes_broadcast():
  rot = np.stack([_motion(2, 3, seed=s)[0] for s in range(4)]).reshape(2, 2, 2, 3, 3, 3)
  trans = np.random.default_rng(16).normal(size=(2, 2, 2, 3, 3))
  weights = _softmax_weights(5, 2, seed=17)  # shared by the batch
  verts = np.random.default_rng(18).normal(size=(2, 1, 5, 3))  # broadcast over the second batch axis
  out = np.asarray(_root_relative(*_f32(rot, trans, weights, verts), chunk_size=2))
  assert out.shape == (2, 2, 2, 5, 3)
  for a in range(2):
    for b in range(2):
      np.testing.assert_allclose(out[a, b], _numpy_paper_equation(rot[a, b], trans[a, b], weights, verts[a, 0]),
                                 atol=2e-5)


def test_weights_must_cover_the_non_root_components():
  rot, trans = _motion(2, 4, seed=19)
  with pytest.raises(ValueError, match="J - 1"):
    skinning.blend_root_relative(*_f32(rot, trans, np.ones((3, 4)) / 4, np.zeros((3, 3))))


@pytest.mark.parametrize("fn,chunk_size", [(_root_relative, 3), (_world, None)])
def test_gradients_match_finite_differences(fn, chunk_size):
  rot, trans = _motion(2, 3, seed=20)
  weights = _softmax_weights(5, 2, seed=21)
  verts = np.random.default_rng(22).normal(size=(5, 3))
  with jax.enable_x64(True):
    args = tuple(jnp.asarray(a) for a in (rot, trans, weights, verts))
    check_grads(functools.partial(fn, chunk_size=chunk_size), args, order=1, modes=("rev",), eps=1e-6)


def test_chunking_bounds_memory_for_two_million_vertices():
  """64 frames x 2M vertices x 32 components: chunked, the scratch memory stays near one output's size."""
  num_frames, num_components, num_verts = 64, 32, 2_000_000
  shapes = (jax.ShapeDtypeStruct((num_frames, num_components, 3, 3), jnp.float32),
            jax.ShapeDtypeStruct((num_frames, num_components, 3), jnp.float32),
            jax.ShapeDtypeStruct((num_verts, num_components - 1), jnp.float32),
            jax.ShapeDtypeStruct((num_verts, 3), jnp.float32))
  output_bytes = num_frames * num_verts * 3 * 4

  def temp_bytes(chunk_size):
    fn = jax.jit(functools.partial(skinning.blend_root_relative, chunk_size=chunk_size))
    return fn.lower(*shapes).compile().memory_analysis().temp_size_in_bytes

  # Unchunked, the blended 3x4 matrices of every vertex and frame alone are 4 outputs.
  assert temp_bytes(None) > 4 * output_bytes
  assert temp_bytes(65536) < 1.5 * output_bytes
