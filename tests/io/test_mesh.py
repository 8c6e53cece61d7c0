"""Static mesh loading and surface sampling, checked against trimesh, hand-written files and closed forms."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from blarm_jax.data.sequence import load_sequence
from blarm_jax.errors import UserError
from blarm_jax.io import mesh


def _random_mesh(rng: np.random.Generator, num_verts: int = 30, num_faces: int = 40) -> tuple[np.ndarray, np.ndarray]:
  verts = rng.normal(size=(num_verts, 3))
  faces = np.stack([rng.choice(num_verts, 3, replace=False) for _ in range(num_faces)])
  return verts, faces


# ----------------------------------------------------------------------------------------------------------------
# Loading.


def test_load_obj_ply_off_keep_vertex_order(tmp_path):
  rng = np.random.default_rng(0)
  verts, faces = _random_mesh(rng)
  verts[-1] = [9.0, 9.0, 9.0]
  faces = faces[np.all(faces != len(verts) - 1, axis=1)]  # the last vertex is on no face: it must still be kept
  colors = rng.integers(0, 256, size=(len(verts), 4), dtype=np.uint8)
  colors[:, 3] = 255
  ply = tmp_path / "m.ply"
  trimesh.Trimesh(verts, faces, vertex_colors=colors, process=False).export(ply)
  # Hand-written OFF and OBJ (OBJ with one uv per vertex, counted from the image bottom).
  off = tmp_path / "m.off"
  off.write_text("OFF\n%d %d 0\n" % (len(verts), len(faces))
                 + "".join("%.9f %.9f %.9f\n" % tuple(v) for v in verts)
                 + "".join("3 %d %d %d\n" % tuple(f) for f in faces))
  plain_obj = tmp_path / "plain.obj"
  plain_obj.write_text("".join("v %.9f %.9f %.9f\n" % tuple(v) for v in verts)
                       + "".join("f %d %d %d\n" % tuple(f + 1) for f in faces))
  for path in (ply, off, plain_obj):
    v, f, extras = mesh.load_mesh(path)
    assert v.dtype == np.float32 and f.dtype == np.int32, path.name
    np.testing.assert_allclose(v, verts, atol=1e-6, err_msg=path.name)
    np.testing.assert_array_equal(f, faces, err_msg=path.name)
  np.testing.assert_array_equal(mesh.load_mesh(ply)[2]["vertex_colors"], colors[:, :3])

  # OBJ with one uv per vertex (counted from the image bottom): order kept, v flipped to the top-left origin.
  # (An OBJ vertex no face uses is dropped once uvs are present: trimesh builds one vertex per used corner.)
  used = np.unique(faces)
  remap = np.full(len(verts), -1)
  remap[used] = np.arange(len(used))
  verts_used, faces_used = verts[used], remap[faces]
  uv = rng.uniform(size=(len(verts_used), 2))
  obj = tmp_path / "m.obj"
  obj.write_text("".join("v %.9f %.9f %.9f\n" % tuple(v) for v in verts_used)
                 + "".join("vt %.9f %.9f\n" % tuple(t) for t in uv)
                 + "".join("f %d/%d %d/%d %d/%d\n" % (a + 1, a + 1, b + 1, b + 1, c + 1, c + 1)
                           for a, b, c in faces_used))
  v, f, extras = mesh.load_mesh(obj)
  np.testing.assert_allclose(v, verts_used, atol=1e-6)
  np.testing.assert_array_equal(f, faces_used)
  np.testing.assert_allclose(extras["uv"], np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), atol=1e-6)
  assert "texture" not in extras  # no material: no texture (not trimesh's one-color placeholder)

  # With a material whose map_Kd is a PNG written by OpenCV: the image comes back in RGB order.
  image_bgr = rng.integers(0, 256, size=(8, 16, 3), dtype=np.uint8)
  cv2.imwrite(str(tmp_path / "skin.png"), image_bgr)
  (tmp_path / "m.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
  textured = tmp_path / "textured.obj"
  textured.write_text("mtllib m.mtl\nusemtl skin\n" + obj.read_text())
  v, f, extras = mesh.load_mesh(textured)
  np.testing.assert_array_equal(extras["texture"], image_bgr[:, :, ::-1])
  np.testing.assert_allclose(extras["uv"], np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), atol=1e-6)
  np.testing.assert_array_equal(f, faces_used)


def test_load_gltf(tmp_path, gltf_dir):
  # A static .glb written by trimesh: same arrays back.
  rng = np.random.default_rng(1)
  verts, faces = _random_mesh(rng)
  path = tmp_path / "static.glb"
  trimesh.Trimesh(verts, faces, process=False).export(path)
  v, f, _ = mesh.load_mesh(path)
  np.testing.assert_allclose(v, verts, atol=1e-6)
  np.testing.assert_array_equal(f, faces)
  # An animated asset: the first frame of the animated import, in the same vertex order.
  v, f, extras = mesh.load_mesh(gltf_dir / "CesiumMan.glb")
  seq = load_sequence(gltf_dir / "CesiumMan.glb")
  np.testing.assert_array_equal(v, seq.vertices[0])
  np.testing.assert_array_equal(f, seq.faces)
  assert extras["texture"].shape == (1024, 1024, 3) and extras["uv"].shape == (len(v), 2)


def test_load_errors(tmp_path):
  with pytest.raises(UserError, match="no such file") as info:
    mesh.load_mesh(tmp_path / "none.obj")
  assert str(tmp_path / "none.obj") in str(info.value)

  cloud = tmp_path / "cloud.ply"
  trimesh.PointCloud(np.random.default_rng(0).normal(size=(10, 3))).export(cloud)
  with pytest.raises(UserError, match="no faces") as info:
    mesh.load_mesh(cloud)
  assert str(cloud) in str(info.value)

  nan = tmp_path / "nan.obj"
  nan.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
  with pytest.raises(UserError, match="vertex 2 is NaN or infinite") as info:
    mesh.load_mesh(nan)
  assert str(nan) in str(info.value)

  odd = tmp_path / "mesh.xyz3"
  odd.write_text("1 2 3\n")
  with pytest.raises(UserError, match="unsupported mesh format '.xyz3'"):
    mesh.load_mesh(odd)


# ----------------------------------------------------------------------------------------------------------------
# Sampling.


def _blob(rng: np.random.Generator) -> trimesh.Trimesh:
  sphere = trimesh.creation.icosphere(subdivisions=2)
  return trimesh.Trimesh(sphere.vertices * rng.uniform(0.5, 2.0, size=3), sphere.faces, process=False)


def _distance_to_own_triangle(points_Nx3: np.ndarray, corners_Nx3x3: np.ndarray) -> np.ndarray:
  """Distance of each point to its triangle, by solving for its barycentric coordinates in the plane."""
  a, b, c = corners_Nx3x3[:, 0], corners_Nx3x3[:, 1], corners_Nx3x3[:, 2]
  e1, e2, d = b - a, c - a, points_Nx3 - a
  gram = np.stack([np.stack([np.sum(e1 * e1, -1), np.sum(e1 * e2, -1)], -1),
                   np.stack([np.sum(e2 * e1, -1), np.sum(e2 * e2, -1)], -1)], -2)
  rhs = np.stack([np.sum(d * e1, -1), np.sum(d * e2, -1)], -1)
  st = np.linalg.solve(gram, rhs[..., None])[..., 0]
  inside = np.all(st >= -1e-6, axis=1) & (st.sum(axis=1) <= 1 + 1e-6)
  in_plane = a + st[:, :1] * e1 + st[:, 1:] * e2
  return np.where(inside, np.linalg.norm(points_Nx3 - in_plane, axis=1), np.inf)


def test_samples_lie_on_their_faces():
  rng = np.random.default_rng(2)
  blob = _blob(rng)
  points, normals, face, bary = mesh.sample_surface(blob.vertices, blob.faces, 2000, seed=7)
  assert points.shape == normals.shape == bary.shape == (2000, 3) and face.shape == (2000,)
  assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0, atol=1e-6)
  corners = blob.vertices[blob.faces[face]]
  np.testing.assert_allclose(points, np.einsum("nk,nkc->nc", bary, corners), atol=1e-6)
  assert _distance_to_own_triangle(points, corners).max() < 1e-6
  np.testing.assert_allclose(normals, blob.face_normals[face], atol=1e-5)


def test_sampling_is_deterministic_by_seed():
  blob = _blob(np.random.default_rng(3))
  a = mesh.sample_surface(blob.vertices, blob.faces, 500, seed=11)
  b = mesh.sample_surface(blob.vertices, blob.faces, 500, seed=11)
  c = mesh.sample_surface(blob.vertices, blob.faces, 500, seed=12)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)
  assert not np.array_equal(a[0], c[0])


def test_sampling_is_area_weighted_and_uniform():
  # One big triangle (area 2), one small (area 0.02), one degenerate (area 0).
  verts = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [5, 5, 0], [5.2, 5, 0], [5, 5.2, 0], [9, 9, 9]], float)
  faces = np.array([[0, 1, 2], [3, 4, 5], [6, 6, 6]])
  n = 40_000
  _, _, face, bary = mesh.sample_surface(verts, faces, n, seed=0)
  p_small = 0.02 / 2.02
  small = np.count_nonzero(face == 1)
  assert abs(small - n * p_small) < 5 * np.sqrt(n * p_small * (1 - p_small))
  assert np.count_nonzero(face == 2) == 0
  # Uniform inside a triangle: the mean is the centroid, and the middle triangle of the midpoints holds 1/4.
  big = bary[face == 0]
  np.testing.assert_allclose(big.mean(axis=0), [1 / 3, 1 / 3, 1 / 3], atol=0.01)
  middle = np.all(big <= 0.5, axis=1)
  assert abs(middle.mean() - 0.25) < 0.02


def test_trajectories_follow_every_frame(gltf_dir):
  rng = np.random.default_rng(4)
  blob = _blob(rng)
  # Frames made of random affine maps: barycentric interpolation commutes with them (closed form).
  a = rng.normal(size=(5, 3, 3))
  t = rng.normal(size=(5, 3))
  frames = np.einsum("tij,vj->tvi", a, blob.vertices) + t[:, None]
  points, _, face, bary = mesh.sample_surface(frames[0], blob.faces, 300, seed=1)
  traj = mesh.interpolate_barycentric(frames, blob.faces, face, bary)
  assert traj.shape == (5, 300, 3)
  np.testing.assert_allclose(traj[0], points, atol=1e-5)
  p0 = np.linalg.solve(a[0], (points - t[0]).T).T
  np.testing.assert_allclose(traj, np.einsum("tij,nj->tni", a, p0) + t[:, None], atol=1e-4)

  # A skinned asset: every trajectory point lies on that frame's deformed surface.
  seq = load_sequence(gltf_dir / "Fox.glb", clip="Walk")
  frames = seq.vertices[::4]
  _, _, face, bary = mesh.sample_surface(frames[0], seq.faces, 200, seed=3)
  traj = mesh.interpolate_barycentric(frames, seq.faces, face, bary)
  scale = np.linalg.norm(frames[0].max(0) - frames[0].min(0))
  for k in range(len(frames)):
    corners = frames[k][seq.faces[face]]  # by hand, per point
    np.testing.assert_allclose(traj[k], np.einsum("nk,nkc->nc", bary, corners), atol=1e-5 * scale)
    assert _distance_to_own_triangle(traj[k], corners).max() < 1e-5 * scale
  # Integer values come back as float; extra channels ride along.
  _, _, face, bary = mesh.sample_surface(blob.vertices, blob.faces, 10, seed=5)
  colors = np.arange(len(blob.vertices) * 2).reshape(-1, 2)
  out = mesh.interpolate_barycentric(colors, blob.faces, face, bary)
  np.testing.assert_allclose(out, np.einsum("nk,nkc->nc", bary, colors[blob.faces[face]]), atol=1e-3)
  assert out.dtype == np.float32 and out.shape == (10, 2)
