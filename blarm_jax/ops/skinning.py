"""Linear blend skinning with a root component (the paper's "Blended motion" equation).

There are J rigid components per frame; component 0 is the root, and the per-vertex weights range over the
K = J - 1 non-root components. Rotations act on column vectors (x' = R @ x).

All functions accept leading batch axes on every argument (broadcast against each other). `chunk_size` splits the
vertices into chunks processed one after another with `lax.map` (the last chunk zero-padded), so that the per-vertex
blended transforms, T x chunk x 3 x 4, are the only intermediate and a mesh of millions of vertices blends in
bounded memory: the scratch space is about one output (the chunk results are laid out chunk-major and transposed
into T x V x 3) plus one chunk's intermediates. Each chunk is rematerialized in the backward pass, so gradients
stay bounded too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# The outputs are vertex positions: full float32 products, not the TF32/bf16 passes that the default precision
# allows on GPUs and TPUs (errors of ~1e-3 of the object's size). These contractions are a small part of a step.
_PRECISION = jax.lax.Precision.HIGHEST


def _align_batch_ranks(arrays: tuple[jax.Array, ...], core_ranks: tuple[int, ...]) -> list[jax.Array]:
  """Prepends size-1 axes so all arrays have the same number of leading batch axes.

  Broadcasting is then between equal ranks (allowed under jax_numpy_rank_promotion="raise"), and size-1 axes are
  not materialized: jnp.vectorize maps over them with in_axes=None.
  """
  arrays = [jnp.asarray(a) for a in arrays]
  num_lead = max(a.ndim - r for a, r in zip(arrays, core_ranks))
  return [a.reshape((1,) * (num_lead - (a.ndim - r)) + a.shape) for a, r in zip(arrays, core_ranks)]


def component_world_transforms(rotations: jax.Array, translations: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Composes each non-root component with the root: ordinary LBS bones in world space.

  Args:
    rotations: ...xTxJx3x3, component 0 the root.
    translations: ...xTxJx3.

  Returns:
    (world_rot ...xTxKx3x3, world_trans ...xTxKx3) with world_rot = R_root R_i and
    world_trans = R_root t_i + t_root, for the K = J - 1 non-root components i.
  """
  rotations, translations = _align_batch_ranks((rotations, translations), (4, 3))
  root_rot = rotations[..., 0:1, :, :]
  root_trans = translations[..., 0:1, :]
  world_rot = jnp.matmul(root_rot, rotations[..., 1:, :, :], precision=_PRECISION)
  world_trans = jnp.matmul(root_rot, translations[..., 1:, :, None], precision=_PRECISION)[..., 0] + root_trans
  return world_rot, world_trans


def _blend_chunk(affine_TxKx3x4: jax.Array, weights_CxK: jax.Array, verts_Cx3: jax.Array) -> jax.Array:
  """sum_k w_ck (A_tk [x_c; 1]) for one chunk of vertices -> TxCx3."""
  # Blending the 3x4 matrices first (one K-contraction GEMM) keeps the intermediate at 12 numbers per vertex and
  # frame, instead of the 3K numbers of transforming every vertex by every component.
  blended_TxCx3x4 = jnp.einsum("ck,tkab->tcab", weights_CxK, affine_TxKx3x4, precision=_PRECISION)
  return (jnp.einsum("tcab,cb->tca", blended_TxCx3x4[..., :3], verts_Cx3, precision=_PRECISION)
          + blended_TxCx3x4[..., 3])


