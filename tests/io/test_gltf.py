"""Animated glTF import, checked against three.js (an independent evaluator), closed forms and hand-made files."""

from __future__ import annotations

import base64
import json
import pathlib
import re
import shutil
import struct
import subprocess
import time
import warnings

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from blarm_jax.data.sequence import Sequence, load_sequence
from blarm_jax.errors import UserError
from blarm_jax.io import gltf

REPO = pathlib.Path(__file__).resolve().parents[2]
BAKE_SCRIPT = REPO / "tests" / "tools" / "threejs_bake.mjs"

# The assets the project ships for these tests, folders with .gltf + external files included.
EXPECTED_ASSETS = [
    "AnimatedMorphCube.glb", "AnimatedMorphSphere/AnimatedMorphSphere.gltf", "AnimatedTriangle.gltf",
    "BoxAnimated.glb", "CesiumMan.glb", "Fox.glb", "MorphPrimitivesTest/MorphPrimitivesTest.gltf",
    "MorphStressTest.gltf", "RiggedFigure.glb", "RiggedSimple.glb", "SimpleMorph/SimpleMorph.gltf",
    "SimpleSkin.gltf", "greenman.glb",
]


def _assets(gltf_dir: pathlib.Path) -> list[pathlib.Path]:
  return sorted(p for p in gltf_dir.rglob("*") if p.suffix in (".glb", ".gltf"))


def _json_of(path: pathlib.Path) -> dict:
  """The JSON chunk of a .glb or the whole .gltf, read with struct (independent of the reader under test)."""
  data = path.read_bytes()
  if data[:4] == b"glTF":
    (length,) = struct.unpack("<I", data[12:16])
    return json.loads(data[20:20 + length])
  return json.loads(data)


def _provenance_counts(gltf_dir: pathlib.Path) -> dict[str, tuple[int, int]]:
  """Vertex and triangle counts that another tool wrote into PROVENANCE.md when the assets were collected."""
  text = (gltf_dir / "PROVENANCE.md").read_text()
  return {m.group(1): (int(m.group(2)), int(m.group(3)))
          for m in re.finditer(r"\./(\S+) \|.*?verts=(\d+) tris=(\d+)", text)}


# ----------------------------------------------------------------------------------------------------------------
# three.js


def _threejs(path: pathlib.Path, requests: list[dict], tmp_path: pathlib.Path) -> dict:
  if shutil.which("node") is None:
    pytest.skip("node is not installed; the three.js evaluator needs it")
  request = tmp_path / f"request_{path.stem}.json"
  request.write_text(json.dumps({"clips": requests}))
  run = subprocess.run(["node", str(BAKE_SCRIPT), str(path), str(request)], capture_output=True, text=True,
                       cwd=REPO, timeout=120)
  assert run.returncode == 0, run.stderr
  return json.loads(run.stdout)


def _sample_times(clip: gltf.Clip) -> list[float]:
  """Key-aligned, in-between and end times (three plays from 0, so negative times are left out)."""
  span = clip.end if clip.end > 0 else 1.0
  return sorted({0.0, clip.start, clip.end, *np.linspace(0.0, span, 7).tolist(), 0.37 * span, 0.8123 * span})


def _compare_with_threejs(path: pathlib.Path, tmp_path: pathlib.Path) -> list[float]:
  clips = gltf.list_clips(path)
  requests = [{"clip": c.index, "times": _sample_times(c)} for c in clips] or [{"clip": None, "times": [0.0]}]
  baked = _threejs(path, requests, tmp_path)
  errors = []
  for request, result in zip(requests, baked["results"]):
    ours = gltf.read_gltf(path, clip=request["clip"], times=request["times"])
    # Same meshes in the same order: scene order, a node's primitives before its children.
    assert [(m["node"], m["primitive"], m["count"]) for m in baked["meshes"]] == [
        (p.node, p.primitive, p.count) for p in ours.primitives]
    ref = np.asarray(result["frames"], dtype=np.float64).reshape(len(request["times"]), -1, 3)
    assert ours.vertices_TxVx3.shape == ref.shape
    diagonal = np.linalg.norm(ref.max(axis=(0, 1)) - ref.min(axis=(0, 1)))
    err = float(np.abs(ours.vertices_TxVx3 - ref).max() / diagonal)
    assert err < 1e-4, f"{path.name} clip {request['clip']}: max error {err:.2e} of the diagonal"
    errors.append(err)
  return errors


