"""Static meshes: loading, the unit-box normalization of the paper (appendix C), surface sampling."""

from __future__ import annotations

import numpy as np


def unit_box_transform(verts_Vx3: np.ndarray) -> tuple[np.ndarray, float]:
  """The paper's normalization: center the bounding box at the origin, longest side 1.

  Returns `(center_3, scale)` so that `normalized = (verts - center) * scale`; the same transform is applied to
  every frame of a sequence. A degenerate (zero-size) box gets scale 1.
  """
  verts_Vx3 = np.asarray(verts_Vx3, dtype=np.float64)
  lo, hi = verts_Vx3.min(axis=0), verts_Vx3.max(axis=0)
  center_3 = (lo + hi) / 2.0
  extent = float((hi - lo).max())
  scale = 1.0 / extent if extent > 0 else 1.0
  return center_3.astype(np.float32), scale
