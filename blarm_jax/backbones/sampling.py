"""Deterministic farthest point sampling.

Greedy farthest point sampling from index 0: the first sample is point 0, every next sample is the point whose
squared distance to the nearest already chosen sample is largest (ties go to the lowest index). This is the order
that `torch_cluster.fps(..., random_start=False)` produces, which TripoSG uses to pick its query points.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def _squared_distances(points_Nx3: jax.Array, point_3: jax.Array) -> jax.Array:
  # Summed coordinate by coordinate, in a fixed order, so that near-ties resolve like a plain loop.
  diff_Nx3 = points_Nx3 - point_3[None, :]
  return diff_Nx3[:, 0] * diff_Nx3[:, 0] + diff_Nx3[:, 1] * diff_Nx3[:, 1] + diff_Nx3[:, 2] * diff_Nx3[:, 2]


def _fps_single(points_Nx3: jax.Array, num_samples: int, start_index: int) -> jax.Array:
  points_Nx3 = points_Nx3.astype(jnp.float32)
  indices_S = jnp.zeros((num_samples,), jnp.int32).at[0].set(start_index)
  min_dist_N = _squared_distances(points_Nx3, points_Nx3[start_index])

  def body(i, carry):
    indices_S, min_dist_N = carry
    next_index = jnp.argmax(min_dist_N).astype(jnp.int32)
    indices_S = indices_S.at[i].set(next_index)
    min_dist_N = jnp.minimum(min_dist_N, _squared_distances(points_Nx3, points_Nx3[next_index]))
    return indices_S, min_dist_N

  indices_S, _ = jax.lax.fori_loop(1, num_samples, body, (indices_S, min_dist_N))
  return indices_S


@functools.partial(jax.jit, static_argnames=("num_samples", "start_index"))
def farthest_point_sampling(points_BxNx3: jax.Array, num_samples: int, start_index: int = 0) -> jax.Array:
  """Indices of `num_samples` farthest-point samples of each point set.

  Args:
    points_BxNx3: points, with any number of leading batch axes (`(N, 3)` works too).
    num_samples: how many indices to return per point set (at most N).
    start_index: the first sample.

  Returns:
    int32 indices into the N axis, shape `(..., num_samples)`, in the order they were chosen.
  """
  num_points = points_BxNx3.shape[-2]
  if points_BxNx3.shape[-1] != 3:
    raise ValueError(f"points must end in 3 coordinates, got shape {points_BxNx3.shape}")
  if not 0 < num_samples <= num_points:
    raise ValueError(f"num_samples must be in [1, {num_points}], got {num_samples}")
  if not 0 <= start_index < num_points:
    raise ValueError(f"start_index must be in [0, {num_points}), got {start_index}")
  batch_shape = points_BxNx3.shape[:-2]
  flat_points_BxNx3 = points_BxNx3.reshape((-1, num_points, 3))
  sample = functools.partial(_fps_single, num_samples=num_samples, start_index=start_index)
  indices_BxS = jax.vmap(sample)(flat_points_BxNx3)
  return indices_BxS.reshape(batch_shape + (num_samples,))