def test_every_asset_imports(gltf_dir):
  assets = _assets(gltf_dir)
  names = [p.relative_to(gltf_dir).as_posix() for p in assets]
  assert set(EXPECTED_ASSETS) <= set(names)
  counts = _provenance_counts(gltf_dir)
  for path, name in zip(assets, names):
    with warnings.catch_warnings(record=True) as caught:
      warnings.simplefilter("always")
      seq = load_sequence(path)
    # Two assets give their primitives different textured materials; the import says it kept the first.
    textures_note = any("several base-color textures" in str(w.message) for w in caught)
    assert textures_note == (name in ("MorphPrimitivesTest/MorphPrimitivesTest.gltf", "MorphStressTest.gltf"))
    assert isinstance(seq, Sequence)
    assert seq.vertices.dtype == np.float32 and seq.faces.dtype == np.int32
    assert np.all(np.isfinite(seq.vertices))
    assert (seq.num_vertices, seq.faces.shape[0]) == counts[name], name
    doc = _json_of(path)
    if doc.get("animations"):
      assert seq.num_frames > 1, name
    else:
      assert seq.num_frames == 1, name


@pytest.mark.parametrize("name", EXPECTED_ASSETS)
def test_matches_threejs(gltf_dir, tmp_path, name):
  _compare_with_threejs(gltf_dir / name, tmp_path)


# ----------------------------------------------------------------------------------------------------------------
# Closed forms on real assets.


