"""Welding: vertices that share a position are one vertex for prediction and fitting, and stay one on output.

Meshes are often split along UV and normal seams (the glTF Fox is a triangle soup: 1,728 vertices at 290
positions). Copies of one point that get different skinning weights move apart and open cracks. The fitting
stage works on the welded mesh and scatters its weights back, so copies share weights exactly.

A fine mesh is fitted through a coarse proxy (`proxy`): the welded mesh simplified by quadric edge collapse
(`fast_simplification`) to at most a given number of vertices. The fit's cost grows with the mesh, and the same
shape cut finer was fitted worse (the demo's fox split into 18,434 positions: 4.00% error whole, 3.84% through a
proxy of 1,200, 3.88% as it is; `experiments/bench/fit_density.py`, docs/FITTING.md). Weights go to the proxy
from the nearest fine vertex, and back by the barycentrics of each fine vertex's closest point on the proxy, a
function of position: copies of a position still share their weights.
"""

from __future__ import annotations

import dataclasses

import fast_simplification
import numpy as np
import trimesh
from scipy.spatial import cKDTree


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


def normal_groups(faces_Fx3: np.ndarray) -> np.ndarray:
  """(F, 3): each face corner's vertex in the mesh as given, numbered 0.. over the vertices the faces use. The
  welded faces move the positions; these say which corners a renderer's smooth normals are shared by: copies of a
  position split in the input (a hard edge, a UV seam, a triangle soup's every corner) keep one normal each
  (`ops.fitting.smooth_normals`)."""
  _, inverse = np.unique(np.asarray(faces_Fx3, np.int64), return_inverse=True)
  return inverse.reshape(-1, 3)


def with_area(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, relative: float = 0.0) -> np.ndarray:
  """(F,) bool: the faces with three distinct vertices and an area (in float32, as the fit computes it) above
  `relative` times the squared bounding-box diagonal. A face of no area has no normal and no pixel, and its
  zero-length edges and normal make the fit's gradients NaN (the norm's gradient at zero)."""
  faces = np.asarray(faces_Fx3, np.int64)
  verts = np.asarray(verts_Vx3, np.float32)
  tris = verts[faces]
  area = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
  distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
  return distinct & (area > relative * float(np.sum(np.ptp(verts, axis=0).astype(np.float64) ** 2)))


@dataclasses.dataclass(frozen=True)
class Proxy:
  """A coarse mesh standing in for a fine one (module docstring), with the maps between their vertices."""
  verts: np.ndarray  # (P, 3) float32
  faces: np.ndarray  # (G, 3)
  nearest: np.ndarray  # (P,) the fine vertex nearest each proxy vertex
  fine_face: np.ndarray  # (U,) the proxy face holding each fine vertex's closest point
  fine_bary: np.ndarray  # (U, 3) that point's barycentrics on it

  def to_proxy(self, per_fine_UxC: np.ndarray) -> np.ndarray:
    """Fine values on the proxy's vertices, each that of its nearest fine vertex: `(U, ...) -> (P, ...)`."""
    return np.asarray(per_fine_UxC)[self.nearest]

  def to_fine(self, per_proxy_PxC: np.ndarray) -> np.ndarray:
    """Proxy values on the fine vertices, interpolated at their closest points: `(P, C) -> (U, C)`."""
    corners = np.asarray(per_proxy_PxC, np.float64)[self.faces[self.fine_face]]  # (U, 3, C)
    return np.einsum("uj,ujc->uc", self.fine_bary, corners)


def closest_on_faces(points_Nx3: np.ndarray, verts_Px3: np.ndarray, faces_Gx3: np.ndarray,
                     candidates: int = 16) -> tuple[np.ndarray, np.ndarray]:
  """The face of a mesh nearest each point and the barycentrics of the closest point on it: (N,), (N, 3).

  Searched among the `candidates` faces whose centroids are nearest the point: exact unless a face far larger
  than its neighbours holds the closest point while its centroid is not among those (a simplified mesh's faces
  are of similar sizes)."""
  points = np.asarray(points_Nx3, np.float64)
  verts, faces = np.asarray(verts_Px3, np.float64), np.asarray(faces_Gx3, np.int64)
  tris = verts[faces]
  k = min(candidates, len(faces))
  _, near = cKDTree(tris.mean(axis=1)).query(points, k=k)
  near = near.reshape(len(points), k)
  best_face = np.zeros(len(points), np.int64)
  best_dist = np.full(len(points), np.inf)
  best_point = np.zeros_like(points)
  for j in range(k):
    face = near[:, j]
    closest = trimesh.triangles.closest_point(tris[face], points)
    dist = np.linalg.norm(closest - points, axis=1)
    better = dist < best_dist
    best_face[better], best_dist[better], best_point[better] = face[better], dist[better], closest[better]
  bary = trimesh.triangles.points_to_barycentric(tris[best_face], best_point)
  bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, None)
  return best_face, bary / np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)


def proxy(verts_Ux3: np.ndarray, faces_Fx3: np.ndarray, max_vertices: int) -> Proxy | None:
  """The mesh simplified to at most `max_vertices` vertices (module docstring); None if it has no more already."""
  verts, faces = np.asarray(verts_Ux3, np.float64), np.asarray(faces_Fx3, np.int64)
  if len(verts) <= max_vertices:
    return None
  target = 2 * max_vertices  # faces: a closed mesh has about twice as many as vertices
  for _ in range(8):
    # A quarter of the faces at a time: in one step from 147,456 faces to 2,400 the fox lost the tip of a part
    # (0.12 of the unit box off the mesh at worst), in steps 0.018.
    coarse, coarse_faces = verts, faces.astype(np.int32)
    while len(coarse_faces) > target:
      coarse, coarse_faces = fast_simplification.simplify(coarse, coarse_faces.astype(np.int32),
                                                          target_count=max(target, len(coarse_faces) // 4))
    used = np.unique(coarse_faces)
    if len(used) <= max_vertices:
      break
    target = int(target * max_vertices / len(used) * 0.95)
  else:
    raise ValueError(f"could not simplify {len(verts)} vertices to {max_vertices}")
  # Collapses can leave vertices on top of each other and faces of no area: welded, and those faces dropped.
  welded = weld(coarse, coarse_faces)
  coarse, coarse_faces = welded.verts.astype(np.float64), welded.faces
  coarse_faces = coarse_faces[with_area(coarse, coarse_faces, 1e-10)]
  used = np.unique(coarse_faces)
  renumber = np.full(len(coarse), -1, np.int64)
  renumber[used] = np.arange(len(used))
  coarse, coarse_faces = coarse[used], renumber[coarse_faces]
  _, nearest = cKDTree(verts).query(coarse)
  fine_face, fine_bary = closest_on_faces(verts, coarse, coarse_faces)
  return Proxy(verts=coarse.astype(np.float32), faces=coarse_faces, nearest=np.asarray(nearest, np.int64),
               fine_face=fine_face, fine_bary=fine_bary)
