"""The hierarchical skinned GLB read by independent readers: the Khronos validator, three.js, pygltflib + the spec."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation

from blarm_jax import infer
from blarm_jax import rig as rig_lib
from blarm_jax.data import synthetic
from blarm_jax.io import rig_export
from test_export import _spec_skinning, _three_vertices, _validate

MOVING = synthetic.SyntheticConfig(static_joint_prob=0.0, root_static_prob=0.0, static_sequence_prob=0.0)
NUM_T = 10
FPS = 20.0


def _reference_blend(rot_TxKx3x3, trans_TxKx3, w_VxK, verts_Vx3) -> np.ndarray:
  per_bone_TxVxKx3 = np.einsum("tkij,vj->tvki", rot_TxKx3x3, verts_Vx3.astype(np.float64)) + trans_TxKx3[:, None]
  return np.einsum("vk,tvki->tvi", w_VxK, per_bone_TxVxKx3)


def _object(seed: int):
  """A procedural object with its true weights and part motions from frame 0 (the rest pose)."""
  seq, truth = synthetic.generate_with_rig(seed, num_frames=NUM_T, fps=FPS, config=MOVING)
  world = truth.transforms @ np.linalg.inv(truth.transforms[0])[None]
  return seq, truth, world


@pytest.fixture(scope="module")
def written(tmp_path_factory):
  seq, truth, world = _object(2)  # revolute and prismatic joints, depth 4
  path = tmp_path_factory.mktemp("rig") / "tree.glb"
  # Every moving part its own bone (some of this object's joints move less than the default part tolerance, 1% of
  # the diagonal, and would be leaves of a neighbouring part: tests/test_rig.py tests that grouping).
  report, rig = rig_export.write_rig_glb(path, seq.vertices[0], seq.faces, truth.weights, world[..., :3, :3],
                                         world[..., :3, 3], FPS, vertex_colors=seq.vertex_colors,
                                         config=rig_lib.RigConfig(part_tolerance=0.0))
  exact = _reference_blend(world[..., :3, :3], world[..., :3, 3], truth.weights, seq.vertices[0])
  return dict(path=path, report=report, rig=rig, seq=seq, truth=truth, exact=exact)


def _nodes(path):
  gltf = pygltflib.GLTF2().load(str(path))
  parent = {c: i for i, n in enumerate(gltf.nodes) for c in n.children}
  return gltf, parent


def _rest_world(gltf, parent, index) -> np.ndarray:
  node = gltf.nodes[index]
  local = np.eye(4)
  local[:3, :3] = Rotation.from_quat(node.rotation or [0, 0, 0, 1]).as_matrix()
  local[:3, 3] = node.translation or [0, 0, 0]
  return _rest_world(gltf, parent, parent[index]) @ local if index in parent else local


def test_tree_glb_passes_the_khronos_validator(written):
  (report,) = _validate(written["path"])
  assert report["numErrors"] == 0, report


def test_three_js_reproduces_the_blend_within_the_reported_error(written):
  got = _three_vertices(written["path"], np.arange(NUM_T) / FPS, written["path"].parent)
  exact, report = written["exact"], written["report"]
  diag = np.linalg.norm(exact.reshape(-1, 3).max(0) - exact.reshape(-1, 3).min(0))
  err = np.linalg.norm(got - exact, axis=-1).max()
  assert err <= report.topk_max_error + 1e-5 * diag
  assert report.topk_max_error < 0.005 * diag  # and that error is small: a few thousandths of the diagonal
  # The spec's formula on the file (node hierarchy, inverse bind matrices) agrees at a key in the middle.
  np.testing.assert_allclose(_spec_skinning(written["path"], NUM_T // 2), got[NUM_T // 2], atol=1e-5 * diag)


def test_hierarchy_is_the_true_skeleton_with_heads_in_the_box(written):
  gltf, parent = _nodes(written["path"])
  truth, rest = written["truth"], written["seq"].vertices[0]
  joints = gltf.skins[0].joints
  assert len(joints) == len(truth.parents)  # every part moves: one bone each
  part_of = {j: gltf.nodes[j].extras["components"][0] - 1 for j in joints}  # flat-rig numbering, 1-based
  assert sorted(part_of.values()) == list(range(len(truth.parents)))
  armature = gltf.scenes[0].nodes[0]
  for j in joints:
    if truth.parents[part_of[j]] < 0:
      assert parent[j] == armature and gltf.nodes[j].name == "root"
    else:
      assert part_of[parent[j]] == truth.parents[part_of[j]]
  # Every head (the rest frame's origin, from the node chain) inside the mesh's bounding box, and the inverse bind
  # matrices invert those rest frames.
  ibm = np.frombuffer(gltf.binary_blob(), "<f4", 16 * len(joints),
                      gltf.bufferViews[gltf.accessors[gltf.skins[0].inverseBindMatrices].bufferView].byteOffset
                      ).reshape(-1, 4, 4).transpose(0, 2, 1)
  lo, hi = rest.min(0), rest.max(0)
  for n, j in enumerate(joints):
    world = _rest_world(gltf, parent, j)
    assert np.all(world[:3, 3] >= lo - 1e-6) and np.all(world[:3, 3] <= hi + 1e-6)
    np.testing.assert_allclose(world @ ibm[n], np.eye(4), atol=1e-5)
    # +Y of the rest frame points at the tail.
    tail = np.asarray(gltf.nodes[j].extras["tail"])
    direction = (tail - world[:3, 3]) / np.linalg.norm(tail - world[:3, 3])
    np.testing.assert_allclose(world[:3, 1], direction, atol=1e-5)


def test_every_bone_weights_a_vertex_and_only_slides_have_translation_keys(written):
  gltf, _ = _nodes(written["path"])
  blob = gltf.binary_blob()
  attrs = gltf.meshes[0].primitives[0].attributes
  acc_j, acc_w = gltf.accessors[attrs.JOINTS_0], gltf.accessors[attrs.WEIGHTS_0]
  joints_Vx4 = np.frombuffer(blob, "u1", acc_j.count * 4, gltf.bufferViews[acc_j.bufferView].byteOffset).reshape(-1, 4)
  weights_Vx4 = np.frombuffer(blob, "<f4", acc_w.count * 4, gltf.bufferViews[acc_w.bufferView].byteOffset
                              ).reshape(-1, 4)
  used = set(joints_Vx4[weights_Vx4 > 0].tolist())
  num_joints = len(gltf.skins[0].joints)
  assert used == set(range(num_joints))
  truth = written["truth"]
  translated = {ch.target.node for ch in gltf.animations[0].channels if ch.target.path == "translation"}
  rotated = {ch.target.node for ch in gltf.animations[0].channels if ch.target.path == "rotation"}
  assert rotated == set(gltf.skins[0].joints)
  for j in gltf.skins[0].joints:
    kind = truth.joint_types[gltf.nodes[j].extras["components"][0] - 1]
    assert (j in translated) == (kind in ("root", "prismatic")), (gltf.nodes[j].name, kind)


def test_a_rigid_object_gives_one_bone(tmp_path):
  seq, _, _ = _object(0)
  rest = seq.vertices[0]
  rng = np.random.default_rng(0)
  rot = Rotation.random(NUM_T, random_state=1).as_matrix()
  trans = rng.normal(size=(NUM_T, 3))
  weights = rng.dirichlet(np.ones(6), size=len(rest))
  path = tmp_path / "rigid.glb"
  report, rig = rig_export.write_rig_glb(path, rest, seq.faces, weights, np.repeat(rot[:, None], 6, 1),
                                         np.repeat(trans[:, None], 6, 1), FPS)
  gltf, _ = _nodes(path)
  assert len(gltf.skins[0].joints) == 1 and gltf.nodes[gltf.skins[0].joints[0]].name == "root"
  got = _three_vertices(path, np.arange(NUM_T) / FPS, tmp_path)
  expected = np.einsum("tij,vj->tvi", rot, rest.astype(np.float64)) + trans[:, None]
  assert np.abs(got - expected).max() < 1e-4 * np.abs(expected).max()
  (validated,) = _validate(path)
  assert validated["numErrors"] == 0


def test_infer_has_a_rig_flag_defaulting_to_the_tree():
  base = ["--mesh", "m.glb", "--video", "v.mp4", "--out", "o"]
  assert infer.build_parser().parse_args(base).rig == "tree"
  assert infer.build_parser().parse_args(base + ["--rig", "flat"]).rig == "flat"
  with pytest.raises(SystemExit):
    infer.build_parser().parse_args(base + ["--rig", "star"])