class _RawReader:
  """Reads float accessors of a real asset with plain numpy (no strides beyond the ones these assets use)."""

  def __init__(self, path: pathlib.Path):
    data = path.read_bytes()
    (length,) = struct.unpack("<I", data[12:16])
    self.doc = json.loads(data[20:20 + length])
    self.bin = data[20 + length + 8:]

  def floats(self, index: int) -> np.ndarray:
    acc = self.doc["accessors"][index]
    view = self.doc["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
    stride = view.get("byteStride", 4 * width)
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    rows = [np.frombuffer(self.bin, "<f4", width, start + i * stride) for i in range(acc["count"])]
    return np.stack(rows).astype(np.float64)

  def indices(self, index: int) -> np.ndarray:
    acc = self.doc["accessors"][index]
    view = self.doc["bufferViews"][acc["bufferView"]]
    dtype = {5121: "<u1", 5123: "<u2", 5125: "<u4"}[acc["componentType"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(self.bin, dtype, acc["count"], start).astype(np.int64)


def _trs(node: dict, translation=None, rotation=None) -> np.ndarray:
  m = np.eye(4)
  if "matrix" in node:
    return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
  q = rotation if rotation is not None else node.get("rotation", [0, 0, 0, 1])
  if np.linalg.norm(q) > 0:
    m[:3, :3] = Rotation.from_quat(q).as_matrix() * np.asarray(node.get("scale", [1, 1, 1]))[None, :]
  m[:3, 3] = translation if translation is not None else node.get("translation", [0, 0, 0])
  return m


def test_box_animated_closed_form(gltf_dir):
  path = gltf_dir / "BoxAnimated.glb"
  raw = _RawReader(path)
  doc = raw.doc
  (rot_channel, trans_channel) = doc["animations"][0]["channels"]
  samplers = doc["animations"][0]["samplers"]
  rot_t = raw.floats(samplers[rot_channel["sampler"]]["input"])[:, 0]
  rot_q = raw.floats(samplers[rot_channel["sampler"]]["output"])
  tr_t = raw.floats(samplers[trans_channel["sampler"]]["input"])[:, 0]
  tr_v = raw.floats(samplers[trans_channel["sampler"]]["output"])
  assert rot_channel["target"] == {"node": 2, "path": "rotation"}
  assert trans_channel["target"] == {"node": 0, "path": "translation"}

  # A translation key time that is not a rotation key, and the midpoint of the next translation interval.
  t_key = float(tr_t[1])
  t_mid = float(0.5 * (tr_t[1] + tr_t[2]))
  expected_translation = {t_key: tr_v[1], t_mid: 0.5 * (tr_v[1] + tr_v[2])}

  def rotation_at(t: float) -> np.ndarray:
    k = int(np.searchsorted(rot_t, t, side="right") - 1)
    k = min(max(k, 0), len(rot_t) - 2)
    u = np.clip((t - rot_t[k]) / (rot_t[k + 1] - rot_t[k]), 0, 1)
    q0, q1 = rot_q[k] / np.linalg.norm(rot_q[k]), rot_q[k + 1] / np.linalg.norm(rot_q[k + 1])
    if np.dot(q0, q1) < 0:
      q1 = -q1
    angle = np.arccos(np.clip(np.dot(q0, q1), -1, 1))
    if angle < 1e-9:
      return q0
    return (np.sin((1 - u) * angle) * q0 + np.sin(u * angle) * q1) / np.sin(angle)

  times = [t_key, t_mid]
  ours = gltf.read_gltf(path, times=times)
  nodes = doc["nodes"]
  for k, t in enumerate(times):
    world0 = _trs(nodes[0], translation=expected_translation[t])
    world2 = world0 @ _trs(nodes[1]) @ _trs(nodes[2], rotation=rotation_at(t))
    world3 = _trs(nodes[3])
    expected = []
    for node_world, mesh_index in ((world3, 1), (world2, 0)):  # scene order: node 3 first, then 0 -> 1 -> 2
      pos = raw.floats(doc["meshes"][mesh_index]["primitives"][0]["attributes"]["POSITION"])
      expected.append(pos @ node_world[:3, :3].T + node_world[:3, 3])
    np.testing.assert_allclose(ours.vertices_TxVx3[k], np.concatenate(expected), atol=1e-5)

  # Faces: each primitive's own index list, offset by the vertices before it.
  i1 = raw.indices(doc["meshes"][1]["primitives"][0]["indices"]).reshape(-1, 3)
  i0 = raw.indices(doc["meshes"][0]["primitives"][0]["indices"]).reshape(-1, 3)
  n1 = raw.floats(doc["meshes"][1]["primitives"][0]["attributes"]["POSITION"]).shape[0]
  np.testing.assert_array_equal(ours.faces_Fx3, np.concatenate([i1, i0 + n1]))

  # Vertex colors: each primitive's material base color factor.
  factors = [doc["materials"][doc["meshes"][m]["primitives"][0]["material"]]["pbrMetallicRoughness"]
             ["baseColorFactor"] for m in (1, 0)]
  n0 = ours.vertices_TxVx3.shape[1] - n1
  expected_colors = np.concatenate([np.tile(np.round(np.asarray(f) * 255), (n, 1)) for f, n in zip(factors, (n1, n0))])
  np.testing.assert_array_equal(ours.vertex_colors, expected_colors[:, :3])


def test_animated_morph_cube_closed_form(gltf_dir):
  path = gltf_dir / "AnimatedMorphCube.glb"
  raw = _RawReader(path)
  doc = raw.doc
  prim = doc["meshes"][0]["primitives"][0]
  base = raw.floats(prim["attributes"]["POSITION"])
  deltas = np.stack([raw.floats(t["POSITION"]) for t in prim["targets"]])
  sampler = doc["animations"][0]["samplers"][0]
  key_t = raw.floats(sampler["input"])[:, 0]
  key_w = raw.floats(sampler["output"])[:, 0].reshape(len(key_t), 2)
  k = 40
  times = [float(key_t[k]), float(0.5 * (key_t[k] + key_t[k + 1]))]
  weights = [key_w[k], 0.5 * (key_w[k] + key_w[k + 1])]
  assert np.abs(key_w[k]).sum() > 0.1  # a key where the cube is visibly morphed
  world = _trs(doc["nodes"][0])
  ours = gltf.read_gltf(path, times=times)
  for i, w in enumerate(weights):
    local = base + np.einsum("k,kvc->vc", w, deltas)
    np.testing.assert_allclose(ours.vertices_TxVx3[i], local @ world[:3, :3].T + world[:3, 3], atol=1e-4)


def test_clip_ranges_and_frame_times(gltf_dir):
  # The exporters wrote each input accessor's min/max: the clip range must be their union.
  for name in ("Fox.glb", "greenman.glb", "CesiumMan.glb", "BoxAnimated.glb"):
    path = gltf_dir / name
    doc = _json_of(path)
    clips = gltf.list_clips(path)
    assert [c.name for c in clips] == [a.get("name") or f"animation_{i}" for i, a in enumerate(doc["animations"])]
    for clip, anim in zip(clips, doc["animations"]):
      inputs = [doc["accessors"][s["input"]] for s in anim["samplers"]]
      assert clip.start == pytest.approx(min(a["min"][0] for a in inputs), abs=1e-6)
      assert clip.end == pytest.approx(max(a["max"][0] for a in inputs), abs=1e-6)

  # CesiumMan is baked on a 24 keys/s grid: default frames land on its key times.
  path = gltf_dir / "CesiumMan.glb"
  raw = _RawReader(path)
  key_t = raw.floats(raw.doc["animations"][0]["samplers"][0]["input"])[:, 0]
  seq = gltf.read_gltf(path)
  assert seq.fps == 24.0
  np.testing.assert_allclose(seq.times_T, key_t, atol=1e-5)

  # BoxAnimated has irregular keys: 24 fps over [0, 3.70833], both ends included (3.70833 is 89/24 in float32).
  box = gltf.read_gltf(gltf_dir / "BoxAnimated.glb")
  assert box.fps == 24.0 and box.times_T.size == 90 and box.times_T[-1] == pytest.approx(89 / 24)
  np.testing.assert_allclose(np.diff(box.times_T), 1 / 24)

  # An explicit range and rate; the first frame equals the evaluation at that time.
  part = gltf.read_gltf(gltf_dir / "Fox.glb", clip="Walk", fps=10, start=0.1, end=0.5)
  np.testing.assert_allclose(part.times_T, [0.1, 0.2, 0.3, 0.4, 0.5])
  at = gltf.read_gltf(gltf_dir / "Fox.glb", clip=1, times=[0.3])
  np.testing.assert_allclose(part.vertices_TxVx3[2], at.vertices_TxVx3[0], atol=1e-6)
  assert gltf.read_gltf(gltf_dir / "Fox.glb", clip="2", max_frames=3).vertices_TxVx3.shape[0] == 3

  # A static file is one frame.
  static = gltf.read_gltf(gltf_dir / "MorphPrimitivesTest" / "MorphPrimitivesTest.gltf")
  assert static.vertices_TxVx3.shape[0] == 1 and static.clip is None


def test_appearance(gltf_dir):
  folder = gltf_dir / "MorphPrimitivesTest"
  seq = gltf.read_gltf(folder / "MorphPrimitivesTest.gltf")
  expected = cv2.imread(str(folder / "uv_texture.jpg"), cv2.IMREAD_COLOR)[:, :, ::-1]
  np.testing.assert_array_equal(seq.texture, expected)
  assert any("several base-color textures" in n for n in seq.notes)

  # UVs keep glTF's convention; trimesh turns them to OpenGL's (v up), so v_ours = 1 - v_trimesh.
  path = gltf_dir / "CesiumMan.glb"
  ours = gltf.read_gltf(path, max_frames=1)
  other = trimesh.load(path, force="mesh", process=False)
  np.testing.assert_allclose(ours.uv[:, 0], other.visual.uv[:, 0], atol=1e-6)
  np.testing.assert_allclose(ours.uv[:, 1], 1.0 - other.visual.uv[:, 1], atol=1e-6)
  assert ours.texture.shape == (1024, 1024, 3) and ours.vertex_colors is None


def test_speed(gltf_dir):
  for name in ("Fox.glb", "CesiumMan.glb"):
    began = time.perf_counter()
    for clip in gltf.list_clips(gltf_dir / name):
      load_sequence(gltf_dir / name, clip=clip.index)
    assert time.perf_counter() - began < 1.0, name


# ----------------------------------------------------------------------------------------------------------------
# Hand-made files.


class _Builder:
  """Writes small glTF files: one binary buffer, accessors appended as arrays."""

  def __init__(self):
    self.blob = bytearray()
    self.views: list[dict] = []
    self.accessors: list[dict] = []

  def view(self, data: bytes, stride: int | None = None) -> int:
    while len(self.blob) % 4:
      self.blob.append(0)
    self.views.append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)})
    if stride:
      self.views[-1]["byteStride"] = stride
    self.blob.extend(data)
    return len(self.views) - 1

  def accessor(self, array, component: int, kind: str, normalized: bool = False, **extra) -> int:
    dtype = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}[component]
    arr = np.asarray(array).astype(dtype)
    acc = {"bufferView": self.view(arr.tobytes()), "componentType": component, "count": int(arr.shape[0]),
           "type": kind, **extra}
    if normalized:
      acc["normalized"] = True
    if kind == "VEC3" and component == 5126:
      acc["min"], acc["max"] = arr.min(axis=0).tolist(), arr.max(axis=0).tolist()
    if kind == "SCALAR" and component == 5126:
      acc["min"], acc["max"] = [float(arr.min())], [float(arr.max())]
    self.accessors.append(acc)
    return len(self.accessors) - 1

  def floats(self, array, kind: str) -> int:
    return self.accessor(np.asarray(array, np.float32).reshape(len(array), -1), 5126, kind)

  def document(self, **members) -> dict:
    return {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(self.blob)}],
            "bufferViews": self.views, "accessors": self.accessors, **members}

  def write_gltf(self, path: pathlib.Path, doc: dict, uri: str | None = None) -> pathlib.Path:
    if uri is None:
      doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(self.blob).decode()
    else:
      doc["buffers"][0]["uri"] = uri
    path.write_text(json.dumps(doc))
    return path

  def write_glb(self, path: pathlib.Path, doc: dict) -> pathlib.Path:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


