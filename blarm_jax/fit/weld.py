"""Welding: vertices that share a position are one vertex for prediction and fitting, and stay one on output.

Meshes are often split along UV and normal seams (the glTF Fox is a triangle soup: 1,728 vertices at 290
positions). Copies of one point that get different skinning weights move apart and open cracks. The fitting
stage works on the welded mesh and scatters its weights back, so copies share weights exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Weld:
  verts: np.ndarray  # (U, 3) the distinct positions
  faces: np.ndarray  # (F, 3) the faces over them
  inverse: np.ndarray  # (V,) welded index of every input vertex

  def gather(self, per_welded_UxC: np.ndarray) -> np.ndarray:
    """Welded values back on every input vertex: `(U, ...) -> (V, ...)` (along the last-but-one axis for 3-D)."""
    return np.take(per_welded_UxC, self.inverse, axis=-2 if np.ndim(per_welded_UxC) >= 3 else 0)

  def average(self, per_vertex_VxC: np.ndarray) -> np.ndarray:
    """Per-vertex values averaged over the copies of each position: `(V, C) -> (U, C)`."""
    values = np.asarray(per_vertex_VxC, np.float64)
    sums = np.zeros((len(self.verts),) + values.shape[1:])
    np.add.at(sums, self.inverse, values)
    counts = np.bincount(self.inverse, minlength=len(self.verts)).reshape((-1,) + (1,) * (values.ndim - 1))
    return sums / counts


def weld(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, tolerance: float = 1e-6) -> Weld:
  """Merges vertices whose positions agree to `tolerance` of the bounding-box diagonal (a grid of that size)."""
  verts = np.asarray(verts_Vx3, np.float64)
  diagonal = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0))) or 1.0
  keys = np.round((verts - verts.min(axis=0)) / (tolerance * diagonal)).astype(np.int64)
  _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
  inverse = inverse.reshape(-1)
  return Weld(verts=verts[first].astype(np.float32), faces=inverse[np.asarray(faces_Fx3, np.int64)],
              inverse=inverse)
