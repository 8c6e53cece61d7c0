"""Hostile glTF files, one named case each: every one is refused with one line that names the file and the problem,
fast and within bounded memory, or (where the file is only large, not wrong) read within the documented budgets."""

from __future__ import annotations

import base64
import copy
import json
import os
import pathlib
import struct
import sys
import time
import zlib
from typing import Callable

import numpy as np
import pytest

from blarm_jax.errors import UserError
from blarm_jax.data.sequence import load_sequence
from blarm_jax.io import gltf, limits
from blarm_jax.io import mesh as mesh_io

_FLOAT, _USHORT, _UBYTE = 5126, 5123, 5121


def _asset(positions=((0, 0, 0), (1, 0, 0), (0, 1, 0)), indices=(0, 1, 2), times=(0.0, 1.0), morph=False,
           skin=False, joints=(0, 0, 0, 0)) -> tuple[dict, bytes]:
  """A one-triangle scene with a translation animation (and a morph target, a one-joint skin): (JSON, buffer)."""
  arrays = [(np.asarray(positions, "<f4"), _FLOAT, "VEC3"), (np.asarray(indices, "<u2"), _USHORT, "SCALAR"),
            (np.asarray(times, "<f4"), _FLOAT, "SCALAR"),
            (np.asarray([[0, 0, 0]] * len(times), "<f4") + np.arange(len(times), dtype="<f4")[:, None], _FLOAT,
             "VEC3")]
  prim = {"attributes": {"POSITION": 0}, "indices": 1}
  doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
         "meshes": [{"primitives": [prim]}],
         "animations": [{"samplers": [{"input": 2, "output": 3}],
                         "channels": [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]}]}
  if morph:
    arrays.append((np.full((3, 3), 0.1, "<f4"), _FLOAT, "VEC3"))
    prim["targets"] = [{"POSITION": len(arrays) - 1}]
    doc["meshes"][0]["weights"] = [0.5]
  if skin:
    arrays += [(np.tile(np.asarray(joints, "<u1"), (3, 1)), _UBYTE, "VEC4"),
               (np.tile(np.asarray([1, 0, 0, 0], "<f4"), (3, 1)), _FLOAT, "VEC4"),
               (np.eye(4, dtype="<f4").reshape(1, 16), _FLOAT, "MAT4")]
    prim["attributes"].update(JOINTS_0=len(arrays) - 3, WEIGHTS_0=len(arrays) - 2)
    doc["nodes"] = [{"mesh": 0, "skin": 0}, {}]
    doc["scenes"] = [{"nodes": [0, 1]}]
    doc["skins"] = [{"joints": [1], "inverseBindMatrices": len(arrays) - 1}]
  blob, views, accessors = bytearray(), [], []
  for array, component, kind in arrays:
    blob.extend(b"\0" * (-len(blob) % 4))
    views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": array.nbytes})
    accessors.append({"bufferView": len(views) - 1, "componentType": component, "count": int(array.shape[0]),
                      "type": kind})
    blob.extend(array.tobytes())
  doc.update(buffers=[{"byteLength": len(blob)}], bufferViews=views, accessors=accessors)
  return doc, bytes(blob)


def _write_gltf(path: pathlib.Path, doc: dict, blob: bytes) -> pathlib.Path:
  doc = copy.deepcopy(doc)
  doc["buffers"][0].setdefault("uri", "data:application/octet-stream;base64," + base64.b64encode(blob).decode())
  path.write_text(json.dumps(doc))
  return path


def _glb_bytes(doc: dict, blob: bytes) -> bytes:
  text = json.dumps(doc).encode()
  text += b" " * (-len(text) % 4)
  blob += b"\0" * (-len(blob) % 4)
  body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
  return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _with(mutate: Callable[[dict], None], **asset) -> Callable[[pathlib.Path], pathlib.Path]:
  """A case whose file is the asset's .gltf with `mutate` applied to its JSON."""
  def write(folder: pathlib.Path) -> pathlib.Path:
    doc, blob = _asset(**asset)
    mutate(doc)
    return _write_gltf(folder / "case.gltf", doc, blob)
  return write