def _quat(axis, degrees) -> list[float]:
  return Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float) / np.linalg.norm(axis)).as_quat().tolist()


def _feature_file(tmp_path: pathlib.Path) -> pathlib.Path:
  """A scene exercising what the real assets do not: CUBICSPLINE, STEP, sparse and interleaved accessors,
  normalized integers, strips, fans, non-indexed and line primitives, matrices, instancing, node weights and a
  skinned mesh node with its own (ignored) transform."""
  b = _Builder()
  rng = np.random.default_rng(3)
  # Mesh 0, primitive 0: indexed triangles, POSITION interleaved with a normalized COLOR_0 (stride 16).
  quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
  colors = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 255, 128]], np.uint8)
  interleaved = b"".join(p.tobytes() + c.tobytes() for p, c in zip(quad, colors))
  view = b.view(interleaved, stride=16)
  b.accessors.append({"bufferView": view, "componentType": 5126, "count": 4, "type": "VEC3",
                      "min": [0, 0, 0], "max": [1, 1, 0]})
  pos_quad = len(b.accessors) - 1
  b.accessors.append({"bufferView": view, "byteOffset": 12, "componentType": 5121, "normalized": True,
                      "count": 4, "type": "VEC4"})
  col_quad = len(b.accessors) - 1
  idx_quad = b.accessor([0, 1, 2, 0, 2, 3], 5121, "SCALAR")
  # Primitive 1: a triangle strip; primitive 2: lines (skipped).
  strip = (rng.normal(size=(5, 3)) + [0, 0, 1]).astype(np.float32)
  pos_strip = b.floats(strip, "VEC3")
  # Mesh 1: non-indexed fan with sparse POSITION (two vertices overridden) and two morph targets.
  fan = np.array([[0, 0, 0], [1, 0, 0], [0.7, 0.7, 0], [0, 1, 0], [-0.7, 0.7, 0]], np.float32)
  sparse_idx = b.view(np.array([1, 3], "<u2").tobytes())
  sparse_val = b.view(np.array([[2, 0, 0.5], [0, 2, -0.5]], "<f4").tobytes())
  b.accessors.append({"bufferView": b.view(fan.tobytes()), "componentType": 5126, "count": 5, "type": "VEC3",
                      "sparse": {"count": 2, "indices": {"bufferView": sparse_idx, "componentType": 5123},
                                 "values": {"bufferView": sparse_val}}})
  pos_fan = len(b.accessors) - 1
  target0 = b.floats(rng.normal(size=(5, 3)) * 0.3, "VEC3")
  target1 = b.floats(rng.normal(size=(5, 3)) * 0.3, "VEC3")
  # Mesh 2: skinned strip of 6 vertices along y, two joints, normalized-byte weights.
  skin_pos = np.array([[x, y, 0] for y in (0.0, 1.0, 2.0) for x in (-0.2, 0.2)], np.float32)
  pos_skin = b.floats(skin_pos, "VEC3")
  joints = b.accessor(np.array([[0, 1, 0, 0]] * 6), 5121, "VEC4")
  weights = b.accessor(np.array([[255, 0, 0, 0], [255, 0, 0, 0], [128, 127, 0, 0], [128, 127, 0, 0],
                                 [0, 255, 0, 0], [0, 255, 0, 0]]), 5121, "VEC4", normalized=True)
  idx_skin = b.accessor([0, 1, 2, 1, 3, 2, 2, 3, 4, 3, 5, 4], 5123, "SCALAR")
  # Bind pose: joint 0 at the origin of the root, joint 1 one unit up; both under node 0's matrix.
  root_matrix = np.eye(4)
  root_matrix[:3, :3] = 1.5 * Rotation.from_rotvec([0, 0.3, 0]).as_matrix()
  root_matrix[:3, 3] = [0.5, -1, 2]
  bind0, bind1 = root_matrix.copy(), root_matrix @ np.array([[1, 0, 0, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1.0]])
  ibm = np.stack([np.linalg.inv(bind0), np.linalg.inv(bind1)]).transpose(0, 2, 1).reshape(2, 16)
  ibm_acc = b.accessor(ibm, 5126, "MAT4")

  # Animation samplers.
  t3 = [0.0, 0.6, 1.5]
  cubic_t = b.floats(t3, "SCALAR")
  tangents = rng.normal(size=(3, 2, 3))
  values = np.array([[0, 0, 0], [1, 0.5, 0], [0.2, 1.5, -1]])
  cubic_translation = b.floats(np.stack([tangents[:, 0], values, tangents[:, 1]], 1).reshape(9, 3), "VEC3")
  q_keys = np.array([_quat([0, 0, 1], 0), _quat([0, 1, 1], 70), _quat([1, 0, 0], 160)])
  q_tangents = rng.normal(size=(3, 2, 4)) * 0.2
  cubic_rotation = b.floats(np.stack([q_tangents[:, 0], q_keys, q_tangents[:, 1]], 1).reshape(9, 4), "VEC4")
  step_t = b.floats([0.0, 0.5, 1.0], "SCALAR")
  step_scale = b.floats([[1, 1, 1], [1.5, 0.5, 1], [0.7, 0.7, 2]], "VEC3")
  lin_t = b.floats([0.2, 1.2], "SCALAR")
  short_rot = b.accessor(np.round(np.array([_quat([0, 0, 1], -10), _quat([0, 0, 1], 80)]) * 32767),
                         5122, "VEC4", normalized=True)
  w_t = b.floats([0.0, 0.7, 1.4], "SCALAR")
  w_values = np.stack([rng.normal(size=(3, 2)) * 0.3, [[0, 0], [1, 0.2], [0.3, 1]], rng.normal(size=(3, 2)) * 0.3], 1)
  cubic_weights = b.floats(w_values.reshape(-1), "SCALAR")

  doc = b.document(
      scene=0,
      scenes=[{"nodes": [0]}],
      nodes=[
          {"matrix": root_matrix.T.reshape(-1).tolist(), "children": [1, 3, 5, 4]},
          {"mesh": 0, "children": [2], "translation": [0.1, 0.2, 0.3]},
          {"mesh": 1, "translation": [0, 0, 1], "scale": [0.5, 0.5, 0.5]},
          {"mesh": 1, "weights": [0.6, -0.25], "translation": [2, 0, 0]},
          {"mesh": 2, "skin": 0, "translation": [50, 50, 50], "rotation": _quat([1, 1, 0], 33)},
          {"children": [6]},
          {"translation": [0, 1, 0]},
      ],
      meshes=[
          {"primitives": [
              {"attributes": {"POSITION": pos_quad, "COLOR_0": col_quad}, "indices": idx_quad},
              {"attributes": {"POSITION": pos_strip}, "mode": 5},
              {"attributes": {"POSITION": pos_strip}, "mode": 1},
          ]},
          {"primitives": [{"attributes": {"POSITION": pos_fan}, "mode": 6,
                           "targets": [{"POSITION": target0}, {"POSITION": target1}]}],
           "weights": [0.1, 0.9]},
          {"primitives": [{"attributes": {"POSITION": pos_skin, "JOINTS_0": joints, "WEIGHTS_0": weights},
                           "indices": idx_skin}]},
      ],
      skins=[{"joints": [5, 6], "inverseBindMatrices": ibm_acc}],
      animations=[{
          "name": "features",
          "samplers": [
              {"input": cubic_t, "output": cubic_translation, "interpolation": "CUBICSPLINE"},
              {"input": cubic_t, "output": cubic_rotation, "interpolation": "CUBICSPLINE"},
              {"input": step_t, "output": step_scale, "interpolation": "STEP"},
              {"input": lin_t, "output": short_rot},
              {"input": w_t, "output": cubic_weights, "interpolation": "CUBICSPLINE"},
          ],
          "channels": [
              {"sampler": 0, "target": {"node": 1, "path": "translation"}},
              {"sampler": 1, "target": {"node": 6, "path": "rotation"}},
              {"sampler": 2, "target": {"node": 1, "path": "scale"}},
              {"sampler": 3, "target": {"node": 5, "path": "rotation"}},
              {"sampler": 4, "target": {"node": 2, "path": "weights"}},
          ],
      }],
  )
  return b.write_glb(tmp_path / "features.glb", doc)


