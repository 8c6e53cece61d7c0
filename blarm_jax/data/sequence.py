"""Sequence: the one in-memory record of an animated mesh with fixed topology.

Every reader (animated glTF, the synthetic generator, sequence .npz files) produces a `Sequence`, and every
exporter consumes one. On disk it is an `.npz` holding exactly the field names below (no pickled objects).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
import zipfile

import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.geometry import unit_box_transform
from blarm_jax.io import atomic, gltf, limits

_ARRAY_FIELDS = ("vertices", "faces", "vertex_colors", "uv", "texture")


@dataclasses.dataclass
class Sequence:
  """An animated mesh: `vertices (T,V,3) float32` over one `faces (F,3) int32` topology.

  Optional appearance: `vertex_colors (V,3|4) uint8`, or `uv (V,2) float32` with `texture (H,W,3) uint8`.
  `part_labels (V,) int32` is ground truth of the synthetic generator (which rigid part drives each vertex).
  """

  vertices: np.ndarray
  faces: np.ndarray
  fps: float = 24.0
  name: str = ""
  vertex_colors: np.ndarray | None = None
  uv: np.ndarray | None = None
  texture: np.ndarray | None = None
  part_labels: np.ndarray | None = None

  @property
  def num_frames(self) -> int:
    return int(self.vertices.shape[0])

  @property
  def num_vertices(self) -> int:
    return int(self.vertices.shape[1])

  def validate(self, source: str | os.PathLike | None = None) -> "Sequence":
    """Checks shapes, dtypes, index ranges and finiteness; raises UserError naming `source`."""
    src = source if source is not None else (self.name or None)
    v = np.asarray(self.vertices)
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[0] < 1 or v.shape[1] < 3:
      raise UserError(f"vertices must have shape (T>=1, V>=3, 3), got {v.shape}", src)
    if not np.all(np.isfinite(v)):
      raise UserError("vertices contain NaN or infinite values", src)
    f = np.asarray(self.faces)
    if f.ndim != 2 or f.shape[-1] != 3 or f.shape[0] < 1:
      raise UserError(f"faces must have shape (F>=1, 3), got {f.shape}", src)
    if f.min() < 0 or f.max() >= v.shape[1]:
      raise UserError(f"face indices must lie in [0, {v.shape[1]}), got [{f.min()}, {f.max()}]", src)
    V = v.shape[1]
    if self.vertex_colors is not None and (self.vertex_colors.shape[0] != V or self.vertex_colors.shape[-1] not in (3, 4)):
      raise UserError(f"vertex_colors must have shape ({V}, 3|4), got {self.vertex_colors.shape}", src)
    if self.uv is not None and self.uv.shape != (V, 2):
      raise UserError(f"uv must have shape ({V}, 2), got {self.uv.shape}", src)
    if self.texture is not None and (self.texture.ndim != 3 or self.texture.shape[-1] not in (3, 4)):
      raise UserError(f"texture must have shape (H, W, 3|4), got {self.texture.shape}", src)
    if self.part_labels is not None and self.part_labels.shape != (V,):
      raise UserError(f"part_labels must have shape ({V},), got {self.part_labels.shape}", src)
    if not (np.isfinite(self.fps) and self.fps > 0):
      raise UserError(f"fps must be positive, got {self.fps}", src)
    self.vertices = v.astype(np.float32, copy=False)
    self.faces = f.astype(np.int32, copy=False)
    return self

  def normalization(self) -> tuple[np.ndarray, float]:
    """`(center_3, scale)` of the first frame's unit-box transform (paper, appendix C)."""
    return unit_box_transform(self.vertices[0])

  def normalized(self) -> "Sequence":
    """A copy with the first frame's unit-box transform applied to every frame."""
    center_3, scale = self.normalization()
    return dataclasses.replace(self, vertices=((self.vertices - center_3) * scale).astype(np.float32))

  def window(self, start: int, length: int) -> "Sequence":
    return dataclasses.replace(self, vertices=self.vertices[start:start + length])

  def save_npz(self, path: str | os.PathLike) -> None:
    """Writes the sequence atomically as an uncompressed-pickle-free .npz."""
    arrays = {k: getattr(self, k) for k in _ARRAY_FIELDS + ("part_labels",) if getattr(self, k) is not None}
    arrays["fps"] = np.float64(self.fps)
    arrays["name"] = np.str_(self.name)
    with atomic.atomic_path(path) as tmp:
      with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)

  @classmethod
  def load_npz(cls, path: str | os.PathLike) -> "Sequence":
    if not os.path.isfile(path):
      raise UserError("no such file", path)
    try:
      limits.check_npz(path, limits.MAX_NPZ_BYTES)
      with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    except UserError as e:
      raise UserError(f"not a readable sequence .npz ({e.problem})", path) from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
      raise UserError(f"not a readable sequence .npz ({e})", path) from None
    for key in ("vertices", "faces"):
      if key not in data:
        raise UserError(f"missing array '{key}'", path)
    seq = cls(
        vertices=data["vertices"],
        faces=data["faces"],
        fps=float(data.get("fps", 24.0)),
        name=str(data.get("name", os.path.splitext(os.path.basename(path))[0])),
        vertex_colors=data.get("vertex_colors"),
        uv=data.get("uv"),
        texture=data.get("texture"),
        part_labels=data.get("part_labels"),
    )
    return seq.validate(path)


def load_sequence(
    path: str | os.PathLike,
    clip: int | str | None = None,
    fps: float | None = None,
    start: float | None = None,
    end: float | None = None,
) -> Sequence:
  """Reads an animated glTF file into a `Sequence` (world space, fixed topology); notes become warnings."""
  baked = gltf.read_gltf(path, clip=clip, fps=fps, start=start, end=end)
  for note in baked.notes:
    warnings.warn(f"{os.fspath(path)}: {note}", stacklevel=2)
  seq = Sequence(
      vertices=baked.vertices_TxVx3,
      faces=baked.faces_Fx3,
      fps=baked.fps,
      name=baked.name,
      vertex_colors=baked.vertex_colors,
      uv=baked.uv,
      texture=baked.texture,
  )
  return seq.validate(path)
