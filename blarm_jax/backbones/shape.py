"""The shape encoder interface: surface points (B,N,3) + normals (B,N,3) -> dense shape tokens (B,M,C)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax


@runtime_checkable
class ShapeEncoder(Protocol):
  """A Linen module (trainable or frozen) turning sampled surface points with normals into M tokens of width
  C = `embed_dim`; points are in the unit-box normalization of the canonical mesh.
  """

  embed_dim: int

  def __call__(self, points_BxNx3: jax.Array, normals_BxNx3: jax.Array) -> jax.Array:
    ...