def _set(path: str, value) -> Callable[[dict], None]:
  """A mutation setting one member, addressed like `accessors.0.count`."""
  *parents, last = path.split(".")

  def mutate(doc: dict) -> None:
    node = doc
    for key in parents:
      node = node[int(key)] if isinstance(node, list) else node[key]
    node[int(last) if isinstance(node, list) else last] = value
  return mutate


def _external(uri: str, make: Callable[[pathlib.Path, bytes], None] | None = None, byte_length: int | None = None):
  """A case whose buffer is an external file named by `uri`; `make(folder, blob)` lays out the files first."""
  def write(folder: pathlib.Path) -> pathlib.Path:
    doc, blob = _asset()
    (folder.parent / "outside.bin").write_bytes(blob)
    if make is not None:
      make(folder, blob)
    if byte_length is not None:
      doc["buffers"][0]["byteLength"] = byte_length
    doc["buffers"][0]["uri"] = uri
    return _write_gltf(folder / "case.gltf", doc, blob)
  return write


def _glb(transform: Callable[[bytes], bytes], **asset):
  def write(folder: pathlib.Path) -> pathlib.Path:
    doc, blob = _asset(**asset)
    path = folder / "case.glb"
    path.write_bytes(transform(_glb_bytes(doc, blob)))
    return path
  return write


def _raw(text: bytes):
  def write(folder: pathlib.Path) -> pathlib.Path:
    path = folder / "case.gltf"
    path.write_bytes(text)
    return path
  return write


def _inside(folder: pathlib.Path, blob: bytes) -> None:
  (folder / "data.bin").write_bytes(blob)


def _link_outside(folder: pathlib.Path, blob: bytes) -> None:
  os.symlink(folder.parent / "outside.bin", folder / "link.bin")


def _folder_link_outside(folder: pathlib.Path, blob: bytes) -> None:
  os.symlink(folder.parent, folder / "up")


def _glb_without_bin(data: bytes) -> bytes:
  (json_length,) = struct.unpack("<I", data[12:16])
  head = data[12:20 + json_length]
  return struct.pack("<4sII", b"glTF", 2, 12 + len(head)) + head


def _many(path: str, build: Callable[[dict], object]) -> Callable[[dict], None]:
  def mutate(doc: dict) -> None:
    _set(path, build(doc))(doc)
  return mutate


def _cycle_outside_scene(doc: dict) -> None:
  doc["nodes"] = [{"children": [1]}, {"children": [0]}, {"mesh": 0}]
  doc["scenes"] = [{"nodes": [2]}]
  doc["animations"][0]["channels"][0]["target"]["node"] = 2


def _png_chunk(kind: bytes, data: bytes) -> bytes:
  return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _huge_texture(side: int) -> Callable[[dict], None]:
  """A base-color texture: a small PNG whose header declares side x side pixels (a decompression bomb)."""
  ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
  png = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\0" * 1000))
         + _png_chunk(b"IEND", b""))
  return lambda doc: _use_texture(doc, png)


def _use_texture(doc: dict, png: bytes) -> None:
  doc["images"] = [{"uri": "data:image/png;base64," + base64.b64encode(png).decode()}]
  doc["textures"] = [{"source": 0}]
  doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
  doc["meshes"][0]["primitives"][0]["material"] = 0


def _zero_positions(count: int) -> Callable[[dict], None]:
  def mutate(doc: dict) -> None:
    doc["accessors"][0] = {"componentType": _FLOAT, "count": count, "type": "VEC3"}
    del doc["meshes"][0]["primitives"][0]["indices"]
  return mutate


def _zero_targets(doc: dict) -> None:
  _zero_positions(100_000)(doc)
  doc["meshes"][0]["primitives"][0]["targets"] = [{}] * 300