def test_hand_made_features_match_threejs(tmp_path):
  path = _feature_file(tmp_path)
  errors = _compare_with_threejs(path, tmp_path)
  assert max(errors) < 1e-5  # two implementations of the same spec agree to float32 rounding


def test_hand_made_features_closed_form(tmp_path):
  path = _feature_file(tmp_path)
  doc = _json_of(path)
  ours = gltf.read_gltf(path, times=[0.3, 0.75])
  # Primitive order: node 1 (quad, strip; the lines are skipped), node 2 (fan), node 3 (fan), node 4 (skinned).
  assert [(p.node, p.primitive, p.count) for p in ours.primitives] == [
      (1, 0, 4), (1, 1, 5), (2, 0, 5), (3, 0, 5), (4, 0, 6)]
  faces = ours.faces_Fx3
  np.testing.assert_array_equal(faces[:2], [[0, 1, 2], [0, 2, 3]])
  np.testing.assert_array_equal(faces[2:5], np.array([[0, 1, 2], [2, 1, 3], [2, 3, 4]]) + 4)  # strip winding
  np.testing.assert_array_equal(faces[5:8], np.array([[1, 2, 0], [2, 3, 0], [3, 4, 0]]) + 9)  # fan around 0
  # Interleaved normalized colors (alpha kept because one vertex is translucent).
  np.testing.assert_array_equal(ours.vertex_colors[:4], [[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255],
                                                         [255, 255, 255, 128]])

  # Node 1 at t: root matrix @ TRS(cubic translation, identity rotation, step scale).
  root = np.asarray(doc["nodes"][0]["matrix"]).reshape(4, 4).T
  b = _RawReader(path)
  t_keys = [0.0, 0.6, 1.5]
  tr = b.floats(doc["animations"][0]["samplers"][0]["output"]).reshape(3, 3, 3)  # (key, in/value/out, xyz)
  for k, t in enumerate([0.3, 0.75]):
    i = 0 if t < 0.6 else 1
    dt = t_keys[i + 1] - t_keys[i]
    u = (t - t_keys[i]) / dt
    h = [2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2]
    translation = h[0] * tr[i, 1] + h[1] * dt * tr[i, 2] + h[2] * tr[i + 1, 1] + h[3] * dt * tr[i + 1, 0]
    scale = [1.0, 1.0, 1.0] if t < 0.5 else [1.5, 0.5, 1.0]  # STEP holds the key until the next one
    world1 = root @ _trs({"translation": translation.tolist(), "scale": scale})
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    np.testing.assert_allclose(ours.vertices_TxVx3[k, :4], quad @ world1[:3, :3].T + world1[:3, 3], atol=1e-5)

  # Node 3 (static node weights over the mesh defaults) on the sparse fan.
  fan = np.array([[0, 0, 0], [2, 0, 0.5], [0.7, 0.7, 0], [0, 2, -0.5], [-0.7, 0.7, 0]])
  prim = doc["meshes"][1]["primitives"][0]
  deltas = np.stack([b.floats(t["POSITION"]) for t in prim["targets"]])
  local = fan + 0.6 * deltas[0] - 0.25 * deltas[1]
  world3 = root @ _trs(doc["nodes"][3])
  np.testing.assert_allclose(ours.vertices_TxVx3[:, 14:19], np.broadcast_to(
      local @ world3[:3, :3].T + world3[:3, 3], (2, 5, 3)), atol=1e-5)


