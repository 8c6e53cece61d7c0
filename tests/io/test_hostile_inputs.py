"""Hostile and huge inputs other than glTF: meshes through trimesh, videos, frame and mask folders, prepared shards,
model bundles. Each is refused with one line naming the file before it can allocate what it declares; the budgets
of `blarm_jax.io.limits` are lowered where a real file past them would be too large for a test."""

from __future__ import annotations

import io
import json
import os
import struct
import zipfile
import zlib

import cv2
import numpy as np
import pytest

import infer_testing as it
from blarm_jax import model_io
from blarm_jax.data import pipeline
from blarm_jax.data.sequence import Sequence
from blarm_jax.errors import UserError
from blarm_jax.io import limits
from blarm_jax.io import mesh as mesh_io
from blarm_jax.io import video as video_io


def _png_declaring(width: int, height: int) -> bytes:
  """A small valid PNG stream whose header declares width x height pixels (a decompression bomb)."""
  def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
  ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
  return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 4096)) + chunk(b"IEND", b"")


def _frames_folder(folder, count: int, size: int = 8):
  folder.mkdir()
  for i in range(count):
    cv2.imwrite(str(folder / f"frame_{i:03d}.png"), np.full((size, size, 3), 40 * i % 255, np.uint8))
  return folder


# ------------------------------------------------------------------------------------------------------ meshes


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_ply_declaring_a_billion_vertices(tmp_path, fmt):
  path = tmp_path / "big.ply"
  path.write_text(f"ply\nformat {fmt} 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\n"
                  "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                  "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
  with pytest.raises(UserError, match="declares 1000000000 vertex elements") as info:
    mesh_io.load_mesh(path)
  assert info.value.path == str(path)


def test_ply_whose_header_fits_loads(tmp_path):
  path = tmp_path / "ok.ply"
  path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                  "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
  verts, faces, _ = mesh_io.load_mesh(path)
  assert verts.shape == (3, 3) and faces.tolist() == [[0, 1, 2]]


def test_mesh_file_past_the_size_limit(tmp_path, monkeypatch):
  path = it.write_obj(str(tmp_path / "box.obj"), *it.box_mesh())
  monkeypatch.setattr(limits, "MAX_MESH_BYTES", 1000)
  with pytest.raises(UserError, match="more than the limit of 1000 for a mesh"):
    mesh_io.load_mesh(path)


# ------------------------------------------------------------------------------------------------------ videos


def test_image_frame_declaring_ten_gigapixels(tmp_path):
  folder = tmp_path / "frames"
  folder.mkdir()
  (folder / "frame_0.png").write_bytes(_png_declaring(100_000, 100_000))
  with pytest.raises(UserError, match="more pixels than the limit") as info:
    video_io.read_video(folder)
  assert info.value.path == str(folder / "frame_0.png")
  with pytest.raises(UserError, match="more pixels than the limit"):
    video_io.read_masks(folder)


def test_image_frame_past_the_pixel_limit(tmp_path):
  path = tmp_path / "wide.png"
  path.write_bytes(_png_declaring(20_000, 4_000))
  with pytest.raises(UserError, match="20000x4000 pixels, more than the limit"):
    video_io.read_video(path)


@pytest.mark.parametrize("kind", ["frame folder", "video file"])
def test_frame_and_byte_limits(tmp_path, monkeypatch, kind):
  """Reading stops with one line once the frames pass `MAX_FRAMES` or their decoded bytes `MAX_VIDEO_BYTES`."""
  if kind == "frame folder":
    path, height, width = str(_frames_folder(tmp_path / "frames", 5)), 8, 8
    too_many, too_large = "5 frames, more than the limit of 4", "decodes to more than 576 bytes after 3 frames"
  else:
    path, height, width = str(tmp_path / "v.mp4"), 32, 48
    video_io.write_mp4(path, it.synthetic_frames(5, height, width), 24.0)
    too_many, too_large = "more than 4 frames", "decodes to more than 13824 bytes after 3 frames"
  assert video_io.read_video(path)[0].shape == (5, height, width, 3)
  monkeypatch.setattr(limits, "MAX_FRAMES", 4)
  for read in (video_io.read_video, video_io.read_masks):
    with pytest.raises(UserError, match=too_many) as info:
      read(path)
    assert info.value.path == path
  assert video_io.read_video(path, max_frames=4)[0].shape[0] == 4
  monkeypatch.setattr(limits, "MAX_FRAMES", 100)
  monkeypatch.setattr(limits, "MAX_VIDEO_BYTES", 3 * height * width * 3)
  with pytest.raises(UserError, match=too_large):
    video_io.read_video(path)


def test_video_past_the_pixel_limit(tmp_path, monkeypatch):
  path = str(tmp_path / "v.mp4")
  video_io.write_mp4(path, it.synthetic_frames(2, 32, 48), 24.0)
  monkeypatch.setattr(limits, "MAX_IMAGE_PIXELS", 32 * 48 - 1)
  with pytest.raises(UserError, match="the video is 48x32 pixels, more than the limit") as info:
    video_io.read_video(path)
  assert info.value.path == path


# ------------------------------------------------------------------------------------------------------ shards


def _record_with_header(shape: tuple[int, ...]) -> bytes:
  """An .npz record whose one array declares `shape` of float32 but holds 16 bytes."""
  header = {"descr": "<f4", "fortran_order": False, "shape": shape}
  buf = io.BytesIO()
  np.lib.format.write_array_header_1_0(buf, header)
  buf.write(b"\0" * 16)
  out = io.BytesIO()
  with zipfile.ZipFile(out, "w") as archive:
    archive.writestr("points.npy", buf.getvalue())
  return out.getvalue()


def test_prepared_record_declaring_a_terabyte():
  assert pipeline.decode_example(_record_with_header((4,)))["points"].shape == (4,)
  with pytest.raises(UserError, match=r"array points.npy declares shape \(1000000000000,\)"):
    pipeline.decode_example(_record_with_header((10 ** 12,)))
  with pytest.raises(UserError, match="not a readable prepared example"):
    pipeline.decode_example(b"PK\x03\x04 truncated")


def test_sequence_npz_declaring_a_terabyte(tmp_path):
  good = tmp_path / "good.npz"
  Sequence(vertices=np.zeros((2, 3, 3), np.float32), faces=np.array([[0, 1, 2]], np.int32)).save_npz(good)
  assert Sequence.load_npz(good).num_frames == 2
  bomb = tmp_path / "bomb.npz"
  with zipfile.ZipFile(good) as src, zipfile.ZipFile(bomb, "w") as dst:
    for name in src.namelist():
      if name != "vertices.npy":
        dst.writestr(name, src.read(name))
    dst.writestr("vertices.npy", zipfile.ZipFile(io.BytesIO(_record_with_header((10 ** 6, 10 ** 6, 3)))).read(
        "points.npy"))
  with pytest.raises(UserError, match=r"bomb.npz: not a readable sequence .npz \(array vertices.npy declares"):
    Sequence.load_npz(bomb)


def test_manifest_nested_too_deep(tmp_path):
  (tmp_path / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
  with pytest.raises(UserError, match="deeper than 64 levels") as info:
    pipeline.read_manifest(tmp_path)
  assert info.value.path == str(tmp_path / "manifest.json")
  (tmp_path / "manifest.json").write_text("[1]")
  with pytest.raises(UserError, match="not a JSON object"):
    pipeline.read_manifest(tmp_path)


# ------------------------------------------------------------------------------------------------------ bundles


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
  return it.make_tiny_bundle(str(tmp_path_factory.mktemp("bundle") / "bundle"))


def _copy_bundle(src: str, dst) -> str:
  dst.mkdir()
  for name in ("config.json", "params.msgpack"):
    (dst / name).write_bytes(open(os.path.join(src, name), "rb").read())
  return str(dst)


def test_bundle_config_nested_too_deep(bundle, tmp_path):
  folder = _copy_bundle(bundle, tmp_path / "deep")
  with open(os.path.join(folder, "config.json"), "w") as f:
    f.write('{"system": ' + "[" * 100_000 + "]" * 100_000 + "}")
  with pytest.raises(UserError, match="model config nests objects or arrays deeper"):
    model_io.load_model(folder)


def test_bundle_params_far_larger_than_the_config_needs(bundle, tmp_path):
  model_io.load_model(bundle)  # the bundle itself loads
  folder = _copy_bundle(bundle, tmp_path / "big")
  params = os.path.join(folder, "params.msgpack")
  needed = os.path.getsize(params)
  with open(params, "ab") as f:
    f.truncate(3 * needed + (2 << 20))  # sparse: no disk is used
  with pytest.raises(UserError, match="the config's parameters need about") as info:
    model_io.load_model(folder)
  assert info.value.path == params
  with open(os.path.join(folder, "config.json")) as f:
    meta = json.load(f)
  assert isinstance(meta, dict)


# ------------------------------------------------------------------------------------------------------ the CLI


def test_infer_refuses_a_hostile_mesh_with_one_line(bundle, tmp_path):
  """The accessor that asked for 24 GiB: `infer --mesh` exits 2 with one error line naming it."""
  doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
         "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
         "accessors": [{"componentType": 5126, "count": 2 ** 31, "type": "VEC3"}]}
  mesh = tmp_path / "zeros.gltf"
  mesh.write_text(json.dumps(doc))
  video = str(tmp_path / "v.mp4")
  video_io.write_mp4(video, it.synthetic_frames(2, 32, 32), 24.0)
  out = tmp_path / "out"
  result = it.run_cli("--mesh", str(mesh), "--video", video, "--out", str(out), "--checkpoint", bundle,
                      "--formats", "npz")
  assert result.returncode == 2, result.stderr
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith(f"error: {mesh}: accessor 0 has no bufferView"), result.stderr
  assert not out.exists()
