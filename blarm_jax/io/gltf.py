"""Animated glTF 2.0 import: node animation, skins and morph targets, baked into one fixed-topology mesh over time.

`read_gltf(path)` evaluates a file the way the glTF 2.0 specification defines it and returns an `AnimatedMesh`
(plain numpy arrays); `blarm_jax.data.sequence.load_sequence(path)` wraps that into the project's `Sequence`.

One module for one specification, above ~500 lines on purpose: the document view, the accessors and the evaluation
of the scene share one set of checks and one error style, and none of its parts is used without the others.

The JSON is read with the standard library into light attribute views (`_View`): they keep every member of the
document (node weights included), cost milliseconds even for files with hundreds of accessors, and let every
access be checked here.

What is read:
- .glb (binary chunk) and .gltf with data: URIs or external files next to it. URIs that leave the asset's folder
  (`../`, absolute paths, other schemes, links that resolve outside it) are refused.
- The node hierarchy of the default scene (TRS or matrix), every mesh instance and primitive in scene order
  (depth first, a node's primitives before its children). Triangles, strips and fans are kept (strips and fans
  become triangles); points and lines are skipped.
- Animation channels for translation, rotation, scale and morph weights; LINEAR (slerp on the shortest path for
  rotations), STEP and CUBICSPLINE (Hermite with tangents scaled by the key interval), clamped outside the keys;
  rotations are normalized.
- Skins: inverse bind matrices, every JOINTS_n/WEIGHTS_n set (weights renormalized to sum 1, as renderers do for
  malformed assets); the skinned mesh node's own transform is ignored, as the specification says.
- Morph targets (POSITION deltas) with the mesh's default weights, the node's weights or the animated weights.
- Accessors of every component type, normalized integers, byteStride, sparse storage, matrix column padding; every
  access is checked against its bufferView and buffer.
- Appearance: vertex colors are COLOR_0 (white where a primitive has none) times the material's base color factor;
  they are given when some primitive has COLOR_0, or when there is no texture and some primitive has a material.
  The first base-color texture (decoded with OpenCV, RGB) comes with the TEXCOORD_n set it names; with several
  textured materials the first is kept and a note says so. UVs keep the glTF convention: (0, 0) is the top-left
  corner of the image, v grows downwards (row = v * height).
- What is skipped or not applied (lines, points, unsupported images, instancing, texture transforms) is listed in
  `AnimatedMesh.notes`; `load_sequence` turns each note into a warning.

Time sampling (`fps=None`): a clip whose keys all lie on one regular grid of at least 24 keys per second is sampled
at its key rate, so frames land on the keys; any other clip at 24 frames per second. The default range is the
clip's [first key, last key] over all its samplers, both ends included. A file without animations gives one frame:
the rest pose.

Hostile files: every size the file states is checked against the bytes that back it before anything is allocated;
what nothing backs (an accessor without a bufferView, the frame count of a clip's time span, mesh instances, morph
targets, joints and channels multiplied by frames) is bounded by the budgets of `blarm_jax.io.limits`
(`MAX_ZERO_ACCESSOR_VALUES`, `MAX_FRAMES`, `MAX_BAKE_VALUES`, `MAX_JSON_DEPTH`), and a file past one is refused
with one line naming the element. `read_gltf(..., max_frames=1)` samples only the first frame, whatever the clip's
length.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import re
import struct
import urllib.parse
from typing import Any, Iterable

import numpy as np
import scipy.sparse

from blarm_jax.errors import UserError
from blarm_jax.geometry import normalize_quaternions, quaternion_to_rotation
from blarm_jax.io import limits

DEFAULT_FPS = 24.0

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942

_COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
# Element shapes; matrices are (columns, rows) as stored (column-major).
_TYPE_SHAPES = {"SCALAR": (1,), "VEC2": (2,), "VEC3": (3,), "VEC4": (4,),
                "MAT2": (2, 2), "MAT3": (3, 3), "MAT4": (4, 4)}

_TRIANGLES, _TRIANGLE_STRIP, _TRIANGLE_FAN = 4, 5, 6
_UNSUPPORTED_EXTENSIONS = ("KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression")
_HARMLESS_REQUIRED_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_punctual")
# Budget of float64 elements for one chunk of per-vertex skinning matrices (frames x vertices x 12).
_SKIN_CHUNK_ELEMENTS = 1 << 23


@dataclasses.dataclass(frozen=True)
class Clip:
  """One animation of a file: its index, name, time range in seconds and key rate.

  `key_rate` is keys per second when every sampler's keys lie on one regular grid, else None.
  """

  index: int
  name: str
  start: float
  end: float
  key_rate: float | None

  @property
  def duration(self) -> float:
    return self.end - self.start


@dataclasses.dataclass(frozen=True)
class PrimitiveRange:
  """Where one primitive of one mesh instance sits in the merged vertex array."""

  node: int
  mesh: int
  primitive: int
  start: int
  count: int


@dataclasses.dataclass
class AnimatedMesh:
  """A glTF scene baked to world-space vertex positions at `times_T` (seconds)."""

  vertices_TxVx3: np.ndarray
  faces_Fx3: np.ndarray
  times_T: np.ndarray
  fps: float
  name: str
  clip: Clip | None
  primitives: list[PrimitiveRange]
  vertex_colors: np.ndarray | None = None
  uv: np.ndarray | None = None
  texture: np.ndarray | None = None
  notes: list[str] = dataclasses.field(default_factory=list)


def list_clips(path: str | os.PathLike) -> list[Clip]:
  """The animations of a glTF file, in file order."""
  doc = _open(path)
  return _checked(doc.path, lambda: [doc.clip_info(i) for i in range(len(doc.gltf.animations or []))])


def read_gltf(
    path: str | os.PathLike,
    clip: int | str | None = None,
    fps: float | None = None,
    start: float | None = None,
    end: float | None = None,
    times: Iterable[float] | None = None,
    max_frames: int | None = None,
) -> AnimatedMesh:
  """Evaluates a glTF file over time.

  Args:
    path: a .glb or .gltf file.
    clip: animation index or name (default: the first animation).
    fps: frames per second (default: see the module docstring).
    start, end: time range in seconds (default: the clip's first and last key).
    times: explicit sample times in seconds; overrides fps, start and end.
    max_frames: keep only the first frames of the sampled range.
  """
  doc = _open(path)
  explicit_T = None
  if times is not None:
    explicit_T = np.asarray(list(times), dtype=np.float64).reshape(-1)
    if explicit_T.size == 0 or not np.all(np.isfinite(explicit_T)):
      raise UserError("sample times must be a non-empty list of finite numbers", doc.path)
  if max_frames is not None and max_frames < 1:
    raise UserError(f"max_frames must be at least 1, got {max_frames}", doc.path)

  def run() -> AnimatedMesh:
    chosen = doc.choose_clip(clip)
    if explicit_T is None:
      times_T, rate = _frame_times(doc, chosen, fps, start, end, max_frames=max_frames)
    else:
      times_T, rate = explicit_T, _frame_times(doc, None, fps, None, None)[1]
    return _bake(doc, chosen, times_T[:max_frames], rate)

  return _checked(doc.path, run)


# ----------------------------------------------------------------------------------------------------------------
# The document: container parsing, buffers, accessors.


class _Document:
  """A parsed glTF file with checked access to its buffers and accessors."""

  def __init__(self, path: str | os.PathLike):
    self.path = os.fspath(path)
    self.folder = os.path.dirname(os.path.abspath(self.path))
    if not os.path.isfile(self.path):
      raise UserError("no such file", self.path)
    with open(self.path, "rb") as f:
      data = f.read()
    self.bin_chunk: bytes | None = None
    self.is_glb = data[:4] == _GLB_MAGIC
    text = self._split_glb(data) if self.is_glb else self._decode_text(data)
    raw = limits.parse_json(text, self.path, "glTF JSON")
    if not isinstance(raw, dict):
      raise UserError("glTF JSON must be an object", self.path)
    self.gltf = _View(raw)
    version = str(getattr(self.gltf.asset, "version", "") or "")
    if not version.startswith("2."):
      raise UserError(f"glTF version '{version}' is not supported (only 2.x)", self.path)
    self._buffers: dict[int, bytes] = {}
    self._accessors: dict[int, np.ndarray] = {}
    self.notes: list[str] = []
    self._check_extensions()

  def _split_glb(self, data: bytes) -> str:
    if len(data) < 12:
      raise UserError(f"truncated .glb: {len(data)} bytes, shorter than the 12-byte header", self.path)
    _, version, length = struct.unpack("<4sII", data[:12])
    if version != 2:
      raise UserError(f"binary glTF container version {version} is not supported (only 2)", self.path)
    if length > len(data):
      raise UserError(f"truncated .glb: the header says {length} bytes, the file has {len(data)}", self.path)
    chunks, offset = [], 12
    while offset < length:
      if offset + 8 > length:
        raise UserError(f"truncated .glb: chunk {len(chunks)} header ends past the file's {length} bytes", self.path)
      chunk_length, chunk_type = struct.unpack("<II", data[offset:offset + 8])
      if offset + 8 + chunk_length > length:
        raise UserError(
            f"truncated .glb: chunk {len(chunks)} needs {chunk_length} bytes at offset {offset + 8}, "
            f"the file has {length}", self.path)
      chunks.append((chunk_type, data[offset + 8:offset + 8 + chunk_length]))
      offset += 8 + chunk_length
    if not chunks or chunks[0][0] != _CHUNK_JSON:
      raise UserError("malformed .glb: the first chunk is not JSON", self.path)
    if len(chunks) > 1 and chunks[1][0] == _CHUNK_BIN:
      self.bin_chunk = chunks[1][1]
    return self._decode_text(chunks[0][1])

  def _decode_text(self, data: bytes) -> str:
    try:
      return data.decode("utf-8-sig")
    except UnicodeDecodeError:
      raise UserError("not a glTF file (neither a .glb container nor UTF-8 JSON)", self.path) from None

  def _check_extensions(self) -> None:
    for name in self.gltf.extensionsRequired or []:
      if name in _UNSUPPORTED_EXTENSIONS:
        raise UserError(f"needs the compression extension {name}, which this reader does not support", self.path)
      if name != "KHR_mesh_quantization" and not name.startswith(_HARMLESS_REQUIRED_PREFIXES):
        raise UserError(f"needs the extension {name}, which this reader does not support", self.path)
    used = set(self.gltf.extensionsUsed or [])
    if "EXT_mesh_gpu_instancing" in used:
      self.notes.append("EXT_mesh_gpu_instancing is not applied: each instanced mesh appears once")
    if "KHR_texture_transform" in used:
      self.notes.append("KHR_texture_transform is not applied to the uvs")

  # --- checked element access ---

  def item(self, items: list | None, index: Any, what: str) -> Any:
    """`items[index]`, or a UserError naming the missing element."""
    items = items or []
    if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(items):
      raise UserError(f"{what} refers to a missing element (index {index!r}, the file has {len(items)})", self.path)
    return items[index]

  # --- buffers ---

  def resolve_uri(self, uri: str, what: str) -> str:
    """The local file a relative URI names, refusing anything outside the asset's folder."""
    if re.match(r"^[A-Za-z][A-Za-z0-9+.\-]*:", uri):
      raise UserError(f"{what} has URI '{uri[:80]}', which is not a relative path inside the asset's folder", self.path)
    rel = urllib.parse.unquote(uri)
    if rel.startswith(("/", "\\")) or os.path.isabs(rel):
      raise UserError(f"{what} has the absolute URI '{uri}'; only paths inside the asset's folder are read", self.path)
    if "\0" in rel:
      raise UserError(f"{what} has a URI with a NUL character", self.path)
    norm = os.path.normpath(rel.replace("\\", "/"))
    if norm == ".." or norm.startswith(".." + os.sep) or norm.startswith("../"):
      raise UserError(f"{what} has URI '{uri}', which leaves the asset's folder", self.path)
    file = os.path.join(self.folder, norm)
    # Where the path lands after every link is followed must still be inside the folder.
    folder_real = os.path.realpath(self.folder)
    if os.path.commonpath([os.path.realpath(file), folder_real]) != folder_real:
      raise UserError(f"{what} has URI '{uri[:80]}', which resolves (through a link) outside the asset's folder",
                      self.path)
    return file

  def uri_bytes(self, uri: str, what: str, max_bytes: int | None = None) -> bytes:
    """The bytes a URI names (at most `max_bytes + 1` of an external file: enough to tell it holds more)."""
    if uri.startswith("data:"):
      header, sep, payload = uri.partition(",")
      if not sep:
        raise UserError(f"{what} has a malformed data: URI (no comma)", self.path)
      try:
        if header.endswith(";base64"):
          return base64.b64decode(payload, validate=False)
        return urllib.parse.unquote_to_bytes(payload)
      except ValueError as e:
        raise UserError(f"{what} has a data: URI that does not decode ({e})", self.path) from None
    file = self.resolve_uri(uri, what)
    if not os.path.isfile(file):
      raise UserError(f"{what} refers to '{uri}', which does not exist next to the file", self.path)
    with open(file, "rb") as f:
      if max_bytes is None:
        return f.read()
      # A declared length far past the file's own must not size the read.
      return f.read(min(max_bytes, os.fstat(f.fileno()).st_size) + 1)

  def buffer(self, index: int, what: str) -> bytes:
    if index in self._buffers:
      return self._buffers[index]
    buf = self.item(self.gltf.buffers, index, what)
    label = f"buffer {index}"
    declared = buf.byteLength
    if not isinstance(declared, int) or declared < 0:
      raise UserError(f"{label} has an invalid byteLength {declared!r}", self.path)
    if buf.uri is None:
      if not self.is_glb or index != 0 or self.bin_chunk is None:
        raise UserError(f"{label} has no uri and the file has no binary chunk to hold it", self.path)
      data = self.bin_chunk
    else:
      data = self.uri_bytes(buf.uri, label, max_bytes=declared)
    if len(data) < declared:
      raise UserError(f"{label} holds {len(data)} bytes but declares byteLength {declared}", self.path)
    self._buffers[index] = data[:declared]
    return self._buffers[index]

  def buffer_view(self, index: int, what: str) -> tuple[memoryview, int | None]:
    """The bytes of a bufferView (bounds checked) and its byteStride."""
    view = self.item(self.gltf.bufferViews, index, what)
    label = f"bufferView {index}"
    data = self.buffer(view.buffer, label)
    offset, length = view.byteOffset or 0, view.byteLength
    if not isinstance(length, int) or length < 0 or not isinstance(offset, int) or offset < 0:
      raise UserError(f"{label} has invalid byteOffset/byteLength ({offset!r}, {length!r})", self.path)
    if offset + length > len(data):
      raise UserError(
          f"{label} spans bytes [{offset}, {offset + length}) of buffer {view.buffer}, which has {len(data)}",
          self.path)
    return memoryview(data)[offset:offset + length], view.byteStride

  # --- accessors ---

  def accessor(self, index: int, what: str) -> np.ndarray:
    """An accessor's elements: float64 for floats and normalized integers, int64 otherwise.

    Shapes: (count, n) for SCALAR/VECn, (count, rows, columns) for matrices.
    """
    if isinstance(index, int) and index in self._accessors:
      return self._accessors[index]
    acc = self.item(self.gltf.accessors, index, what)
    label = f"accessor {index}"
    dtype = _COMPONENT_DTYPES.get(acc.componentType) if isinstance(acc.componentType, int) else None
    if dtype is None:
      raise UserError(f"{label} has unknown componentType {acc.componentType!r}", self.path)
    shape = _TYPE_SHAPES.get(acc.type) if isinstance(acc.type, str) else None
    if shape is None:
      raise UserError(f"{label} has unknown type {acc.type!r}", self.path)
    count = acc.count
    if not isinstance(count, int) or count < 0:
      raise UserError(f"{label} has an invalid count {count!r}", self.path)
    if acc.bufferView is None:
      # Nothing in the file backs these zeros (sparse values may overwrite some): a budget bounds them.
      numbers = count * int(np.prod(shape))
      if numbers > limits.MAX_ZERO_ACCESSOR_VALUES:
        raise UserError(f"{label} has no bufferView and count {count}: {numbers} zeros are more than the limit of "
                        f"{limits.MAX_ZERO_ACCESSOR_VALUES}", self.path)
      values = np.zeros((count,) + shape, dtype)
    else:
      view, stride = self.buffer_view(acc.bufferView, label)
      values = self._read_elements(view, acc.byteOffset or 0, count, stride, dtype, shape, label)
    if acc.sparse is not None and (acc.sparse.count or 0) > 0:
      values = self._apply_sparse(acc, values, dtype, shape, label)
    out = _to_numbers(values, dtype, bool(acc.normalized))
    if len(shape) == 2:
      out = np.swapaxes(out, 1, 2)  # stored column-major: (count, cols, rows) -> (count, rows, cols)
    else:
      out = out.reshape(count, shape[0])
    self._accessors[index] = out
    return out

  def _read_elements(self, view: memoryview, offset: int, count: int, stride: int | None, dtype: np.dtype,
                     shape: tuple[int, ...], label: str) -> np.ndarray:
    size = dtype.itemsize
    if len(shape) == 2:
      # Matrix columns start on 4-byte boundaries (MAT2 of bytes, MAT3 of bytes or shorts are padded).
      column_stride = -(-shape[1] * size // 4) * 4
      element = column_stride * shape[0]
      strides_tail, element_shape = (column_stride, size), shape
    else:
      element = shape[0] * size
      strides_tail, element_shape = (size,), shape
    stride = stride or element
    if stride < element:
      raise UserError(f"{label}: byteStride {stride} is smaller than one element ({element} bytes)", self.path)
    if offset < 0 or offset % size:
      raise UserError(f"{label}: byteOffset {offset} is not a multiple of the component size {size}", self.path)
    if count == 0:
      return np.zeros((0,) + element_shape, dtype)
    needed = offset + stride * (count - 1) + element
    if needed > len(view):
      raise UserError(
          f"{label} needs {needed} bytes of its bufferView ({count} elements, stride {stride}, offset {offset}), "
          f"which has {len(view)}", self.path)
    arr = np.ndarray((count,) + element_shape, dtype=dtype, buffer=view, offset=offset,
                     strides=(stride,) + strides_tail)
    return arr.copy()

  def _apply_sparse(self, acc: Any, values: np.ndarray, dtype: np.dtype, shape: tuple[int, ...],
                    label: str) -> np.ndarray:
    sparse = acc.sparse
    n = sparse.count
    if not isinstance(n, int) or n < 0 or n > acc.count:
      raise UserError(f"{label}: sparse count {n!r} is invalid for {acc.count} elements", self.path)
    if sparse.indices.componentType not in (5121, 5123, 5125):
      raise UserError(f"{label}: sparse indices must be unsigned integers", self.path)
    idx_dtype = _COMPONENT_DTYPES[sparse.indices.componentType]
    idx_view, _ = self.buffer_view(sparse.indices.bufferView, f"{label} sparse indices")
    indices = self._read_elements(idx_view, sparse.indices.byteOffset or 0, n, None, idx_dtype, (1,),
                                  f"{label} sparse indices").reshape(n).astype(np.int64)
    if n and indices.max() >= acc.count:
      raise UserError(f"{label}: sparse index {int(indices.max())} is out of range for {acc.count} elements",
                      self.path)
    val_view, _ = self.buffer_view(sparse.values.bufferView, f"{label} sparse values")
    sparse_values = self._read_elements(val_view, sparse.values.byteOffset or 0, n, None, dtype, shape,
                                        f"{label} sparse values")
    values = values.copy()
    values[indices] = sparse_values
    return values

  def float_accessor(self, index: int, what: str, widths: tuple[int, ...]) -> np.ndarray:
    values = self.accessor(index, what)
    if values.ndim != 2 or values.shape[1] not in widths:
      raise UserError(f"{what}: accessor {index} has type {self.gltf.accessors[index].type}, expected "
                      f"{' or '.join(_type_name(w) for w in widths)}", self.path)
    return values.astype(np.float64, copy=False)

  # --- animations ---

  def clip_info(self, index: int) -> Clip:
    anim = self.gltf.animations[index]
    name = anim.name or f"animation_{index}"
    key_times = [self.key_times(anim, index, s) for s in range(len(anim.samplers or []))]
    key_times = [t for t in key_times if t.size]
    if not key_times:
      return Clip(index, name, 0.0, 0.0, None)
    start = float(min(t[0] for t in key_times))
    end = float(max(t[-1] for t in key_times))
    return Clip(index, name, start, end, _regular_rate(np.concatenate(key_times)))

  def key_times(self, anim: Any, anim_index: int, sampler_index: int) -> np.ndarray:
    what = f"animation {anim_index} sampler {sampler_index}"
    sampler = self.item(anim.samplers, sampler_index, f"animation {anim_index} channel")
    times = self.float_accessor(sampler.input, f"{what} input", (1,)).reshape(-1)
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
      raise UserError(f"{what}: key times must be finite and non-decreasing", self.path)
    return times

  def choose_clip(self, clip: int | str | None) -> Clip | None:
    animations = self.gltf.animations or []
    if not animations:
      if clip is not None:
        raise UserError(f"clip {clip!r} requested, but the file has no animations", self.path)
      return None
    if clip is None:
      return self.clip_info(0)
    if isinstance(clip, str):
      names = [a.name or f"animation_{i}" for i, a in enumerate(animations)]
      if clip in names:
        return self.clip_info(names.index(clip))
      if not clip.isdigit():
        raise UserError(f"no animation named '{clip}' (the file has: {', '.join(names)})", self.path)
      clip = int(clip)
    if not 0 <= clip < len(animations):
      raise UserError(f"animation index {clip} is out of range (the file has {len(animations)})", self.path)
    return self.clip_info(clip)


class _View:
  """Attribute access to a JSON object: `view.byteOffset`; a missing member reads as None."""

  __slots__ = ("_data", "_cache")

  def __init__(self, data: dict):
    self._data = data
    self._cache: dict[str, Any] = {}

  def __getattr__(self, name: str) -> Any:
    if name.startswith("__"):
      raise AttributeError(name)
    try:
      return self._cache[name]
    except KeyError:
      value = self._cache[name] = _wrap(self._data.get(name))
      return value

  def get(self, name: str, default: Any = None) -> Any:
    return _wrap(self._data.get(name, default))

  def __bool__(self) -> bool:
    return bool(self._data)


def _wrap(value: Any) -> Any:
  if isinstance(value, dict):
    return _View(value)
  if isinstance(value, list):
    return [_wrap(v) for v in value]
  return value


def _checked(path: str, fn: Any) -> Any:
  """Runs `fn`; members of the wrong JSON type (a string for a count, ...) become one clear UserError."""
  try:
    return fn()
  except (TypeError, ValueError, AttributeError, IndexError, KeyError, OverflowError) as e:
    raise UserError(f"malformed glTF document ({type(e).__name__}: {e})", path) from None


def _open(path: str | os.PathLike) -> _Document:
  return _checked(os.fspath(path), lambda: _Document(path))


def _type_name(width: int) -> str:
  return "SCALAR" if width == 1 else f"VEC{width}"


def _to_numbers(values: np.ndarray, dtype: np.dtype, normalized: bool) -> np.ndarray:
  if dtype.kind == "f":
    return values.astype(np.float64)
  if not normalized:
    return values.astype(np.int64)
  scale = float(np.iinfo(dtype).max)
  out = values.astype(np.float64) / scale
  return np.maximum(out, -1.0) if dtype.kind == "i" else out


def _regular_rate(times: np.ndarray) -> float | None:
  """Keys per second when the distinct key times form one regular grid (at least two intervals)."""
  t = np.unique(times)
  if t.size < 3:
    return None
  gaps = np.diff(t)
  # Float32 key times and float rounding: merge near-duplicates, then ask for equal gaps.
  step = float(np.median(gaps))
  if step <= 0:
    return None
  tolerance = 1e-3 * step + 1e-6
  t = t[np.concatenate([[True], gaps > tolerance])]
  gaps = np.diff(t)
  if gaps.size < 2:
    return None
  step = float(np.median(gaps))
  if np.max(np.abs(gaps - step)) > tolerance:
    return None
  rate = 1.0 / step
  # Keys stored in float32 put a 30 fps grid at 30.00003 fps; snap to the whole number they stand for.
  return float(round(rate)) if abs(rate - round(rate)) < 1e-4 * rate else rate


def _frame_times(doc: _Document, clip: Clip | None, fps: float | None, start: float | None,
                 end: float | None, max_frames: int | None = None) -> tuple[np.ndarray, float]:
  """The sample times of a clip (the first `max_frames` of them), within `limits.MAX_FRAMES`."""
  if fps is not None and not (np.isfinite(fps) and fps > 0):
    raise UserError(f"fps must be a positive number, got {fps}", doc.path)
  if clip is None:
    return np.zeros(1), float(fps or DEFAULT_FPS)
  if fps is None:
    fps = clip.key_rate if clip.key_rate is not None and clip.key_rate >= DEFAULT_FPS - 1e-6 else DEFAULT_FPS
  start = clip.start if start is None else float(start)
  end = clip.end if end is None else float(end)
  if not (np.isfinite(start) and np.isfinite(end)) or end < start:
    raise UserError(f"time range [{start}, {end}] is empty or not finite", doc.path)
  # The small slack keeps a last key stored in float32 from falling just short of the grid.
  frames = np.floor((end - start) * fps + 1e-3) + 1
  if max_frames is not None:
    frames = min(frames, max_frames)
  if not frames <= limits.MAX_FRAMES:
    raise UserError(
        f"animation {clip.index} '{clip.name}': [{start:g}, {end:g}] s at {fps:g} fps is "
        f"{int(frames) if frames < 1e15 else f'{frames:.3g}'} frames, more "
        f"than the limit of {limits.MAX_FRAMES}; choose a shorter range (start, end) or a lower fps", doc.path)
  return start + np.arange(int(frames), dtype=np.float64) / fps, float(fps)


# ----------------------------------------------------------------------------------------------------------------
# Quaternions and transforms (x, y, z, w order, as glTF stores them).


def _slerp(q0_Nx4: np.ndarray, q1_Nx4: np.ndarray, u_N: np.ndarray) -> np.ndarray:
  """Shortest-path spherical interpolation of unit quaternions, normalized."""
  dot = np.sum(q0_Nx4 * q1_Nx4, axis=-1)
  q1_Nx4 = np.where((dot < 0)[:, None], -q1_Nx4, q1_Nx4)
  dot = np.abs(dot)
  theta = np.arccos(np.clip(dot, -1.0, 1.0))
  sin_theta = np.sin(theta)
  near = sin_theta < 1e-6  # nearly equal keys: the linear blend is exact to first order and avoids 0/0
  safe = np.where(near, 1.0, sin_theta)
  a = np.where(near, 1.0 - u_N, np.sin((1.0 - u_N) * theta) / safe)
  b = np.where(near, u_N, np.sin(u_N * theta) / safe)
  return normalize_quaternions(a[:, None] * q0_Nx4 + b[:, None] * q1_Nx4)


def _matrix_to_quat(r_3x3: np.ndarray) -> np.ndarray:
  """A unit quaternion of a node matrix's rotation part, branching as three.js's `setFromRotationMatrix` does.

  Not `geometry.rotation_to_quaternion`, whose branch is the largest of the trace and the diagonal terms: where a
  positive trace is not the largest, a rotation changes only in rounding, but a node matrix may hold a shear (its
  columns over their scales are then not orthogonal), and there the two branches give different rotations. This
  one is what three.js reads.
  """
  m = r_3x3
  trace = m[0, 0] + m[1, 1] + m[2, 2]
  if trace > 0:
    s = 2.0 * np.sqrt(trace + 1.0)
    q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
  elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
    s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
    q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
  elif m[1, 1] > m[2, 2]:
    s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
    q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
  else:
    s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
    q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
  return normalize_quaternions(np.array(q)[None])[0]


def _trs_matrices(t_Nx3: np.ndarray, q_Nx4: np.ndarray, s_Nx3: np.ndarray) -> np.ndarray:
  n = max(len(t_Nx3), len(q_Nx4), len(s_Nx3))
  m = np.zeros((n, 4, 4))
  m[:, :3, :3] = quaternion_to_rotation(q_Nx4) * s_Nx3[:, None, :]
  m[:, :3, 3] = t_Nx3
  m[:, 3, 3] = 1.0
  return m


# ----------------------------------------------------------------------------------------------------------------
# Sampler evaluation.


def _evaluate_sampler(times_K: np.ndarray, values_KxC: np.ndarray, interpolation: str, at_T: np.ndarray,
                      rotation: bool) -> np.ndarray:
  """Values of one sampler at `at_T`: (T, C). Cubic spline values arrive as (3K, C) triplets."""
  k_count = times_K.size
  if interpolation == "CUBICSPLINE":
    in_tan, val, out_tan = values_KxC[0::3], values_KxC[1::3], values_KxC[2::3]
  else:
    val = values_KxC
  if rotation:
    val = normalize_quaternions(val)
  if k_count == 1:
    return np.repeat(val[:1], at_T.size, axis=0)
  if interpolation == "STEP":
    k = np.clip(np.searchsorted(times_K, at_T, side="right") - 1, 0, k_count - 1)
    return val[k]
  k = np.clip(np.searchsorted(times_K, at_T, side="right") - 1, 0, k_count - 2)
  t0, t1 = times_K[k], times_K[k + 1]
  dt = t1 - t0
  u = np.clip((at_T - t0) / np.where(dt > 0, dt, 1.0), 0.0, 1.0)
  u = np.where(dt > 0, u, (at_T >= t1).astype(np.float64))
  if interpolation == "CUBICSPLINE":
    u2, u3 = u * u, u * u * u
    h00, h10 = 2 * u3 - 3 * u2 + 1, (u3 - 2 * u2 + u) * dt
    h01, h11 = -2 * u3 + 3 * u2, (u3 - u2) * dt
    out = (h00[:, None] * val[k] + h10[:, None] * out_tan[k] + h01[:, None] * val[k + 1]
           + h11[:, None] * in_tan[k + 1])
    return normalize_quaternions(out) if rotation else out
  if rotation:
    return _slerp(val[k], val[k + 1], u)
  return val[k] + u[:, None] * (val[k + 1] - val[k])


@dataclasses.dataclass
class _NodeAnimation:
  translation: np.ndarray | None = None
  rotation: np.ndarray | None = None
  scale: np.ndarray | None = None
  weights: np.ndarray | None = None


def _evaluate_clip(doc: _Document, clip: Clip, times_T: np.ndarray) -> dict[int, _NodeAnimation]:
  anim = doc.gltf.animations[clip.index]
  result: dict[int, _NodeAnimation] = {}
  widths = {"translation": 3, "rotation": 4, "scale": 3}
  channels = anim.channels or []
  _check_budget(doc, len(channels) * times_T.size * 3, f"animation {clip.index}: {len(channels)} channels x "
                f"{times_T.size} frames")
  sampled_numbers = 0
  for c, channel in enumerate(channels):
    what = f"animation {clip.index} channel {c}"
    target = channel.target
    if target is None or target.node is None or target.path not in ("translation", "rotation", "scale", "weights"):
      continue  # channels aimed at extensions (for example animation pointers) do not move geometry
    node = doc.item(doc.gltf.nodes, target.node, f"{what} target")
    sampler = doc.item(anim.samplers, channel.sampler, what)
    interpolation = sampler.interpolation or "LINEAR"
    if interpolation not in ("LINEAR", "STEP", "CUBICSPLINE"):
      raise UserError(f"{what}: unknown interpolation '{interpolation}'", doc.path)
    key_times = doc.key_times(anim, clip.index, channel.sampler)
    per_key = 3 if interpolation == "CUBICSPLINE" else 1
    if target.path == "weights":
      num_targets = _num_morph_targets(doc, node)
      if num_targets == 0:
        continue
      raw = doc.float_accessor(sampler.output, f"{what} output", (1,)).reshape(-1)
      if raw.size != key_times.size * per_key * num_targets:
        raise UserError(
            f"{what}: {raw.size} weight values do not fit {key_times.size} keys x {num_targets} morph targets"
            f"{' x 3' if per_key == 3 else ''}", doc.path)
      values = raw.reshape(key_times.size * per_key, num_targets)
    else:
      values = doc.float_accessor(sampler.output, f"{what} output", (widths[target.path],))
      if values.shape[0] != key_times.size * per_key:
        raise UserError(
            f"{what}: {values.shape[0]} output values for {key_times.size} keys"
            f"{' (cubic splines need 3 per key)' if per_key == 3 else ''}", doc.path)
    if key_times.size == 0:
      continue
    sampled_numbers += times_T.size * values.shape[1]
    _check_budget(doc, sampled_numbers, f"{what}: {c + 1} channels x {times_T.size} frames")
    sampled = _evaluate_sampler(key_times, values, interpolation, times_T, target.path == "rotation")
    setattr(result.setdefault(target.node, _NodeAnimation()), target.path, sampled)
  return result


def _num_morph_targets(doc: _Document, node: Any) -> int:
  if node.mesh is None:
    return 0
  mesh = doc.item(doc.gltf.meshes, node.mesh, "node mesh")
  return max((len(p.targets or []) for p in mesh.primitives or []), default=0)


# ----------------------------------------------------------------------------------------------------------------
# Scene graph.


def _scene_order(doc: _Document) -> tuple[list[int], list[int]]:
  """Nodes of the default scene in depth-first order, and every node's parent (-1 for roots)."""
  nodes = doc.gltf.nodes or []
  parent = [-1] * len(nodes)
  for i, node in enumerate(nodes):
    for child in node.children or []:
      doc.item(nodes, child, f"node {i} child")
      if child == i:
        raise UserError(f"node {i} lists itself as its own child (the node graph must be a forest)", doc.path)
      if parent[child] != -1:
        raise UserError(f"node {child} has more than one parent (the node graph must be a forest)", doc.path)
      parent[child] = i
  scenes = doc.gltf.scenes or []
  if scenes:
    scene_index = doc.gltf.scene if doc.gltf.scene is not None else 0
    scene = doc.item(scenes, scene_index, "the default scene")
    roots = list(scene.nodes or [])
    for r in roots:
      doc.item(nodes, r, f"scene {scene_index} root")
  else:
    roots = [i for i in range(len(nodes)) if parent[i] == -1]
  order: list[int] = []
  seen = [False] * len(nodes)
  stack = list(reversed(roots))
  while stack:
    i = stack.pop()
    if seen[i]:
      raise UserError(f"node {i} is reached twice from the scene (a cycle or a shared child)", doc.path)
    seen[i] = True
    order.append(i)
    stack.extend(reversed(nodes[i].children or []))
  # A node graph with a cycle has nodes whose parent chain never reaches -1; find them for a clear error.
  # Each parent chain is walked once (linear time, however long the chains of a hostile file are).
  state = [0] * len(nodes)  # 0: not yet walked, 1: on the chain being walked, 2: reaches a root
  for i in range(len(nodes)):
    chain, j = [], i
    while j != -1 and state[j] == 0:
      state[j] = 1
      chain.append(j)
      j = parent[j]
    if j != -1 and state[j] == 1:
      raise UserError(f"node {j} lies on a cycle of the node hierarchy", doc.path)
    for k in chain:
      state[k] = 2
  return order, parent


def _local_matrices(doc: _Document, index: int, anim: _NodeAnimation | None) -> np.ndarray:
  """A node's local transform: (1, 4, 4) when static, (T, 4, 4) when animated."""
  node = doc.gltf.nodes[index]
  if node.matrix is not None:
    m = np.asarray(node.matrix, dtype=np.float64)
    if m.size != 16 or not np.all(np.isfinite(m)):
      raise UserError(f"node {index}: matrix must hold 16 finite numbers", doc.path)
  if node.matrix is not None and anim is None:
    return m.reshape(4, 4).T[None]  # column-major
  if node.matrix is not None:
    t, q, s = _decompose(m.reshape(4, 4).T)
  else:
    t = _vector(doc, node.translation, [0.0, 0.0, 0.0], f"node {index} translation")
    q = _vector(doc, node.rotation, [0.0, 0.0, 0.0, 1.0], f"node {index} rotation")
    s = _vector(doc, node.scale, [1.0, 1.0, 1.0], f"node {index} scale")
  anim = anim or _NodeAnimation()
  return _trs_matrices(
      anim.translation if anim.translation is not None else t[None],
      anim.rotation if anim.rotation is not None else q[None],
      anim.scale if anim.scale is not None else s[None])


def _vector(doc: _Document, value: Any, default: list[float], what: str) -> np.ndarray:
  v = np.asarray(default if value is None else value, dtype=np.float64)
  if v.shape != (len(default),) or not np.all(np.isfinite(v)):
    raise UserError(f"{what} must hold {len(default)} finite numbers", doc.path)
  return v


def _decompose(m_4x4: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Translation, rotation and scale of an affine TRS matrix (a negative determinant flips the x scale)."""
  a = m_4x4[:3, :3]
  s = np.linalg.norm(a, axis=0)
  if np.linalg.det(a) < 0:
    s[0] = -s[0]
  r = a / np.where(s == 0, 1.0, s)
  return m_4x4[:3, 3].copy(), _matrix_to_quat(r), s


def _world_matrices(doc: _Document, parent: list[int], animation: dict[int, _NodeAnimation]) -> list[np.ndarray]:
  """World transform of every node, (1|T, 4, 4) each."""
  nodes = doc.gltf.nodes or []
  world: list[np.ndarray | None] = [None] * len(nodes)

  def resolve(i: int) -> np.ndarray:
    chain = []
    while i != -1 and world[i] is None:
      chain.append(i)
      i = parent[i]
    above = world[i] if i != -1 else None
    for j in reversed(chain):
      local = _local_matrices(doc, j, animation.get(j))
      world[j] = local if above is None else np.matmul(above, local)
      above = world[j]
    return above

  return [resolve(i) for i in range(len(nodes))]


# ----------------------------------------------------------------------------------------------------------------
# Geometry.


@dataclasses.dataclass
class _Primitive:
  node: int
  mesh: int
  index: int
  positions_Vx3: np.ndarray
  faces_Fx3: np.ndarray
  deltas_KxVx3: np.ndarray | None
  joints_VxI: np.ndarray | None
  weights_VxI: np.ndarray | None
  colors_Vx4: np.ndarray | None
  uv_sets: dict[int, np.ndarray]
  material: int | None


def _triangles(doc: _Document, indices_N: np.ndarray, mode: int, what: str) -> np.ndarray:
  n = indices_N.size
  if mode == _TRIANGLES:
    return indices_N[:n - n % 3].reshape(-1, 3)
  if n < 3:
    return np.zeros((0, 3), np.int64)
  i = np.arange(n - 2)
  if mode == _TRIANGLE_STRIP:
    # Every other triangle of a strip swaps its first two corners to keep one winding.
    odd = (i % 2).astype(bool)
    a = np.where(odd, indices_N[i + 1], indices_N[i])
    b = np.where(odd, indices_N[i], indices_N[i + 1])
    return np.stack([a, b, indices_N[i + 2]], axis=1)
  if mode == _TRIANGLE_FAN:
    return np.stack([indices_N[i + 1], indices_N[i + 2], np.full(n - 2, indices_N[0])], axis=1)
  raise UserError(f"{what}: unknown primitive mode {mode}", doc.path)


def _attribute(attributes: Any, name: str) -> int | None:
  return getattr(attributes, name, None) if attributes is not None else None


def _read_primitive(doc: _Document, node_index: int, mesh_index: int, p_index: int, prim: Any) -> _Primitive | None:
  what = f"mesh {mesh_index} primitive {p_index}"
  mode = _TRIANGLES if prim.mode is None else prim.mode
  if mode in (0, 1, 2, 3):
    doc.notes.append(f"{what}: points/lines primitive skipped")
    return None
  pos_index = _attribute(prim.attributes, "POSITION")
  if pos_index is None:
    doc.notes.append(f"{what}: no POSITION attribute, skipped")
    return None
  positions = doc.float_accessor(pos_index, f"{what} POSITION", (3,))
  num_verts = positions.shape[0]
  if prim.indices is not None:
    indices = doc.accessor(prim.indices, f"{what} indices").reshape(-1)
    if doc.gltf.accessors[prim.indices].componentType not in (5121, 5123, 5125):
      raise UserError(f"{what}: indices must be unsigned integers", doc.path)
    if indices.size and indices.max() >= num_verts:
      raise UserError(
          f"{what}: vertex index {int(indices.max())} is out of range (the primitive has {num_verts} vertices)",
          doc.path)
  else:
    indices = np.arange(num_verts, dtype=np.int64)
  faces = _triangles(doc, indices, mode, what)
  if not np.all(np.isfinite(positions)):
    raise UserError(f"{what}: POSITION holds NaN or infinite values", doc.path)

  deltas = None
  if prim.targets:
    _check_budget(doc, len(prim.targets) * num_verts * 3, f"{what}: {len(prim.targets)} morph targets of {num_verts} "
                  "vertices")
    deltas = np.zeros((len(prim.targets), num_verts, 3))
    for k, target in enumerate(prim.targets):
      index = target.POSITION
      if index is not None:
        deltas[k] = _per_vertex(doc, doc.float_accessor(index, f"{what} target {k} POSITION", (3,)), num_verts,
                                f"{what} target {k} POSITION")

  joints = weights = None
  node = doc.gltf.nodes[node_index]
  if node.skin is not None:
    joint_sets, weight_sets = [], []
    n = 0
    while (joint_index := _attribute(prim.attributes, f"JOINTS_{n}")) is not None and (
        weight_index := _attribute(prim.attributes, f"WEIGHTS_{n}")) is not None:
      j = doc.accessor(joint_index, f"{what} JOINTS_{n}")
      if j.ndim != 2 or j.shape[1] != 4:
        raise UserError(f"{what}: JOINTS_{n} must be VEC4", doc.path)
      w = doc.float_accessor(weight_index, f"{what} WEIGHTS_{n}", (4,))
      joint_sets.append(_per_vertex(doc, j, num_verts, f"{what} JOINTS_{n}"))
      weight_sets.append(_per_vertex(doc, w, num_verts, f"{what} WEIGHTS_{n}"))
      n += 1
    if joint_sets:
      joints = np.concatenate(joint_sets, axis=1).astype(np.int64)
      weights = np.concatenate(weight_sets, axis=1)

  colors = None
  color_index = _attribute(prim.attributes, "COLOR_0")
  if color_index is not None:
    c = _per_vertex(doc, doc.float_accessor(color_index, f"{what} COLOR_0", (3, 4)), num_verts, f"{what} COLOR_0")
    colors = np.concatenate([c, np.ones((num_verts, 1))], axis=1) if c.shape[1] == 3 else c

  uv_sets = {}
  n = 0
  while _attribute(prim.attributes, f"TEXCOORD_{n}") is not None:
    uv_sets[n] = _per_vertex(doc, doc.float_accessor(_attribute(prim.attributes, f"TEXCOORD_{n}"),
                                                     f"{what} TEXCOORD_{n}", (2,)), num_verts, f"{what} TEXCOORD_{n}")
    n += 1
  return _Primitive(node_index, mesh_index, p_index, positions, faces, deltas, joints, weights, colors, uv_sets,
                    prim.material)


def _per_vertex(doc: _Document, values: np.ndarray, num_verts: int, what: str) -> np.ndarray:
  if values.shape[0] != num_verts:
    raise UserError(f"{what} has {values.shape[0]} elements, POSITION has {num_verts}", doc.path)
  return values


def _check_budget(doc: _Document, numbers: int, what: str) -> None:
  """Refuses work whose size nothing in the file backs (it multiplies counts) past `limits.MAX_BAKE_VALUES`."""
  if numbers > limits.MAX_BAKE_VALUES:
    raise UserError(f"{what} are {numbers} numbers to compute, more than the limit of {limits.MAX_BAKE_VALUES}",
                    doc.path)


def _primitive_numbers(prim: _Primitive) -> int:
  """How many numbers one mesh instance holds (its per-instance arrays)."""
  arrays = [prim.positions_Vx3, prim.faces_Fx3, prim.deltas_KxVx3, prim.joints_VxI, prim.weights_VxI,
            prim.colors_Vx4, *prim.uv_sets.values()]
  return sum(a.size for a in arrays if a is not None)


def _num_moving_nodes(parent: list[int], animation: dict[int, Any]) -> int:
  """How many nodes have a per-frame world transform: the animated ones and everything below them."""
  moving: list[bool | None] = [None] * len(parent)
  for i in range(len(parent)):
    chain, j = [], i
    while j != -1 and moving[j] is None:
      chain.append(j)
      j = parent[j]
    above = moving[j] if j != -1 else False
    for k in reversed(chain):
      above = moving[k] = above or k in animation
  return sum(moving)


def _morph_weights(doc: _Document, node_index: int, mesh: Any, num_targets: int,
                   anim: _NodeAnimation | None) -> np.ndarray:
  """(1|T, K) morph weights: animated, else the node's, else the mesh's defaults, else zeros."""
  if anim is not None and anim.weights is not None:
    return anim.weights
  weights = doc.gltf.nodes[node_index].weights
  if weights is None:
    weights = mesh.weights
  if weights is None:
    return np.zeros((1, num_targets))
  w = np.asarray(weights, dtype=np.float64).reshape(-1)
  node = doc.gltf.nodes[node_index]
  owner = f"node {node_index}" if node.weights is not None else f"mesh {node.mesh}"
  if w.size != num_targets:
    raise UserError(f"{owner}: {w.size} morph weights for {num_targets} morph targets", doc.path)
  if not np.all(np.isfinite(w)):
    raise UserError(f"{owner}: morph weight {int(np.flatnonzero(~np.isfinite(w))[0])} is NaN or infinite", doc.path)
  return w[None]


def _skin_vertices(doc: _Document, prim: _Primitive, skin_index: int, world: list[np.ndarray],
                   local_TxVx3: np.ndarray, num_times: int) -> np.ndarray:
  skin = doc.item(doc.gltf.skins, skin_index, f"node {prim.node} skin")
  what = f"skin {skin_index}"
  joint_nodes = list(skin.joints or [])
  num_joints = len(joint_nodes)
  _check_budget(doc, num_times * num_joints * 16, f"{what}: {num_joints} joints x {num_times} frames")
  for j in joint_nodes:
    doc.item(doc.gltf.nodes, j, f"{what} joint")
  if num_joints == 0:
    raise UserError(f"{what} has no joints", doc.path)
  if skin.inverseBindMatrices is not None:
    ibm = doc.accessor(skin.inverseBindMatrices, f"{what} inverseBindMatrices")
    if ibm.ndim != 3 or ibm.shape[1:] != (4, 4) or ibm.shape[0] < num_joints:
      raise UserError(f"{what}: inverseBindMatrices must be {num_joints} MAT4 elements", doc.path)
    ibm = ibm[:num_joints].astype(np.float64)
  else:
    ibm = np.broadcast_to(np.eye(4), (num_joints, 4, 4))
  joint_world = np.stack([np.broadcast_to(world[j], (num_times, 4, 4)) for j in joint_nodes], axis=1)
  joint_TxJx3x4 = np.matmul(joint_world, ibm)[:, :, :3, :]

  joints, weights = prim.joints_VxI, prim.weights_VxI.copy()
  used = weights != 0
  if np.any(joints[used] >= num_joints) or np.any(joints[used] < 0):
    bad = int(joints[used].max())
    raise UserError(f"mesh {prim.mesh} primitive {prim.index}: joint {bad} is out of range ({what} has "
                    f"{num_joints} joints)", doc.path)
  joints = np.where(used, joints, 0)
  total = weights.sum(axis=1)
  # Renormalize like renderers do for malformed weights; a vertex without weights follows its first joint.
  empty = total <= 0
  weights[empty] = 0.0
  weights[empty, 0] = 1.0
  weights /= weights.sum(axis=1, keepdims=True)
  num_verts = joints.shape[0]
  influence = scipy.sparse.csr_matrix(
      (weights.reshape(-1), (np.repeat(np.arange(num_verts), joints.shape[1]), joints.reshape(-1))),
      shape=(num_verts, num_joints))

  out = np.empty((num_times, num_verts, 3))
  chunk = max(1, _SKIN_CHUNK_ELEMENTS // max(1, 12 * num_verts))
  for t0 in range(0, num_times, chunk):
    t1 = min(num_times, t0 + chunk)
    mats = joint_TxJx3x4[t0:t1]
    flat_JxM = np.transpose(mats, (1, 0, 2, 3)).reshape(num_joints, -1)
    blended = np.asarray(influence @ flat_JxM).reshape(num_verts, t1 - t0, 3, 4)
    local = np.broadcast_to(local_TxVx3, (num_times, num_verts, 3))[t0:t1]
    out[t0:t1] = (np.einsum("vtij,tvj->tvi", blended[..., :3], local) + np.transpose(blended[..., 3], (1, 0, 2)))
  return out


# ----------------------------------------------------------------------------------------------------------------
# Baking.


def _bake(doc: _Document, clip: Clip | None, times_T: np.ndarray, fps: float) -> AnimatedMesh:
  order, parent = _scene_order(doc)
  animation = _evaluate_clip(doc, clip, times_T) if clip is not None else {}
  num_times = times_T.size
  moving = _num_moving_nodes(parent, animation)
  _check_budget(doc, moving * num_times * 16, f"{moving} animated nodes x {num_times} frames")
  world = _world_matrices(doc, parent, animation)

  prims: list[_Primitive] = []
  baked_numbers = 0
  for node_index in order:
    node = doc.gltf.nodes[node_index]
    if node.mesh is None:
      continue
    mesh = doc.item(doc.gltf.meshes, node.mesh, f"node {node_index} mesh")
    for p_index, prim in enumerate(mesh.primitives or []):
      read = _read_primitive(doc, node_index, node.mesh, p_index, prim)
      if read is not None:
        prims.append(read)
        # Instances of one mesh share its accessors but not what is baked: bound the sum over all of them.
        baked_numbers += num_times * read.positions_Vx3.size + _primitive_numbers(read)
        _check_budget(doc, baked_numbers, f"{len(prims)} mesh instances x {num_times} frames (node {node_index} "
                      f"mesh {node.mesh})")
  if not prims:
    raise UserError("the file has no triangle meshes in its scene", doc.path)

  vertices, faces, ranges = [], [], []
  offset = 0
  for prim in prims:
    node = doc.gltf.nodes[prim.node]
    mesh = doc.gltf.meshes[prim.mesh]
    local = prim.positions_Vx3[None]
    if prim.deltas_KxVx3 is not None:
      k = prim.deltas_KxVx3.shape[0]
      w = _morph_weights(doc, prim.node, mesh, k, animation.get(prim.node))
      if w.shape[1] != k:  # animated weights sized for a sibling primitive with more targets
        w = np.pad(w, ((0, 0), (0, max(0, k - w.shape[1]))))[:, :k]
      local = local + (w @ prim.deltas_KxVx3.reshape(k, -1)).reshape(-1, *prim.positions_Vx3.shape)
    if node.skin is not None and prim.joints_VxI is not None:
      posed = _skin_vertices(doc, prim, node.skin, world, local, num_times)
    else:
      m = world[prim.node]
      posed = np.matmul(local, np.swapaxes(m[:, :3, :3], 1, 2)) + m[:, None, :3, 3]
      posed = np.broadcast_to(posed, (num_times,) + prim.positions_Vx3.shape)
    vertices.append(posed)
    faces.append(prim.faces_Fx3 + offset)
    ranges.append(PrimitiveRange(prim.node, prim.mesh, prim.index, offset, prim.positions_Vx3.shape[0]))
    offset += prim.positions_Vx3.shape[0]
  faces_Fx3 = np.concatenate(faces).astype(np.int32)
  if faces_Fx3.shape[0] == 0:
    raise UserError("the file's meshes have no triangles", doc.path)
  vertices_TxVx3 = np.concatenate(vertices, axis=1).astype(np.float32)

  colors, uv, texture = _appearance(doc, prims)
  stem = os.path.splitext(os.path.basename(doc.path))[0]
  multi = len(doc.gltf.animations or []) > 1
  name = f"{stem}-{clip.name}" if clip is not None and multi else stem
  return AnimatedMesh(vertices_TxVx3, faces_Fx3, times_T, fps, name, clip, ranges, colors, uv, texture,
                      list(dict.fromkeys(doc.notes)))


# ----------------------------------------------------------------------------------------------------------------
# Appearance.


def _material(doc: _Document, index: int | None) -> Any:
  if index is None:
    return None
  return doc.item(doc.gltf.materials, index, "primitive material")


def _base_color(material: Any) -> np.ndarray:
  pbr = getattr(material, "pbrMetallicRoughness", None) if material is not None else None
  factor = getattr(pbr, "baseColorFactor", None) if pbr is not None else None
  return np.asarray(factor if factor is not None else [1.0, 1.0, 1.0, 1.0], dtype=np.float64).reshape(4)


def _base_texture(material: Any) -> tuple[int, int] | None:
  """(texture index, texCoord set) of a material's base-color texture."""
  pbr = getattr(material, "pbrMetallicRoughness", None) if material is not None else None
  info = getattr(pbr, "baseColorTexture", None) if pbr is not None else None
  if info is None or getattr(info, "index", None) is None:
    return None
  return info.index, getattr(info, "texCoord", None) or 0


def _decode_texture(doc: _Document, texture_index: int) -> np.ndarray | None:
  import cv2  # OpenCV is only needed when a texture is present.

  texture = doc.item(doc.gltf.textures, texture_index, "material baseColorTexture")
  source = texture.source
  if source is None:
    ext = texture.extensions or {}
    source = (ext.get("EXT_texture_webp") or {}).get("source")
  if source is None:
    doc.notes.append(f"texture {texture_index} has no image this reader decodes; texture dropped")
    return None
  image = doc.item(doc.gltf.images, source, f"texture {texture_index} source")
  what = f"image {source}"
  if image.bufferView is not None:
    data = bytes(doc.buffer_view(image.bufferView, what)[0])
  elif image.uri is not None:
    if not image.uri.startswith("data:"):
      file = doc.resolve_uri(image.uri, what)  # refuses escaping URIs even for a texture
      if not os.path.isfile(file):
        doc.notes.append(f"{what} refers to '{image.uri}', which does not exist; texture dropped")
        return None
    data = doc.uri_bytes(image.uri, what)
  else:
    doc.notes.append(f"{what} has neither a bufferView nor a uri; texture dropped")
    return None
  limits.check_image_size(data, what, doc.path)
  decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
  if decoded is None:
    doc.notes.append(f"{what} could not be decoded; texture dropped")
    return None
  return np.ascontiguousarray(decoded[:, :, ::-1])  # OpenCV decodes to BGR


def _appearance(doc: _Document, prims: list[_Primitive]) -> tuple[np.ndarray | None, np.ndarray | None,
                                                                   np.ndarray | None]:
  materials = [_material(doc, p.material) for p in prims]
  texture = uv = None
  textured = [(_base_texture(m), p) for m, p in zip(materials, prims) if _base_texture(m) is not None]
  if textured:
    (tex_index, tex_coord), first = textured[0]
    texture = _decode_texture(doc, tex_index)
    if texture is not None:
      if len({t for t, _ in textured}) > 1 or len({p.material for _, p in textured}) > 1:
        doc.notes.append(f"several base-color textures or materials; kept the texture of material "
                         f"{first.material}, other primitives' uvs index it")
      if len(textured) < len(prims):
        doc.notes.append("some primitives have no base-color texture; their uvs are zero or unrelated to it")
      uv = np.concatenate([p.uv_sets.get(tex_coord, np.zeros((p.positions_Vx3.shape[0], 2))) for p in prims])
      uv = uv.astype(np.float32)
  has_colors = any(p.colors_Vx4 is not None for p in prims)
  colors = None
  if has_colors or (texture is None and any(m is not None for m in materials)):
    per_prim = []
    for m, p in zip(materials, prims):
      c = p.colors_Vx4 if p.colors_Vx4 is not None else np.ones((p.positions_Vx3.shape[0], 4))
      per_prim.append(c * _base_color(m))
    rgba = np.concatenate(per_prim)
    colors = np.round(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)
    if np.all(colors[:, 3] == 255):
      colors = np.ascontiguousarray(colors[:, :3])
  return colors, uv, texture