def _blend_affine(affine_TxKx3x4: jax.Array, weights_VxK: jax.Array, verts_Vx3: jax.Array,
                  chunk_size: int | None) -> jax.Array:
  """Blends per-component affine maps over vertices, optionally in chunks of vertices -> TxVx3."""
  num_verts = verts_Vx3.shape[0]
  if chunk_size is None or chunk_size >= num_verts:
    return _blend_chunk(affine_TxKx3x4, weights_VxK, verts_Vx3)
  if chunk_size < 1:
    raise ValueError(f"chunk_size must be positive, got {chunk_size}")
  num_chunks = -(-num_verts // chunk_size)
  pad = num_chunks * chunk_size - num_verts
  # Zero weights and vertices in the padding: their outputs are computed and then sliced away.
  weights = jnp.pad(weights_VxK, ((0, pad), (0, 0))).reshape(num_chunks, chunk_size, -1)
  verts = jnp.pad(verts_Vx3, ((0, pad), (0, 0))).reshape(num_chunks, chunk_size, 3)
  blend = jax.checkpoint(lambda wv: _blend_chunk(affine_TxKx3x4, wv[0], wv[1]))
  out_NxTxCx3 = jax.lax.map(blend, (weights, verts))
  num_frames = affine_TxKx3x4.shape[0]
  out_TxVx3 = jnp.moveaxis(out_NxTxCx3, 0, 1).reshape(num_frames, num_chunks * chunk_size, 3)
  return out_TxVx3[:, :num_verts]


def _affine(rot_TxKx3x3: jax.Array, trans_TxKx3: jax.Array) -> jax.Array:
  return jnp.concatenate([rot_TxKx3x3, trans_TxKx3[..., None]], axis=-1)


def blend_world(world_rot: jax.Array, world_trans: jax.Array, weights: jax.Array, verts: jax.Array,
                chunk_size: int | None = None) -> jax.Array:
  """Ordinary LBS: x_hat = sum_k w_k (R_k x + t_k).

  Args:
    world_rot: ...xTxKx3x3 world rotations of the K bones.
    world_trans: ...xTxKx3 world translations.
    weights: ...xVxK skinning weights (not renormalized here).
    verts: ...xVx3 rest positions.
    chunk_size: vertices per chunk, None for all at once.

  Returns:
    ...xTxVx3 skinned positions.
  """
  def single(rot, trans, w, x):
    return _blend_affine(_affine(rot, trans), w, x, chunk_size)

  return jnp.vectorize(single, signature="(t,k,a,b),(t,k,a),(v,k),(v,a)->(t,v,a)")(
      *_align_batch_ranks((world_rot, world_trans, weights, verts), (4, 3, 2, 2)))


def blend_root_relative(rotations: jax.Array, translations: jax.Array, weights: jax.Array, verts: jax.Array,
                        chunk_size: int | None = None) -> jax.Array:
  """Root-relative LBS, the paper's equation: x_hat = R_root (sum_i w_i (R_i x + t_i)) + t_root.

  The non-root transforms are blended in the root's local frame, then the root transform is applied once. For
  weights that sum to one this equals `blend_world` with `component_world_transforms`; for other weights the root
  translation is still added exactly once, as in the equation.

  Args:
    rotations: ...xTxJx3x3, component 0 the root.
    translations: ...xTxJx3.
    weights: ...xVxK over the K = J - 1 non-root components.
    verts: ...xVx3 canonical positions.
    chunk_size: vertices per chunk, None for all at once.

  Returns:
    ...xTxVx3 animated positions.
  """
  def single(rot, trans, w, x):
    if w.shape[-1] != rot.shape[1] - 1:
      raise ValueError(f"weights have {w.shape[-1]} components, expected J - 1 = {rot.shape[1] - 1}")
    root_rot = rot[:, 0:1]
    # R_root (R_i x + t_i) = (R_root R_i) x + R_root t_i: fold the root rotation into each component's affine map,
    # so the blend is one pass over vertices; the root translation is added after blending.
    rel_rot = jnp.matmul(root_rot, rot[:, 1:], precision=_PRECISION)
    rel_trans = jnp.matmul(root_rot, trans[:, 1:, :, None], precision=_PRECISION)[..., 0]
    blended = _blend_affine(_affine(rel_rot, rel_trans), w, x, chunk_size)
    return blended + trans[:, 0:1]

  return jnp.vectorize(single, signature="(t,j,a,b),(t,j,a),(v,k),(v,a)->(t,v,a)")(
      *_align_batch_ranks((rotations, translations, weights, verts), (4, 3, 2, 2)))
