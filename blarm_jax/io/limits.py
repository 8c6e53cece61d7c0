"""Budgets on what an input file can make this program allocate, and the checked readers that keep to them.

Every size read from a file (an accessor's count, a clip's time span, an image's or a video's resolution, an array
header's shape) is first checked against what the file itself holds. Where the file holds nothing to check it
against (a glTF accessor without a bufferView reads as zeros; a frame count follows from key times and a frame
rate; a video is decoded frame by frame), it is checked against these budgets, and a file past one is refused
with one line that names the file, the element and the limit:

  MAX_JSON_BYTES            256 MiB   a JSON document (.gltf, a .glb's JSON chunk, config.json, manifest.json)
  MAX_JSON_DEPTH            64        nesting of objects and arrays in any JSON document
  MAX_ZERO_ACCESSOR_VALUES  2**24     numbers in one glTF accessor without a bufferView (128 MiB as float64)
  MAX_FRAMES                100,000   frames sampled from one glTF clip, or read from one video or frame folder
  MAX_BAKE_VALUES           2**26     numbers a glTF scene bakes to: frames x vertices x 3 over all mesh
                                      instances, and each instance's morph targets and per-frame joint matrices
                                      (512 MiB as float64)
  MAX_IMAGE_PIXELS          2**26     pixels of one texture, frame or mask image (8192 x 8192)
  MAX_VIDEO_BYTES           2**32     decoded RGB bytes kept from one video or frame folder (4 GiB: about
                                      690 frames of 1080p video; inference keeps its frames at 512 pixels)
  MAX_MESH_BYTES            2**31     size of an OBJ/PLY/OFF/STL file
  MAX_EXAMPLE_BYTES         2**31     one prepared training example, decoded
  MAX_NPZ_BYTES             2**33     the arrays of one sequence .npz file, decoded (8 GiB)

Commands that need one frame of a clip (`infer --mesh`, `io.mesh.load_mesh`) sample one, so a clip's length never
matters to them.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from typing import Any
import warnings

import PIL.Image

import numpy as np

from blarm_jax.errors import UserError

MAX_JSON_BYTES = 256 << 20
MAX_JSON_DEPTH = 64
MAX_ZERO_ACCESSOR_VALUES = 1 << 24
MAX_FRAMES = 100_000
MAX_BAKE_VALUES = 1 << 26
MAX_IMAGE_PIXELS = 1 << 26
MAX_VIDEO_BYTES = 1 << 32
MAX_MESH_BYTES = 1 << 31
MAX_EXAMPLE_BYTES = 1 << 31
MAX_NPZ_BYTES = 1 << 33


def json_depth_exceeds(value: Any, limit: int = MAX_JSON_DEPTH) -> bool:
  """Whether objects and arrays nest deeper than `limit` in a parsed JSON value (iterative: no recursion)."""
  stack = [(value, 1)]
  while stack:
    item, depth = stack.pop()
    if isinstance(item, dict):
      children = item.values()
    elif isinstance(item, list):
      children = item
    else:
      continue
    if depth > limit:
      return True
    stack.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
  return False


def parse_json(text: str | bytes, path: str | os.PathLike, what: str = "JSON") -> Any:
  """`json.loads` whose every failure (syntax, nesting past `MAX_JSON_DEPTH`, size) is one UserError."""
  if len(text) > MAX_JSON_BYTES:
    raise UserError(f"the {what} has {len(text)} bytes, more than the limit of {MAX_JSON_BYTES}", path)
  try:
    value = json.loads(text)
  except RecursionError:
    value = None
    deep = True
  except (ValueError, TypeError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
    raise UserError(f"not valid {what} ({e})", path) from None
  else:
    deep = json_depth_exceeds(value)
  if deep:
    raise UserError(f"the {what} nests objects or arrays deeper than {MAX_JSON_DEPTH} levels", path)
  return value


def read_json_file(path: str | os.PathLike, what: str = "JSON") -> Any:
  """A JSON file read within `MAX_JSON_BYTES` and `MAX_JSON_DEPTH`; every failure is one UserError."""
  try:
    size = os.path.getsize(path)
    if size > MAX_JSON_BYTES:
      raise UserError(f"the {what} has {size} bytes, more than the limit of {MAX_JSON_BYTES}", path)
    with open(path, "rb") as f:
      data = f.read()
  except OSError as e:
    raise UserError(f"cannot read the {what} ({e.strerror})", path) from None
  return parse_json(data, path, what)


def check_image_size(data: bytes, what: str, path: str | os.PathLike | None) -> None:
  """Refuses an encoded image whose header declares more than `MAX_IMAGE_PIXELS` pixels (read without decoding)."""
  size = None
  try:
    with warnings.catch_warnings():
      warnings.simplefilter("ignore")  # PIL's own decompression-bomb warning: the check below decides
      with PIL.Image.open(io.BytesIO(data)) as image:
        size = (int(image.size[0]), int(image.size[1]))
  except PIL.Image.DecompressionBombError:
    raise UserError(f"{what} declares more pixels than the limit of {MAX_IMAGE_PIXELS}", path) from None
  except Exception:  # noqa: BLE001 - a header PIL cannot parse: the decoder decides (and fails cleanly)
    return
  if size[0] * size[1] > MAX_IMAGE_PIXELS:
    raise UserError(f"{what} is {size[0]}x{size[1]} pixels, more than the limit of {MAX_IMAGE_PIXELS}", path)


def check_npz(source: bytes | str | os.PathLike, budget: int) -> None:
  """Every member's .npy header of an .npz (bytes or a path) asks for no more bytes than the member holds, and all
  of them together for at most `budget`: raises `UserError` (without the file, which the caller names) otherwise."""
  with zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source) as archive:
    members = archive.infolist()
    total = sum(m.file_size for m in members)
    if total > budget:
      raise UserError(f"its arrays are {total} bytes, more than the limit of {budget}")
    for member in members:
      with archive.open(member) as f:
        version = np.lib.format.read_magic(f)
        shape, _, dtype = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                           else np.lib.format.read_array_header_2_0(f))
      needed = int(np.prod(shape, dtype=object)) * dtype.itemsize
      if needed > member.file_size:
        raise UserError(f"array {member.filename} declares shape {shape} ({needed} bytes), the file holds "
                        f"{member.file_size}")
