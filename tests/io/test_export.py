"""Exports checked by independent readers: the Khronos validator, three.js, trimesh, pygltflib + closed forms."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess

import cv2
import jax
import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation
import trimesh

from blarm_jax import geometry
from blarm_jax.data.sequence import load_sequence
from blarm_jax.errors import UserError
from blarm_jax.io import export, glb, gltf
from blarm_jax.ops import skinning

REPO = pathlib.Path(__file__).resolve().parents[2]
TOOLS = REPO / "tests" / "tools"
NODE = shutil.which("node")


def _need_node(package: str) -> None:
  if NODE is None:
    pytest.skip("node is not installed")
  if not (REPO / "node_modules" / package).is_dir():
    pytest.skip(f"npm package {package} is not installed (make setup)")


def _validate(*paths) -> list[dict]:
  _need_node("gltf-validator")
  out = subprocess.run([NODE, str(TOOLS / "gltf_validate.mjs"), *map(str, paths)], check=True,
                       capture_output=True, text=True, cwd=REPO, timeout=120)
  return json.loads(out.stdout)


def _three_vertices(path, times, tmp_path) -> np.ndarray:
  """World-space vertices of the (single) mesh of `path` at `times`, as three.js computes them."""
  _need_node("three")
  out = tmp_path / "three.json"
  subprocess.run([NODE, str(TOOLS / "threejs_skinned.mjs"), str(path), json.dumps([float(t) for t in times]),
                  str(out)], check=True, capture_output=True, text=True, cwd=REPO, timeout=120)
  meshes = json.loads(out.read_text())["meshes"]
  assert len(meshes) == 1
  return np.asarray(meshes[0]["frames"], np.float64).reshape(len(times), -1, 3)


# ----------------------------------------------------------------------------------------------- fixtures


def _mesh():
  sphere = trimesh.creation.icosphere(subdivisions=2)  # 162 vertices
  verts = np.asarray(sphere.vertices) * np.array([1.0, 0.6, 1.4]) + np.array([0.3, -0.2, 0.5])
  return verts.astype(np.float32), np.asarray(sphere.faces, np.int32)


def _random_rotations(rng, shape) -> np.ndarray:
  return Rotation.random(int(np.prod(shape)), random_state=rng.integers(1 << 31)).as_matrix().reshape(shape + (3, 3))


def _rig(rng, num_t=5, num_k=6):
  rot = _random_rotations(rng, (num_t, num_k))
  trans = rng.normal(size=(num_t, num_k, 3)) * 0.4
  return rot, trans


def _dense_weights(rng, num_v, num_k, sharp=2.0):
  logits = rng.normal(size=(num_v, num_k)) * sharp
  w = np.exp(logits)
  return w / w.sum(axis=1, keepdims=True)


def _sparse_weights(rng, num_v, num_k, nonzero):
  w = np.zeros((num_v, num_k))
  for v in range(num_v):
    idx = rng.choice(num_k, size=nonzero, replace=False)
    w[v, idx] = rng.random(nonzero) + 0.05
  return w / w.sum(axis=1, keepdims=True)


def _reference_blend(rot_TxKx3x3, trans_TxKx3, w_VxK, verts_Vx3) -> np.ndarray:
  """Brute-force LBS: every vertex, every bone, float64."""
  per_bone_TxVxKx3 = np.einsum("tkij,vj->tvki", rot_TxKx3x3, verts_Vx3.astype(np.float64)) + trans_TxKx3[:, None]
  return np.einsum("vk,tvki->tvi", w_VxK, per_bone_TxVxKx3)


def _diag(points_NxX3) -> float:
  flat = points_NxX3.reshape(-1, 3)
  return float(np.linalg.norm(flat.max(0) - flat.min(0)))


# ----------------------------------------------------------------------------------------------- a spec reader


def _accessor(gltf: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
  acc = gltf.accessors[index]
  view = gltf.bufferViews[acc.bufferView]
  dtype = {5126: "<f4", 5121: "u1", 5123: "<u2", 5125: "<u4"}[acc.componentType]
  width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
  start = (view.byteOffset or 0) + (acc.byteOffset or 0)
  arr = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start).reshape(acc.count, width)
  return arr[:, 0] if width == 1 else arr


def _spec_skinning(path, key_index: int) -> np.ndarray:
  """Vertices of a skinned GLB at animation key `key_index`, computed from the file by the glTF spec's formula
  (node hierarchy TRS, v' = sum_j w_j jointWorld_j IBM_j v over every JOINTS_n/WEIGHTS_n set)."""
  gltf = pygltflib.GLTF2().load(str(path))
  blob = gltf.binary_blob()
  trs = {i: (np.array(n.translation or [0, 0, 0], float), np.array(n.rotation or [0, 0, 0, 1], float))
         for i, n in enumerate(gltf.nodes)}
  anim = gltf.animations[0]
  for ch in anim.channels:
    values = _accessor(gltf, blob, anim.samplers[ch.sampler].output)
    t, q = trs[ch.target.node]
    if ch.target.path == "translation":
      trs[ch.target.node] = (values[key_index].astype(float), q)
    else:
      trs[ch.target.node] = (t, values[key_index].astype(float))
  parent = {c: i for i, n in enumerate(gltf.nodes) for c in n.children}

  def world(i):
    t, q = trs[i]
    local = np.eye(4)
    local[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    local[:3, 3] = t
    return world(parent[i]) @ local if i in parent else local

  skin = gltf.skins[0]
  ibm = _accessor(gltf, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
  joint_mats = np.stack([world(j) @ ibm[n] for n, j in enumerate(skin.joints)])
  attrs = gltf.meshes[0].primitives[0].attributes
  pos = _accessor(gltf, blob, attrs.POSITION).astype(float)
  out = np.zeros_like(pos)
  s = 0
  while getattr(attrs, f"JOINTS_{s}", None) is not None:
    joints = _accessor(gltf, blob, getattr(attrs, f"JOINTS_{s}")).astype(int)
    weights = _accessor(gltf, blob, getattr(attrs, f"WEIGHTS_{s}")).astype(float)
    for c in range(4):
      m = joint_mats[joints[:, c]]
      out += weights[:, c, None] * (np.einsum("vij,vj->vi", m[:, :3, :3], pos) + m[:, :3, 3])
    s += 1
  return out


# ----------------------------------------------------------------------------------------------- small math


def test_quaternion_conversion_matches_scipy_including_half_turns():
  rng = np.random.default_rng(0)
  rots = np.concatenate([
      _random_rotations(rng, (64,)),
      Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix(),             # half turns about the axes
      Rotation.from_rotvec(np.array([[np.pi - 1e-7, 0, 0], [0, 0, 1e-9]])).as_matrix(),
  ])
  q = geometry.rotation_to_quaternion(rots)
  ref = Rotation.from_matrix(rots).as_quat()  # (x, y, z, w)
  sign = np.sign(np.sum(q * ref, axis=-1, keepdims=True))
  np.testing.assert_allclose(q, sign * ref, atol=1e-12)
  np.testing.assert_allclose(geometry.quaternion_to_rotation(q), rots, atol=1e-12)


def test_top_k_weights_brute_force():
  rng = np.random.default_rng(1)
  w = _dense_weights(rng, 20, 9)
  vals, idx = glb.top_k_weights(w, 4)
  for v in range(20):
    best = sorted(range(9), key=lambda k: -w[v, k])[:4]
    assert list(idx[v]) == best
    np.testing.assert_allclose(vals[v], w[v, best] / w[v, best].sum(), rtol=1e-12)
  vals3, idx3 = glb.top_k_weights(w[:, :3], 8)
  assert vals3.shape == (20, 8) and np.all(vals3[:, 3:] == 0)
  np.testing.assert_allclose(vals3[:, :3].sum(1), 1.0)


# ----------------------------------------------------------------------------------------------- skinned GLB


@pytest.fixture(scope="module")
def skinned_files(tmp_path_factory):
  """Several skinned variants written once; the validator checks all of them in one run."""
  rng = np.random.default_rng(2)
  folder = tmp_path_factory.mktemp("skinned")
  verts, faces = _mesh()
  num_v = verts.shape[0]
  rot, trans = _rig(rng)
  root_rot, root_trans = _random_rotations(rng, (5,)), rng.normal(size=(5, 3))
  cases = {
      "dense4": dict(weights=_dense_weights(rng, num_v, 6)),
      "sparse4": dict(weights=_sparse_weights(rng, num_v, 6, 4)),
      "sparse4_root": dict(weights=_sparse_weights(rng, num_v, 6, 3), root_rot_Tx3x3=root_rot,
                           root_trans_Tx3=root_trans),
      "dense8": dict(weights=_dense_weights(rng, num_v, 6), max_influences=8),
      "all8_root": dict(weights=_dense_weights(rng, num_v, 6), max_influences=8, root_rot_Tx3x3=root_rot,
                           root_trans_Tx3=root_trans),
      "colors": dict(weights=_dense_weights(rng, num_v, 6),
                     vertex_colors=rng.integers(0, 256, (num_v, 3)).astype(np.uint8)),
      "texture": dict(weights=_sparse_weights(rng, num_v, 6, 2), uv=rng.random((num_v, 2)).astype(np.float32),
                      texture=rng.integers(0, 256, (16, 24, 3)).astype(np.uint8)),
  }
  out = {}
  for name, kw in cases.items():
    weights = kw.pop("weights")
    path = folder / f"{name}.glb"
    report = export.write_skinned_glb(path, verts, faces, weights, rot, trans, 10.0, **kw)
    out[name] = dict(path=path, report=report, weights=weights, **kw)
  return dict(files=out, verts=verts, faces=faces, rot=rot, trans=trans)


def test_skinned_glbs_pass_the_khronos_validator(skinned_files):
  reports = _validate(*(f["path"] for f in skinned_files["files"].values()))
  for r in reports:
    assert r["numErrors"] == 0, (r["file"], r["issues"][:5])
    assert r["numWarnings"] == 0, (r["file"], r["issues"][:5])


@pytest.mark.parametrize("case", ["dense4", "sparse4", "sparse4_root", "colors"])
def test_skinned_glb_in_threejs_matches_exact_blend_within_reported_error(skinned_files, case, tmp_path):
  f = skinned_files["files"][case]
  rot, trans, verts = skinned_files["rot"], skinned_files["trans"], skinned_files["verts"]
  exact = _reference_blend(rot, trans, f["weights"], verts)
  got = _three_vertices(f["path"], np.arange(5) / 10.0, tmp_path)
  diag = _diag(exact)
  err = np.linalg.norm(got - exact, axis=-1).max()
  report = f["report"]
  assert report.bbox_diagonal == pytest.approx(diag, rel=1e-9)
  assert err <= report.topk_max_error + 1e-5 * diag
  # The report is the truth, not just a bound: three.js sees the same top-k error.
  assert abs(err - report.topk_max_error) <= 1e-5 * diag
  if case.startswith("sparse"):
    assert err <= 2e-6 * diag
    assert report.topk_max_error <= 2e-6 * diag
  else:
    assert report.topk_max_error > 1e-3 * diag  # dense weights lose their smallest influences


@pytest.mark.parametrize("case", ["dense8", "all8_root"])
def test_eight_influences_match_by_the_spec_formula(skinned_files, case):
  """three.js reads only four influences, so the second set is checked by the spec's formula on the file."""
  f = skinned_files["files"][case]
  rot, trans, verts = skinned_files["rot"], skinned_files["trans"], skinned_files["verts"]
  exact = _reference_blend(rot, trans, f["weights"], verts)
  diag = _diag(exact)
  for t in range(5):
    got = _spec_skinning(f["path"], t)
    assert np.linalg.norm(got - exact[t], axis=-1).max() <= 2e-6 * diag
  assert f["report"].topk_max_error <= 2e-6 * diag  # 6 components fit in 8 influences: no loss


def test_rig_structure_bones_at_centroids_and_rest_pose_is_identity(tmp_path):
  rng = np.random.default_rng(3)
  verts, faces = _mesh()
  labels = (verts[:, 0] > np.median(verts[:, 0])).astype(int) + 2 * (verts[:, 2] > np.median(verts[:, 2]))
  weights = np.eye(4)[labels]
  rot, trans = _rig(rng, num_t=3, num_k=4)
  path = tmp_path / "rig.glb"
  export.write_skinned_glb(path, verts, faces, weights, rot, trans, 24.0, root_rot_Tx3x3=_random_rotations(rng, (3,)),
                           root_trans_Tx3=rng.normal(size=(3, 3)), name="thing")
  gltf = pygltflib.GLTF2().load(str(path))
  blob = gltf.binary_blob()
  names = [n.name for n in gltf.nodes]
  skin = gltf.skins[0]
  assert [names[j] for j in skin.joints] == ["root", "component_01", "component_02", "component_03", "component_04"]
  root = skin.joints[0]
  assert sorted(gltf.nodes[root].children) == sorted(skin.joints[1:])
  armature = [i for i, n in enumerate(gltf.nodes) if root in n.children]
  assert armature == [skin.skeleton] and names[skin.skeleton] == "thing"
  mesh_node = [n for n in gltf.nodes if n.mesh is not None][0]
  assert mesh_node.translation is None and mesh_node.rotation is None and mesh_node.matrix is None
  # Rest pose: joint world (from the nodes' rest TRS) times its IBM is the identity; bones sit at part centroids.
  ibm = _accessor(gltf, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
  root_t = np.array(gltf.nodes[root].translation)
  np.testing.assert_allclose(ibm[0][:3, 3], -root_t, atol=1e-6)
  for k, j in enumerate(skin.joints[1:]):
    world_t = root_t + np.array(gltf.nodes[j].translation)
    np.testing.assert_allclose(world_t, verts[labels == k].mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(ibm[k + 1][:3, :3], np.eye(3), atol=0)
    np.testing.assert_allclose(ibm[k + 1][:3, 3], -world_t, atol=1e-5)
  anim = gltf.animations[0]
  times = _accessor(gltf, blob, anim.samplers[0].input)
  np.testing.assert_allclose(times, np.arange(3) / 24.0, rtol=1e-6)
  assert {s.interpolation for s in anim.samplers} == {"LINEAR"}
  assert len(anim.channels) == 2 * 5


def test_rotation_keys_are_unit_and_sign_continuous(tmp_path):
  """A bone spinning past a half turn: canonical (w >= 0) quaternions would jump sign there; keys must not."""
  verts, faces = _mesh()
  angles = np.linspace(0, 1.9 * np.pi, 12)
  rot = Rotation.from_rotvec(angles[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()[:, None]
  trans = np.zeros((12, 1, 3))
  path = tmp_path / "spin.glb"
  export.write_skinned_glb(path, verts, faces, np.ones((verts.shape[0], 1)), rot, trans, 12.0)
  gltf = pygltflib.GLTF2().load(str(path))
  blob = gltf.binary_blob()
  anim = gltf.animations[0]
  (ch,) = [c for c in anim.channels if c.target.path == "rotation"]
  q = _accessor(gltf, blob, anim.samplers[ch.sampler].output).astype(np.float64)
  np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
  assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)
  np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), rot[:, 0], atol=1e-6)


def test_texture_and_uv_are_kept(skinned_files):
  f = skinned_files["files"]["texture"]
  gltf = pygltflib.GLTF2().load(str(f["path"]))
  blob = gltf.binary_blob()
  image = gltf.images[0]
  assert image.mimeType == "image/png"
  view = gltf.bufferViews[image.bufferView]
  png = np.frombuffer(blob, np.uint8, count=view.byteLength, offset=view.byteOffset)
  decoded = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
  np.testing.assert_array_equal(decoded, f["texture"])
  prim = gltf.meshes[0].primitives[0]
  np.testing.assert_array_equal(_accessor(gltf, blob, prim.attributes.TEXCOORD_0), f["uv"])
  assert gltf.materials[prim.material].pbrMetallicRoughness.baseColorTexture.index == 0


def test_vertex_colors_and_normals(skinned_files):
  f = skinned_files["files"]["colors"]
  gltf = pygltflib.GLTF2().load(str(f["path"]))
  blob = gltf.binary_blob()
  attrs = gltf.meshes[0].primitives[0].attributes
  colors = _accessor(gltf, blob, attrs.COLOR_0)
  np.testing.assert_array_equal(colors[:, :3], f["vertex_colors"])
  assert np.all(colors[:, 3] == 255) and gltf.accessors[attrs.COLOR_0].normalized
  # Normals: area-weighted, vertex by vertex over the faces that touch it.
  normals = _accessor(gltf, blob, attrs.NORMAL)
  verts, faces = skinned_files["verts"].astype(np.float64), skinned_files["faces"]
  for v in range(0, verts.shape[0], 7):
    total = np.zeros(3)
    for a, b, c in faces[np.any(faces == v, axis=1)]:
      total += np.cross(verts[b] - verts[a], verts[c] - verts[a])
    np.testing.assert_allclose(normals[v], total / np.linalg.norm(total), atol=1e-6)


def test_skinned_bad_inputs_raise_user_errors_and_keep_old_file(tmp_path):
  rng = np.random.default_rng(4)
  verts, faces = _mesh()
  rot, trans = _rig(rng, 2, 3)
  w = _dense_weights(rng, verts.shape[0], 3)
  path = tmp_path / "old.glb"
  path.write_bytes(b"previous")
  bad = [
      dict(weights_VxK=w[:, :2]),
      dict(weights_VxK=-w),
      dict(weights_VxK=np.zeros_like(w)),
      dict(world_trans_TxKx3=trans[:1]),
      dict(world_rot_TxKx3x3=np.full_like(rot, np.nan)),
      dict(max_influences=5),
      dict(fps=0.0),
      dict(faces_Fx3=faces + verts.shape[0]),
      dict(texture=np.zeros((4, 4, 3), np.uint8)),
  ]
  base = dict(rest_verts_Vx3=verts, faces_Fx3=faces, weights_VxK=w, world_rot_TxKx3x3=rot,
              world_trans_TxKx3=trans, fps=10.0)
  for change in bad:
    with pytest.raises(UserError) as info:
      export.write_skinned_glb(path, **{**base, **change})
    assert str(path) in str(info.value)
  assert path.read_bytes() == b"previous"
  assert sorted(os.listdir(tmp_path)) == ["old.glb"]


# ----------------------------------------------------------------------------------------------- morph GLB


def test_morph_glb_validates_and_three_reproduces_the_frames(tmp_path):
  rng = np.random.default_rng(5)
  verts, faces = _mesh()
  rot, trans = _rig(rng, num_t=6, num_k=4)
  frames = _reference_blend(rot, trans, _dense_weights(rng, verts.shape[0], 4), verts).astype(np.float32)
  path = tmp_path / "morph.glb"
  num_v = verts.shape[0]
  export.write_morph_glb(path, frames, faces, 8.0, uv=rng.random((num_v, 2)).astype(np.float32),
                         texture=rng.integers(0, 256, (8, 8, 3)).astype(np.uint8))
  static = tmp_path / "static.glb"
  export.write_morph_glb(static, frames[:1], faces, 8.0, vertex_colors=rng.integers(0, 256, (num_v, 4)).astype(np.uint8))
  for r in _validate(path, static):
    assert r["numErrors"] == 0 and r["numWarnings"] == 0, r["issues"][:5]
  diag = _diag(frames)
  times = np.arange(6) / 8.0
  got = _three_vertices(path, times, tmp_path)
  assert np.abs(got - frames).max() <= 1e-6 * diag
  # LINEAR weights between one-hot keys: halfway between frames t and t+1 is their average.
  mid = _three_vertices(path, (np.arange(5) + 0.5) / 8.0, tmp_path)
  assert np.abs(mid - (frames[:-1] + frames[1:]) / 2).max() <= 1e-5 * diag
  gltf = pygltflib.GLTF2().load(str(path))
  assert len(gltf.meshes[0].primitives[0].targets) == 5
  assert gltf.meshes[0].extras["targetNames"][0] == "frame_01"


# ----------------------------------------------------------------------------------------------- per-frame meshes


def test_frame_meshes_reload_in_trimesh_with_same_vertices(tmp_path):
  rng = np.random.default_rng(6)
  verts, faces = _mesh()
  frames = (verts[None] + rng.normal(size=(3, verts.shape[0], 3)) * 0.05).astype(np.float32)
  colors = rng.integers(0, 256, (verts.shape[0], 3)).astype(np.uint8)
  folder = tmp_path / "out"
  folder.mkdir()
  (folder / "mesh_07.glb").write_bytes(b"stale")
  (folder / "notes.txt").write_text("keep me")
  paths = export.write_frame_meshes(folder, frames, faces, vertex_colors=colors)
  assert [os.path.basename(p) for p in paths] == ["mesh_00.glb", "mesh_01.glb", "mesh_02.glb"]
  assert sorted(os.listdir(folder)) == ["mesh_00.glb", "mesh_01.glb", "mesh_02.glb", "notes.txt"]
  for t, p in enumerate(paths):
    loaded = trimesh.load(p, force="mesh", process=False)
    np.testing.assert_array_equal(np.asarray(loaded.vertices, np.float32), frames[t])
    np.testing.assert_array_equal(loaded.faces, faces)
    # As a scene, trimesh keeps COLOR_0 as a vertex attribute beside the material.
    (geometry,) = trimesh.load(p, process=False).geometry.values()
    np.testing.assert_array_equal(geometry.visual.vertex_attributes["color"][:, :3], colors)
  for r in _validate(*paths[:1]):
    assert r["numErrors"] == 0 and r["numWarnings"] == 0, r["issues"][:5]


def test_frame_mesh_names_grow_past_100_frames():
  assert export.frame_mesh_name(0, 100) == "mesh_00.glb"
  assert export.frame_mesh_name(99, 100) == "mesh_99.glb"
  assert export.frame_mesh_name(7, 101) == "mesh_007.glb"
  assert export.frame_mesh_name(100, 101) == "mesh_100.glb"


# ----------------------------------------------------------------------------------------------- npz


def test_animation_npz_round_trip(tmp_path):
  rng = np.random.default_rng(7)
  arrays = dict(rotations=rng.normal(size=(2, 3, 3, 3)), translations=rng.normal(size=(2, 3, 3)),
                weights=rng.random((5, 2)), vertices=rng.normal(size=(2, 5, 3)), faces=np.array([[0, 1, 2]]))
  path = tmp_path / "anim.npz"
  export.write_animation_npz(path, **arrays, fps=12.0, bbox_center=np.zeros(3))
  with np.load(path, allow_pickle=False) as z:
    for k, v in arrays.items():
      np.testing.assert_array_equal(z[k], v)
    assert float(z["fps"]) == 12.0 and z["bbox_center"].shape == (3,)
  with pytest.raises(UserError):
    export.write_animation_npz(tmp_path / "bad.npz", **arrays, fps=12.0, info={"a": 1})
  with pytest.raises(UserError):
    export.write_animation_npz(tmp_path / "bad.npz", **arrays, fps=12.0, ragged=[[1, 2], [3]])
  assert not (tmp_path / "bad.npz").exists()


# ----------------------------------------------------------------------------------------------- refit


@pytest.mark.parametrize("kind", ["sparse", "dense"])
def test_refit_recovers_known_bone_transforms(kind):
  rng = np.random.default_rng(8)
  verts, _ = _mesh()
  num_k = 5
  w = _sparse_weights(rng, verts.shape[0], num_k, 2) if kind == "sparse" else _dense_weights(rng, verts.shape[0], num_k)
  rot, trans = _rig(rng, num_t=4, num_k=num_k)
  rot[0, 0] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()  # a half turn
  target = _reference_blend(rot, trans, w, verts)
  got_rot, got_trans = geometry.refit_bone_transforms(verts, w, target)
  np.testing.assert_allclose(got_rot, rot, atol=1e-6)
  np.testing.assert_allclose(got_trans, trans, atol=1e-6)


def test_refit_is_rigid_and_at_least_as_good_as_the_truth_under_noise():
  rng = np.random.default_rng(9)
  verts, _ = _mesh()
  w = _sparse_weights(rng, verts.shape[0], 4, 2)
  w = np.concatenate([w, np.zeros((verts.shape[0], 1))], axis=1)  # bone 4 drives nothing
  rot, trans = _rig(rng, num_t=3, num_k=5)
  target = _reference_blend(rot, trans, w, verts) + rng.normal(size=(3, verts.shape[0], 3)) * 0.02
  got_rot, got_trans = geometry.refit_bone_transforms(verts, w, target)
  np.testing.assert_allclose(np.einsum("tkji,tkjl->tkil", got_rot, got_rot), np.broadcast_to(np.eye(3), got_rot.shape),
                             atol=1e-9)
  np.testing.assert_allclose(np.linalg.det(got_rot), 1.0, atol=1e-9)
  fit = np.sum((_reference_blend(got_rot, got_trans, w, verts) - target) ** 2, axis=(1, 2))
  truth = np.sum((_reference_blend(rot, trans, w, verts) - target) ** 2, axis=(1, 2))
  assert np.all(fit <= truth * (1 + 1e-9))
  np.testing.assert_allclose(got_rot[:, :4], rot[:, :4], atol=0.05)
  # The unused bone stays at the identity instead of taking an arbitrary value.
  np.testing.assert_allclose(got_rot[:, 4], np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-6)
  np.testing.assert_allclose(got_trans[:, 4], 0.0, atol=1e-6)


def test_refit_is_a_local_minimum_for_blended_weights():
  """Heavy noise on dense weights: no small rigid perturbation of any bone lowers the residual."""
  rng = np.random.default_rng(10)
  verts, _ = _mesh()
  w = _dense_weights(rng, verts.shape[0], 4, sharp=1.0)
  rot, trans = _rig(rng, num_t=1, num_k=4)
  target = _reference_blend(rot, trans, w, verts) + rng.normal(size=(1, verts.shape[0], 3)) * 0.3
  got_rot, got_trans = geometry.refit_bone_transforms(verts, w, target)

  def cost(r, t):
    return float(np.sum((_reference_blend(r, t, w, verts) - target) ** 2))

  best = cost(got_rot, got_trans)
  assert best <= cost(rot, trans)
  for _ in range(40):
    k = rng.integers(4)
    step = rng.normal(size=6) * 1e-3
    r, t = got_rot.copy(), got_trans.copy()
    r[0, k] = Rotation.from_rotvec(step[:3]).as_matrix() @ r[0, k]
    t[0, k] += step[3:]
    assert cost(r, t) >= best - 1e-9 * best


def test_paper_model_through_ops_exports_with_a_root_bone(tmp_path):
  """The paper's root-relative blend (blarm_jax.ops) and the exported rig agree in three.js."""
  rng = np.random.default_rng(11)
  verts, faces = _mesh()
  num_t, num_j = 4, 5
  rotations = _random_rotations(rng, (num_t, num_j))
  translations = rng.normal(size=(num_t, num_j, 3)) * 0.3
  weights = _sparse_weights(rng, verts.shape[0], num_j - 1, 3)
  with jax.enable_x64(True):
    paper = np.asarray(skinning.blend_root_relative(rotations, translations, weights, verts.astype(np.float64)))
    world_rot, world_trans = map(np.asarray, skinning.component_world_transforms(rotations, translations))
  path = tmp_path / "paper.glb"
  report = export.write_skinned_glb(path, verts, faces, weights, world_rot, world_trans, 16.0,
                                    root_rot_Tx3x3=rotations[:, 0], root_trans_Tx3=translations[:, 0])
  got = _three_vertices(path, np.arange(num_t) / 16.0, tmp_path)
  diag = _diag(paper)
  assert np.linalg.norm(got - paper, axis=-1).max() <= 2e-6 * diag
  assert report.topk_max_error <= 2e-6 * diag


# ----------------------------------------------------------------------------------------------- real assets


def test_real_textured_asset_round_trips_through_morph_glb(gltf_dir, tmp_path):
  """CesiumMan (skinned, textured), baked by io.gltf, re-exported as morph targets: three.js gives its frames."""
  seq = load_sequence(gltf_dir / "CesiumMan.glb", fps=10.0, end=0.6)
  assert seq.texture is not None and seq.uv is not None
  path = tmp_path / "cesium_morph.glb"
  export.write_morph_glb(path, seq.vertices, seq.faces, seq.fps, uv=seq.uv, texture=seq.texture)
  (report,) = _validate(path)
  assert report["numErrors"] == 0, report["issues"][:5]
  got = _three_vertices(path, np.arange(seq.num_frames) / seq.fps, tmp_path)
  assert np.abs(got - seq.vertices).max() <= 1e-6 * _diag(seq.vertices)
  again = load_sequence(path)
  np.testing.assert_array_equal(again.texture, seq.texture)
  np.testing.assert_allclose(again.uv, seq.uv, atol=0)


def test_skinned_glb_reads_back_through_io_gltf_with_eight_influences(skinned_files):
  """The project's own glTF importer (which reads every JOINTS_n/WEIGHTS_n set) sees the exact blend."""
  f = skinned_files["files"]["all8_root"]
  exact = _reference_blend(skinned_files["rot"], skinned_files["trans"], f["weights"], skinned_files["verts"])
  seq = load_sequence(f["path"], fps=10.0)
  assert seq.num_frames == 5
  assert np.linalg.norm(seq.vertices - exact, axis=-1).max() <= 2e-6 * _diag(exact)
