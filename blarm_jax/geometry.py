"""Numpy geometry shared by the readers, writers, renderer, data generator, inference and evaluation.

Rigid transforms are pairs `(rot (...,3,3), trans (...,3))` acting as x -> R x + t. The network's own math (jnp,
differentiable) is in `ops/`; this module is float64 numpy for the code around it.
"""

from __future__ import annotations

import numpy as np


# ----------------------------------------------------------------------------------------------- rigid algebra


def compose(rot_a: np.ndarray, trans_a: np.ndarray, rot_b: np.ndarray,
            trans_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(A o B)(x) = R_a (R_b x + t_b) + t_a, over matching leading axes."""
  return rot_a @ rot_b, np.einsum("...ij,...j->...i", rot_a, trans_b) + trans_a


def invert(rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The inverse rigid transform x -> R^T (x - t)."""
  rot_t = np.swapaxes(rot, -1, -2)
  return rot_t, -np.einsum("...ij,...j->...i", rot_t, trans)


def world_from_relative(rot_xJ: np.ndarray, trans_xJ: np.ndarray
                        ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
  """Root-relative transforms (..., J) -> (root (...), world bones (..., J-1)) with world_i = root o rel_i."""
  root_rot, root_trans = rot_xJ[..., 0, :, :], trans_xJ[..., 0, :]
  world_rot, world_trans = compose(root_rot[..., None, :, :], root_trans[..., None, :], rot_xJ[..., 1:, :, :],
                                   trans_xJ[..., 1:, :])
  return (root_rot, root_trans), (world_rot, world_trans)


def unnormalize_transforms(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray, center_3: np.ndarray,
                           scale: float) -> tuple[np.ndarray, np.ndarray]:
  """Transforms x -> R x + t of the normalized frame (x_n = (x - c) s) in input coordinates: t' = t/s + c - R c."""
  rot = np.asarray(rot_Nx3x3, np.float64)
  center = np.asarray(center_3, np.float64)
  trans = np.asarray(trans_Nx3, np.float64) / scale + center - np.einsum("...ij,j->...i", rot, center)
  return rot, trans


# ----------------------------------------------------------------------------------------------- normalization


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


# ----------------------------------------------------------------------------------------------- frames in time


def window_starts(num_frames: int, max_frames: int) -> list[int]:
  """Starts of the windows covering `num_frames` frames, consecutive windows sharing one frame."""
  if num_frames <= max_frames:
    return [0]
  stride = max_frames - 1
  return [w * stride for w in range(-(-(num_frames - 1) // stride))]


def pad_frames(frames_Tx: np.ndarray, length: int) -> np.ndarray:
  """The frames, then the last one repeated up to `length` frames (unchanged when already that long)."""
  frames_Tx = np.asarray(frames_Tx)
  missing = length - frames_Tx.shape[0]
  if missing <= 0:
    return frames_Tx
  return np.concatenate([frames_Tx, np.repeat(frames_Tx[-1:], missing, axis=0)])