def test_several_joint_sets_closed_form(tmp_path):
  """Eight joints over JOINTS_0/JOINTS_1: each vertex moves by the weighted mean of its joints' translations."""
  b = _Builder()
  rng = np.random.default_rng(0)
  pos = rng.normal(size=(4, 3)).astype(np.float32)
  joints = np.array([[0, 1, 2, 3, 4, 5, 6, 7], [7, 6, 5, 4, 3, 2, 1, 0],
                     [0, 2, 4, 6, 1, 3, 5, 7], [1, 0, 3, 2, 5, 4, 7, 6]])
  w = rng.uniform(0.05, 1, size=(4, 8))
  w /= w.sum(axis=1, keepdims=True)
  stored = w.copy()
  stored[2] *= 0.8  # weights that do not sum to 1 are renormalized, as renderers do for malformed assets
  offsets = rng.normal(size=(8, 3))
  doc = b.document(
      scenes=[{"nodes": [0, 1]}],
      nodes=[{"mesh": 0, "skin": 0}, {"children": list(range(2, 10))},
             *[{"translation": o.tolist()} for o in offsets]],
      meshes=[{"primitives": [{"attributes": {
          "POSITION": b.floats(pos, "VEC3"),
          "JOINTS_0": b.accessor(joints[:, :4], 5123, "VEC4"), "WEIGHTS_0": b.floats(stored[:, :4], "VEC4"),
          "JOINTS_1": b.accessor(joints[:, 4:], 5123, "VEC4"), "WEIGHTS_1": b.floats(stored[:, 4:], "VEC4")},
          "indices": b.accessor([0, 1, 2, 0, 2, 3], 5125, "SCALAR")}]}],
      skins=[{"joints": list(range(2, 10))}],  # no inverse bind matrices: identity
  )
  path = b.write_gltf(tmp_path / "sets.gltf", doc)
  ours = gltf.read_gltf(path)
  expected = pos + np.einsum("vi,vic->vc", w, offsets[joints])
  np.testing.assert_allclose(ours.vertices_TxVx3[0], expected, atol=1e-5)


