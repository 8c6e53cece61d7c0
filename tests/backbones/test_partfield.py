"""PartField features carried to vertices and points, against a hand-computed two-triangle example."""

from __future__ import annotations

import numpy as np
import pytest

from blarm_jax.backbones import partfield
from blarm_jax.errors import UserError

# Two triangles sharing the edge 1-2: face 0 = (0, 1, 2) has area 2 * 2 / 2 = 2; face 1 = (1, 3, 2) has area
# |(v3 - v1) x (v2 - v1)| / 2 = |(-0.5, 1.5) x (-2, 2)| / 2 = |-1 + 3| / 2 = 1.
VERTICES = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [1.5, 1.5, 0]], np.float32)
FACES = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
FACE_FEATURES = np.array([[1.0, 0.0], [0.0, 3.0]], np.float32)


def _save(tmp_path, array, name="part_feat_mesh_0.npy"):
  path = tmp_path / name
  np.save(path, array)
  return path


def test_face_areas_by_hand():
  np.testing.assert_allclose(partfield.face_areas(VERTICES, FACES), [2.0, 1.0])


def test_per_face_to_vertices_and_points(tmp_path):
  feats = partfield.read_partfield_features(_save(tmp_path, FACE_FEATURES), num_faces=2, num_vertices=4)
  assert feats.kind == "face"
  per_vertex = partfield.features_at_vertices(feats, VERTICES, FACES)
  # Vertex 0 only on face 0, vertex 3 only on face 1; vertices 1 and 2 on both: (2 * f0 + 1 * f1) / 3.
  want = np.array([[1, 0], [2 / 3, 1], [2 / 3, 1], [0, 3]], np.float32)
  np.testing.assert_allclose(per_vertex, want, atol=1e-6)
  points = partfield.features_at_points(feats, FACES, np.array([1, 0, 1]), np.full((3, 3), 1 / 3))
  np.testing.assert_allclose(points, FACE_FEATURES[[1, 0, 1]])


def test_per_vertex_to_points_barycentric(tmp_path):
  vertex_features = np.array([[0, 1], [2, 0], [4, 0], [6, 8]], np.float32)
  feats = partfield.read_partfield_features(_save(tmp_path, vertex_features), num_faces=2, num_vertices=4)
  assert feats.kind == "vertex"
  np.testing.assert_array_equal(partfield.features_at_vertices(feats, VERTICES, FACES), vertex_features)
  bary = np.array([[0.5, 0.25, 0.25], [0.0, 1.0, 0.0]])
  points = partfield.features_at_points(feats, FACES, np.array([0, 1]), bary)
  # Point 0 on face (0, 1, 2): 0.5 * (0, 1) + 0.25 * (2, 0) + 0.25 * (4, 0); point 1 is vertex 3 of face (1, 3, 2).
  np.testing.assert_allclose(points, [[1.5, 0.5], [6, 8]], atol=1e-6)


def test_degenerate_and_unused_vertices():
  vertices = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 5, 5]], np.float32)  # face 0 is a zero-area sliver
  faces = np.array([[0, 1, 2]], np.int32)
  out = partfield.face_to_vertex_features(np.array([[4.0, -1.0]]), vertices, faces)
  np.testing.assert_allclose(out, [[4, -1], [4, -1], [4, -1], [0, 0]])


def test_size_mismatch_names_file_and_counts(tmp_path):
  path = _save(tmp_path, np.zeros((5, 448), np.float32))
  with pytest.raises(UserError) as err:
    partfield.read_partfield_features(path, num_faces=2, num_vertices=4)
  message = str(err.value)
  assert str(path) in message and "5 rows" in message and "F = 2" in message and "V = 4" in message
  with pytest.raises(UserError, match="has 2 rows, expected V = 4"):
    partfield.read_partfield_features(_save(tmp_path, FACE_FEATURES), 2, 4, kind="vertex")


def test_bad_files(tmp_path):
  with pytest.raises(UserError, match="file not found"):
    partfield.read_partfield_features(tmp_path / "missing.npy", 2, 4)
  with pytest.raises(UserError, match="2-D"):
    partfield.read_partfield_features(_save(tmp_path, np.zeros(4)), 2, 4)
  (tmp_path / "junk.npy").write_bytes(b"not an array")
  with pytest.raises(UserError, match="readable"):
    partfield.read_partfield_features(tmp_path / "junk.npy", 2, 4)