def _zero_instances(doc: dict) -> None:
  # 5.5 million zero vertices (within the accessor budget), instanced by 8 nodes: the bake would exceed its own.
  _zero_positions(limits.MAX_ZERO_ACCESSOR_VALUES // 3)(doc)
  doc["nodes"] = [{"mesh": 0} for _ in range(8)]
  doc["scenes"] = [{"nodes": list(range(8))}]


INF = float("inf")
NAN = float("nan")

# name -> (how the file is written, fragments the one-line error must hold)
REFUSED = {
    # accessors and buffers
    "accessor_index_out_of_range": (_with(_set("meshes.0.primitives.0.attributes.POSITION", 42)), "missing element"),
    "vertex_index_out_of_range": (_with(lambda d: None, indices=(0, 1, 7)), "vertex index 7 is out of range"),
    "count_beyond_buffer_view": (_with(_set("accessors.0.count", 1000)), "accessor 0 needs"),
    "count_2_62_beyond_buffer_view": (_with(_set("accessors.0.count", 2 ** 62)), "accessor 0 needs"),
    "buffer_view_beyond_buffer": (_with(_set("bufferViews.0.byteLength", 10 ** 6)), "bufferView 0 spans"),
    "buffer_view_offset_2_64": (_with(_set("bufferViews.0.byteOffset", 2 ** 64)), "bufferView 0 spans"),
    "negative_count": (_with(_set("accessors.0.count", -1)), "accessor 0 has an invalid count"),
    "string_count": (_with(_set("accessors.0.count", "3")), "accessor 0 has an invalid count"),
    "misaligned_byte_offset": (_with(_set("accessors.0.byteOffset", 1)), "byteOffset 1"),
    "byte_stride_below_element": (_with(_set("bufferViews.0.byteStride", 4)), "byteStride 4"),
    "unknown_component_type": (_with(_set("accessors.0.componentType", 9999)), "unknown componentType"),
    "unknown_type": (_with(_set("accessors.0.type", "VEC7")), "unknown type"),
    "float_indices": (_with(_set("accessors.1.componentType", _FLOAT)), "accessor 1 needs"),
    "buffer_index_out_of_range": (_with(_set("bufferViews.0.buffer", 5)), "missing element"),
    "byte_length_past_data": (_with(_set("buffers.0.byteLength", 10 ** 9)), "declares byteLength"),
    "negative_byte_length": (_with(_set("buffers.0.byteLength", -5)), "invalid byteLength"),
    "sparse_count_past_count": (_with(_set("accessors.0.sparse", {"count": 100, "indices": {"bufferView": 1,
                                "componentType": _USHORT}, "values": {"bufferView": 0}})), "sparse count 100"),
    "sparse_float_indices": (_with(_set("accessors.0.sparse", {"count": 1, "indices": {"bufferView": 1,
                             "componentType": _FLOAT}, "values": {"bufferView": 0}})), "sparse indices must be"),
    # accessors that no bytes back: zeros within a budget (each of these asked for GiBs)
    "zero_accessor_count_2_31": (_with(_zero_positions(2 ** 31)), "accessor 0 has no bufferView and count 2147483648",
                                 "limit"),
    "zero_accessor_count_2_28": (_with(_zero_positions(2 ** 28)), "accessor 0 has no bufferView and count 268435456"),
    "zero_index_accessor_count_2_31_minus_2": (
        _with(_set("accessors.1", {"componentType": 5125, "count": 2 ** 31 - 2, "type": "SCALAR"})),
        "accessor 1 has no bufferView and count 2147483646"),
    "zero_vertices_instanced": (_with(_zero_instances), "mesh instances", "limit"),
    "300_morph_targets_of_100000_zero_vertices": (_with(_zero_targets), "300 morph targets of 100000 vertices",
                                                  "limit"),
    "200000_joints_x_25_frames": (_with(_many("skins.0.joints", lambda d: [1] * 200_000), skin=True),
                                  "skin 0: 200000 joints x 25 frames", "limit"),
    "hundred_thousand_channels": (_with(_many("animations.0.channels", lambda d: d["animations"][0]["channels"]
                                              * 10 ** 5), times=(0.0, 100.0)), "channels", "limit"),
    # frame counts that follow from key times
    "key_times_span_1e9_s": (_with(lambda d: None, times=(0.0, 1e9)), "more than the limit of 100000"),
    "key_times_span_1e6_s": (_with(lambda d: None, times=(0.0, 1e6)), "more than the limit of 100000"),
    "key_times_span_float_max": (_with(lambda d: None, times=(-3e38, 3e38)), "more than the limit"),
    # URIs
    "parent_uri": (_external("../outside.bin"), "leaves the asset's folder"),
    "encoded_parent_uri": (_external("%2E%2E/outside.bin"), "leaves the asset's folder"),
    "backslash_parent_uri": (_external("..\\outside.bin"), "leaves the asset's folder"),
    "absolute_uri": (_external("/etc/passwd"), "absolute URI"),
    "file_scheme_uri": (_external("file:///etc/passwd"), "not a relative path"),
    "https_uri": (_external("https://example.com/a.bin"), "not a relative path"),
    "missing_uri_file": (_external("gone.bin"), "does not exist"),
    "external_byte_length_2_62": (_external("data.bin", _inside, byte_length=2 ** 62), "declares byteLength 4611686018427387904"),
    "nul_in_uri": (_external("a%00.bin"), "NUL"),
    "link_to_a_file_outside": (_external("link.bin", _link_outside), "link", "outside the asset's folder"),
    "link_to_a_folder_outside": (_external("up/outside.bin", _folder_link_outside), "outside the asset's folder"),
    "data_uri_without_comma": (_with(_set("buffers.0.uri", "data:application/octet-stream;base64")), "no comma"),
    "data_uri_not_base64": (_with(_set("buffers.0.uri", "data:application/octet-stream;base64,@@@@")),
                            "declares byteLength"),
    "image_uri_leaving_the_folder": (_with(lambda d: d.update(
        images=[{"uri": "../tex.png"}], textures=[{"source": 0}],
        materials=[{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]) or
        d["meshes"][0]["primitives"][0].update(material=0)), "image 0", "leaves the asset's folder"),
    "texture_of_100_megapixels": (_with(_huge_texture(10_000)), "image 0 is 10000x10000 pixels", "limit"),
    "texture_of_10_gigapixels": (_with(_huge_texture(100_000)), "image 0 declares more pixels than the limit"),
    # the .glb container
    "truncated_glb": (_glb(lambda b: b[:len(b) // 2]), "truncated .glb"),
    "glb_header_only": (_glb(lambda b: b[:7]), "truncated .glb", "12-byte header"),
    "glb_version_1": (_glb(lambda b: b[:4] + struct.pack("<I", 1) + b[8:]), "container version 1"),
    "glb_chunk_past_the_end": (_glb(lambda b: b[:12] + struct.pack("<I", 2 ** 31) + b[16:]), "chunk 0 needs"),
    "glb_first_chunk_binary": (_glb(lambda b: b[:16] + struct.pack("<I", 0x004E4942) + b[20:]),
                               "first chunk is not JSON"),
    "glb_without_binary_chunk": (_glb(_glb_without_bin), "no uri and the file has no binary chunk"),
    # the JSON
    "not_json": (_raw(b"{ not json"), "not valid glTF JSON"),
    "json_array": (_raw(b"[1, 2]"), "must be an object"),
    "json_not_utf8": (_raw(b"\xff\xfe\x00garbage"), "neither a .glb container nor UTF-8"),
    "json_nested_100000_deep": (_raw(b"[" * 100_000 + b"]" * 100_000), "deeper than 64 levels"),
    "json_extras_nested_200_deep": (_with(_set("extras", json.loads("[" * 200 + "]" * 200))), "deeper than 64"),
    "gltf_version_1": (_with(_set("asset.version", "1.0")), "version '1.0'"),
    "draco_required": (_with(_set("extensionsRequired", ["KHR_draco_mesh_compression"])), "KHR_draco_mesh"),
    "unknown_extension_required": (_with(_set("extensionsRequired", ["VENDOR_x"])), "needs the extension VENDOR_x"),
    # NaN and Infinity
    "nan_translation": (_with(_set("nodes.0.translation", [NAN, 0, 0])), "translation must hold 3 finite"),
    "infinite_matrix": (_with(_set("nodes.0.matrix", [INF] * 16)), "matrix must hold 16 finite"),
    "nan_position": (_with(lambda d: None, positions=((0, 0, 0), (NAN, 0, 0), (0, 1, 0))), "POSITION holds NaN"),
    "nan_key_time": (_with(lambda d: None, times=(0.0, NAN)), "key times must be finite"),
    "decreasing_key_times": (_with(lambda d: None, times=(1.0, 0.0)), "non-decreasing"),
    "nan_morph_weight": (_with(_set("meshes.0.weights", [NAN]), morph=True), "mesh 0: morph weight 0 is NaN"),
    "infinite_node_morph_weight": (_with(_set("nodes.0.weights", [INF]), morph=True), "node 0: morph weight 0"),
    "morph_weights_count": (_with(_set("meshes.0.weights", [0.5, 0.5]), morph=True), "2 morph weights for 1"),
    "huge_integer_weight": (_with(_set("meshes.0.weights", [10 ** 400]), morph=True), "malformed glTF"),
    # the node graph
    "node_its_own_child": (_with(_set("nodes.0.children", [0])), "node 0 lists itself as its own child"),
    "node_with_two_parents": (_with(_set("nodes", [{"mesh": 0, "children": [2]}, {"children": [2]}, {}])),
                              "node 2 has more than one parent"),
    "node_cycle_from_the_scene": (_with(_set("nodes", [{"mesh": 0, "children": [1]}, {"children": [0]}])),
                                  "node 0 is reached twice"),
    "node_cycle_outside_the_scene": (_with(_cycle_outside_scene), "lies on a cycle"),
    "child_out_of_range": (_with(_set("nodes.0.children", [7])), "node 0 child", "missing element"),
    "scene_out_of_range": (_with(_set("scene", 3)), "the default scene", "missing element"),
    "nodes_not_objects": (_with(_set("nodes", [5])), "malformed glTF document"),
    # skins
    "skin_out_of_range": (_with(_set("nodes.0.skin", 4), skin=True), "node 0 skin", "missing element"),
    "skin_without_joints": (_with(_set("skins.0.joints", []), skin=True), "skin 0 has no joints"),
    "skin_joint_node_out_of_range": (_with(_set("skins.0.joints", [9]), skin=True), "skin 0 joint"),
    "inverse_bind_matrices_not_mat4": (_with(_set("skins.0.inverseBindMatrices", 0), skin=True),
                                       "inverseBindMatrices must be 1 MAT4"),
    "vertex_joint_out_of_range": (_with(lambda d: None, skin=True, joints=(3, 0, 0, 0)), "joint 3 is out of range"),
    # animations
    "unknown_interpolation": (_with(_set("animations.0.samplers.0.interpolation", "BOUNCY")), "unknown interpolation"),
    "output_count_mismatch": (_with(_set("animations.0.samplers.0.output", 0)), "3 output values for 2 keys"),
    "sampler_out_of_range": (_with(_set("animations.0.channels.0.sampler", 7)), "missing element"),
}


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_refused_with_one_line(name, tmp_path):
  write, *fragments = REFUSED[name]
  folder = tmp_path / "asset"
  folder.mkdir()
  path = write(folder)
  began = time.process_time()  # CPU time: other load on the machine does not count
  with pytest.raises(UserError) as info:
    load_sequence(path)
  assert time.process_time() - began < 5.0, name
  message = str(info.value)
  assert info.value.path == str(path) and message.startswith(str(path)), message
  assert "\n" not in message, message
  for fragment in fragments:
    assert fragment in message, message


def test_the_asset_itself_loads(tmp_path):
  """The cases above start from files that load: each refusal is the mutation's doing."""
  for asset in ({}, {"morph": True}, {"skin": True}):
    doc, blob = _asset(**asset)
    seq = load_sequence(_write_gltf(tmp_path / "ok.gltf", doc, blob))
    assert seq.num_frames == 25 and seq.num_vertices == 3
  path = tmp_path / "ok.glb"
  path.write_bytes(_glb_bytes(*_asset()))
  assert load_sequence(path).num_frames == 25


def test_a_link_inside_the_folder_is_read(tmp_path):
  doc, blob = _asset()
  (tmp_path / "data.bin").write_bytes(blob)
  os.symlink(tmp_path / "data.bin", tmp_path / "link.bin")
  doc["buffers"][0]["uri"] = "link.bin"
  assert load_sequence(_write_gltf(tmp_path / "linked.gltf", doc, blob)).num_vertices == 3


def test_a_refused_link_is_never_opened(tmp_path):
  folder = tmp_path / "asset"
  folder.mkdir()
  path = _external("link.bin", _link_outside)(folder)
  opened = []
  hook_active = [True]

  def hook(event, args):
    if hook_active[0] and event == "open":
      opened.append(os.fspath(args[0]) if isinstance(args[0], (str, bytes, os.PathLike)) else args[0])
  sys.addaudithook(hook)
  try:
    with pytest.raises(UserError):
      load_sequence(path)
  finally:
    hook_active[0] = False
  assert not [p for p in opened if isinstance(p, str) and "outside.bin" in p], opened
  assert str(path) in opened


def test_one_frame_of_a_clip_of_1e9_seconds(tmp_path):
  """What needs one frame samples one: the mesh of `infer --mesh` loads whatever the clip's length."""
  doc, blob = _asset(times=(0.0, 1e9))
  path = _write_gltf(tmp_path / "long.gltf", doc, blob)
  began = time.perf_counter()
  verts, faces, _ = mesh_io.load_mesh(path)
  baked = gltf.read_gltf(path, max_frames=1)
  assert time.perf_counter() - began < 1.0
  np.testing.assert_allclose(verts, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
  assert baked.vertices_TxVx3.shape == (1, 3, 3) and faces.shape == (1, 3)
  # A window of the clip is within the limit.
  assert load_sequence(path, start=0.0, end=10.0).num_frames == 241


def test_frame_limit_is_the_documented_one(tmp_path):
  fps = 24.0
  last_ok = (limits.MAX_FRAMES - 1) / fps
  doc, blob = _asset(times=(0.0, 1.0))
  path = _write_gltf(tmp_path / "edge.gltf", doc, blob)
  assert gltf.read_gltf(path, fps=fps, end=last_ok, max_frames=2).times_T.size == 2
  with pytest.raises(UserError, match="100001 frames"):
    gltf.read_gltf(path, fps=fps, end=last_ok + 1 / fps)


def test_long_node_chain_is_linear(tmp_path):
  """A chain of 10,000 nodes: the hierarchy checks walk it once, not once per node."""
  doc, blob = _asset()
  n = 10_000
  doc["nodes"] = [{"children": [i + 1]} for i in range(n - 1)] + [{"mesh": 0}]
  doc["animations"][0]["channels"][0]["target"]["node"] = 0
  path = _write_gltf(tmp_path / "chain.gltf", doc, blob)
  began = time.process_time()  # CPU time: other load on the machine does not count
  seq = load_sequence(path)
  assert time.process_time() - began < 5.0
  np.testing.assert_allclose(seq.vertices[-1, 0], [1, 1, 1], atol=1e-6)  # the root's translation reaches the leaf