def test_external_buffer_and_glb_agree(tmp_path):
  path = _feature_file(tmp_path)
  doc = _json_of(path)
  data = path.read_bytes()
  (json_length,) = struct.unpack("<I", data[12:16])
  (bin_length,) = struct.unpack("<I", data[20 + json_length:24 + json_length])
  (tmp_path / "sub").mkdir()
  (tmp_path / "sub" / "my data.bin").write_bytes(data[28 + json_length:28 + json_length + bin_length])
  doc["buffers"][0]["uri"] = "my%20data.bin"  # percent-encoded, as URIs are
  (tmp_path / "sub" / "features.gltf").write_text(json.dumps(doc))
  a = gltf.read_gltf(path, times=[0.0, 0.4, 1.3])
  c = gltf.read_gltf(tmp_path / "sub" / "features.gltf", times=[0.0, 0.4, 1.3])
  np.testing.assert_array_equal(a.vertices_TxVx3, c.vertices_TxVx3)


# ----------------------------------------------------------------------------------------------------------------
# Errors: each names the file and the problem.


def _triangle_builder(indices=(0, 1, 2)) -> tuple[_Builder, dict]:
  b = _Builder()
  pos = b.floats([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "VEC3")
  idx = b.accessor(list(indices), 5123, "SCALAR")
  doc = b.document(scenes=[{"nodes": [0]}], nodes=[{"mesh": 0}],
                   meshes=[{"primitives": [{"attributes": {"POSITION": pos}, "indices": idx}]}])
  return b, doc


def _raises(path: pathlib.Path, *fragments: str) -> UserError:
  with pytest.raises(UserError) as info:
    gltf.read_gltf(path)
  message = str(info.value)
  assert str(path) in message and info.value.path == str(path)
  for fragment in fragments:
    assert fragment in message, message
  return info.value


def test_error_out_of_range_index(tmp_path):
  b, doc = _triangle_builder(indices=(0, 1, 7))
  _raises(b.write_gltf(tmp_path / "index.gltf", doc), "vertex index 7 is out of range", "3 vertices")


def test_error_missing_buffer(tmp_path):
  b, doc = _triangle_builder()
  _raises(b.write_gltf(tmp_path / "missing.gltf", doc, uri="gone.bin"), "buffer 0", "'gone.bin'", "does not exist")


def test_error_uri_leaving_the_folder(tmp_path):
  b, doc = _triangle_builder()
  (tmp_path / "outside.bin").write_bytes(bytes(b.blob))
  (tmp_path / "inner").mkdir()
  _raises(b.write_gltf(tmp_path / "inner" / "escape.gltf", doc, uri="../outside.bin"), "leaves the asset's folder")
  _raises(b.write_gltf(tmp_path / "inner" / "absolute.gltf", doc, uri=str(tmp_path / "outside.bin")), "absolute")
  _raises(b.write_gltf(tmp_path / "inner" / "scheme.gltf", doc, uri="file:///etc/passwd"), "not a relative path")


def test_error_truncated_glb(tmp_path, gltf_dir):
  data = (gltf_dir / "BoxAnimated.glb").read_bytes()
  cut = tmp_path / "cut.glb"
  cut.write_bytes(data[:len(data) // 2])
  _raises(cut, "truncated .glb", f"{len(data)} bytes", f"{len(data) // 2}")
  header_only = tmp_path / "header.glb"
  header_only.write_bytes(data[:7])
  _raises(header_only, "truncated .glb")


def test_error_accessor_past_its_buffer_view(tmp_path):
  b, doc = _triangle_builder()
  doc["accessors"][0]["count"] = 30
  _raises(b.write_gltf(tmp_path / "long.gltf", doc), "accessor 0 needs", "bufferView")
  b, doc = _triangle_builder()
  doc["bufferViews"][0]["byteLength"] = 10_000
  _raises(b.write_gltf(tmp_path / "view.gltf", doc), "bufferView 0 spans", "buffer 0")
  b, doc = _triangle_builder()
  doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 9
  _raises(b.write_gltf(tmp_path / "ref.gltf", doc), "missing element", "index 9")


def test_error_unknown_clip_and_bad_json(tmp_path, gltf_dir):
  with pytest.raises(UserError, match="no animation named 'Jump'.*Survey, Walk, Run"):
    gltf.read_gltf(gltf_dir / "Fox.glb", clip="Jump")
  with pytest.raises(UserError, match="out of range"):
    gltf.read_gltf(gltf_dir / "Fox.glb", clip=3)
  bad = tmp_path / "bad.gltf"
  bad.write_text("{ not json")
  _raises(bad, "not valid glTF JSON")
  missing = tmp_path / "nothing.glb"
  _raises(missing, "no such file")


def test_error_malformed_members_and_extensions(tmp_path):
  b, doc = _triangle_builder()
  doc["accessors"][0]["count"] = "three"
  _raises(b.write_gltf(tmp_path / "count.gltf", doc), "accessor 0 has an invalid count")
  b, doc = _triangle_builder()
  doc["nodes"] = [5]
  _raises(b.write_gltf(tmp_path / "nodes.gltf", doc), "malformed glTF document")
  b, doc = _triangle_builder()
  doc["extensionsRequired"] = doc["extensionsUsed"] = ["KHR_draco_mesh_compression"]
  _raises(b.write_gltf(tmp_path / "draco.gltf", doc), "KHR_draco_mesh_compression", "not support")
  b, doc = _triangle_builder()
  doc["nodes"] = [{"mesh": 0, "children": [1]}, {"children": [0]}]
  _raises(b.write_gltf(tmp_path / "cycle.gltf", doc), "node 0")
