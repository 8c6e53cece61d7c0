"""Semantic part features from PartField's own output files, carried to mesh vertices and surface points.

PartField writes one `.npy` array per mesh: per face by default (`part_feat_{uid}_0.npy`, shape (F, 448)) or per
vertex ((V, 448)). It computes them on the mesh as it loaded it, so a file only fits a mesh with the same face
order (per-face files) or the same vertex list (per-vertex files); the row count is checked against both.

Carrying features across:
- per face -> per vertex: the area-weighted average of the faces incident to the vertex (a big triangle speaks
  for more of the surface around the vertex than a sliver does). A vertex whose incident faces all have zero
  area takes their plain average; a vertex on no face gets zeros.
- to surface points sampled with (face index, barycentric coordinates): per-face features are read off the
  point's face directly; per-vertex features are interpolated with the barycentric weights.

These run on the host in numpy: part features are an input that data preparation computes once per mesh.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Literal

import numpy as np

from blarm_jax.errors import UserError

Kind = Literal["face", "vertex"]


@dataclasses.dataclass(frozen=True)
class PartFieldFeatures:
  """Features as PartField wrote them: one row per face or one row per vertex."""

  values: np.ndarray  # (F, C) or (V, C) float32
  kind: Kind


def read_partfield_features(path: str | os.PathLike, num_faces: int, num_vertices: int,
                            kind: Kind | None = None) -> PartFieldFeatures:
  """Reads a PartField `.npy` and tells per-face from per-vertex by its row count.

  Args:
    path: the `.npy` file.
    num_faces, num_vertices: F and V of the mesh the features are for.
    kind: "face" or "vertex" to insist on one; None decides from the rows (per face when F == V).

  Raises:
    UserError: an unreadable file, a non-2-D or non-finite array, or a row count that fits neither the faces
      nor the vertices (the message names the file, the expected F or V and the actual rows).
  """
  try:
    array = np.load(path, allow_pickle=False)
  except FileNotFoundError as e:
    raise UserError("file not found", path) from e
  except (OSError, ValueError) as e:
    raise UserError(f"not a readable .npy array ({e})", path) from e
  if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
    raise UserError(f"expected a 2-D numeric array (rows, channels), got {array.dtype} of shape {array.shape}",
                    path)
  rows = array.shape[0]
  if kind == "face" and rows != num_faces:
    raise UserError(f"has {rows} rows, expected F = {num_faces} (one per face of the mesh)", path)
  if kind == "vertex" and rows != num_vertices:
    raise UserError(f"has {rows} rows, expected V = {num_vertices} (one per vertex of the mesh)", path)
  if kind is None:
    if rows == num_faces:
      kind = "face"
    elif rows == num_vertices:
      kind = "vertex"
    else:
      raise UserError(f"has {rows} rows, expected F = {num_faces} (per face) or V = {num_vertices} (per vertex)",
                      path)
  values = array.astype(np.float32)
  if not np.all(np.isfinite(values)):
    raise UserError("features contain NaN or infinite values", path)
  return PartFieldFeatures(values, kind)


def face_areas(vertices_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> np.ndarray:
  """Triangle areas (F,)."""
  tri_Fx3x3 = np.asarray(vertices_Vx3, np.float64)[np.asarray(faces_Fx3)]
  cross_Fx3 = np.cross(tri_Fx3x3[:, 1] - tri_Fx3x3[:, 0], tri_Fx3x3[:, 2] - tri_Fx3x3[:, 0])
  return 0.5 * np.linalg.norm(cross_Fx3, axis=-1)


def face_to_vertex_features(face_features_FxC: np.ndarray, vertices_Vx3: np.ndarray,
                            faces_Fx3: np.ndarray) -> np.ndarray:
  """Per-vertex features (V, C): area-weighted average over each vertex's incident faces."""
  faces_Fx3 = np.asarray(faces_Fx3, np.int64)
  face_features_FxC = np.asarray(face_features_FxC, np.float64)
  num_vertices, channels = len(vertices_Vx3), face_features_FxC.shape[1]
  corner_face_3F = np.tile(np.arange(len(faces_Fx3)), 3)
  corner_vertex_3F = faces_Fx3.T.reshape(-1)
  area_F = face_areas(vertices_Vx3, faces_Fx3)

  def accumulate(weight_F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sums_VxC = np.zeros((num_vertices, channels))
    np.add.at(sums_VxC, corner_vertex_3F, face_features_FxC[corner_face_3F] * weight_F[corner_face_3F, None])
    totals_V = np.bincount(corner_vertex_3F, weights=weight_F[corner_face_3F], minlength=num_vertices)
    return sums_VxC, totals_V

  sums_VxC, totals_V = accumulate(area_F)
  # Fallback for vertices whose incident faces are all degenerate: the plain average of those faces.
  plain_sums_VxC, counts_V = accumulate(np.ones_like(area_F))
  use_area_V = totals_V > 0
  out_VxC = np.zeros((num_vertices, channels))
  out_VxC[use_area_V] = sums_VxC[use_area_V] / totals_V[use_area_V, None]
  use_plain_V = ~use_area_V & (counts_V > 0)
  out_VxC[use_plain_V] = plain_sums_VxC[use_plain_V] / counts_V[use_plain_V, None]
  return out_VxC.astype(np.float32)


def features_at_vertices(features: PartFieldFeatures, vertices_Vx3: np.ndarray,
                         faces_Fx3: np.ndarray) -> np.ndarray:
  """Per-vertex features (V, C) of the mesh, whichever way PartField wrote them."""
  if features.kind == "vertex":
    return features.values
  return face_to_vertex_features(features.values, vertices_Vx3, faces_Fx3)


def features_at_points(features: PartFieldFeatures, faces_Fx3: np.ndarray, face_index_N: np.ndarray,
                       barycentric_Nx3: np.ndarray) -> np.ndarray:
  """Features (N, C) at surface points given by face index and barycentric coordinates on that face."""
  face_index_N = np.asarray(face_index_N, np.int64)
  if features.kind == "face":
    return features.values[face_index_N]
  corners_Nx3 = np.asarray(faces_Fx3, np.int64)[face_index_N]
  corner_features_Nx3xC = features.values[corners_Nx3]
  weights_Nx3 = np.asarray(barycentric_Nx3, np.float32)
  return np.einsum("nk,nkc->nc", weights_Nx3, corner_features_Nx3xC).astype(np.float32)
