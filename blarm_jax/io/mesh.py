"""Static meshes: loading and surface sampling.

`load_mesh` keeps the file's vertex order and count (nothing is merged or dropped), so per-vertex results line up
with the input. glTF files go through our own reader (`blarm_jax.io.gltf`), whose first frame is exactly frame 0 of
the animated import; OBJ/PLY/OFF/STL go through trimesh. `uv` in the returned extras follows glTF's convention for
every format: (0, 0) is the top-left corner of the texture image (row = v * height); OBJ/PLY UVs, which count v
from the bottom, are flipped on load.

Surface samples carry their face index and barycentric coordinates, so one sampling of the first frame can be
carried to every frame of an animation (`interpolate_barycentric`): the trajectories of the paper's training loss.

Hostile files: an OBJ/PLY/OFF/STL file larger than `limits.MAX_MESH_BYTES` is refused, and so is a PLY whose header
declares more elements than its bytes can hold (checked before trimesh sizes anything by it); a glTF file gives only
its first frame, whatever the length of its clip.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.io import limits

_GLTF_SUFFIXES = (".glb", ".gltf")
_TRIMESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
  """Reads a static triangle mesh: `(verts_Vx3 float32, faces_Fx3 int32, extras)`.

  `extras` holds what the file has of `vertex_colors (V,3|4) uint8`, `uv (V,2) float32` and
  `texture (H,W,3) uint8`. For an animated glTF file the vertices are the first frame of its first clip.
  """
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise UserError("no such file", path)
  suffix = os.path.splitext(path)[1].lower()
  if suffix in _GLTF_SUFFIXES:
    from blarm_jax.io import gltf  # imported here: the glTF reader is the heavier module

    baked = gltf.read_gltf(path, max_frames=1)
    verts_Vx3, faces_Fx3 = baked.vertices_TxVx3[0], baked.faces_Fx3
    extras = {k: v for k, v in (("vertex_colors", baked.vertex_colors), ("uv", baked.uv),
                                ("texture", baked.texture)) if v is not None}
  elif suffix in _TRIMESH_SUFFIXES:
    verts_Vx3, faces_Fx3, extras = _load_with_trimesh(path)
  else:
    raise UserError(f"unsupported mesh format '{suffix}' (expected one of "
                    f"{', '.join(_GLTF_SUFFIXES + _TRIMESH_SUFFIXES)})", path)
  return _checked(path, verts_Vx3, faces_Fx3), faces_Fx3.astype(np.int32), extras


_PLY_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_ply_header(path: str, size: int) -> None:
  """Refuses a PLY whose header declares more elements than the rest of the file can hold."""
  with open(path, "rb") as f:
    head = f.read(1 << 16)
  if not head.startswith(b"ply") or b"end_header" not in head:
    return  # trimesh reports what is wrong with it
  header, _, _ = head.partition(b"end_header")
  lines = header.decode("latin-1").splitlines()
  binary = any(line.startswith("format binary") for line in lines)
  elements: list[list] = []  # [name, count, smallest bytes per element]
  for line in lines:
    words = line.split()
    if len(words) >= 3 and words[0] == "element" and words[2].isdigit():
      elements.append([words[1], int(words[2]), 0])
    elif len(words) >= 3 and words[0] == "property" and elements:
      # A list costs at least its count; a scalar its type's size (in ASCII: at least one digit and a separator).
      elements[-1][2] += _PLY_BYTES.get(words[2], 1) if binary else 2
  body = size - len(header)
  for name, count, per_element in elements:
    if count * max(per_element, 1) > body:
      raise UserError(f"the PLY header declares {count} {name} elements, more than its {body} bytes of data can "
                      "hold", path)


def _load_with_trimesh(path: str) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
  import trimesh  # over a second to import; only OBJ and PLY files need it

  size = os.path.getsize(path)
  if size > limits.MAX_MESH_BYTES:
    raise UserError(f"the file has {size} bytes, more than the limit of {limits.MAX_MESH_BYTES} for a mesh", path)
  if path.lower().endswith(".ply"):
    _check_ply_header(path, size)

  try:
    # process=False and maintain_order keep every vertex where the file put it (no merging, no dropping).
    mesh = trimesh.load(path, force="mesh", process=False, maintain_order=True)
  except Exception as e:  # trimesh raises many kinds of errors on malformed files
    raise UserError(f"cannot read the mesh ({type(e).__name__}: {e})", path) from None
  faces = getattr(mesh, "faces", None)
  verts = getattr(mesh, "vertices", None)
  if verts is None or faces is None or len(faces) == 0:
    raise UserError("the file has no faces (a point cloud or an empty mesh)", path)
  verts_Vx3 = np.asarray(verts, dtype=np.float64)
  faces_Fx3 = np.asarray(faces, dtype=np.int64)
  return verts_Vx3, faces_Fx3, _trimesh_extras(mesh, verts_Vx3.shape[0])


def _trimesh_extras(mesh: Any, num_verts: int) -> dict[str, np.ndarray]:
  extras: dict[str, np.ndarray] = {}
  visual = getattr(mesh, "visual", None)
  kind = getattr(visual, "kind", None)
  if kind == "vertex":
    colors = np.asarray(visual.vertex_colors, dtype=np.uint8)
    if colors.shape == (num_verts, 4):
      extras["vertex_colors"] = colors[:, :3].copy() if np.all(colors[:, 3] == 255) else colors
  elif kind == "texture":
    uv = getattr(visual, "uv", None)
    if uv is not None and np.shape(uv) == (num_verts, 2):
      uv = np.asarray(uv, dtype=np.float32).copy()
      uv[:, 1] = 1.0 - uv[:, 1]  # OBJ/PLY count v from the image bottom; glTF, and this project, from the top
      extras["uv"] = uv
    image = getattr(getattr(visual, "material", None), "image", None)
    if image is not None:
      texture = np.asarray(image.convert("RGB") if hasattr(image, "convert") else image, dtype=np.uint8)
      # A file with uvs but no image gets a one-color 2x2 placeholder from trimesh: not a texture.
      if texture.ndim == 3 and texture.shape[-1] == 3 and texture.shape[0] * texture.shape[1] > 4:
        extras["texture"] = texture
  return extras


def _checked(path: str, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> np.ndarray:
  verts_Vx3 = np.asarray(verts_Vx3)
  if verts_Vx3.ndim != 2 or verts_Vx3.shape[1] != 3 or verts_Vx3.shape[0] < 3:
    raise UserError(f"vertices must have shape (V>=3, 3), got {verts_Vx3.shape}", path)
  if faces_Fx3.ndim != 2 or faces_Fx3.shape[1] != 3 or faces_Fx3.shape[0] == 0:
    raise UserError("the file has no triangle faces", path)
  if not np.all(np.isfinite(verts_Vx3)):
    bad = int(np.flatnonzero(~np.all(np.isfinite(verts_Vx3), axis=1))[0])
    raise UserError(f"vertex {bad} is NaN or infinite", path)
  if faces_Fx3.min() < 0 or faces_Fx3.max() >= verts_Vx3.shape[0]:
    raise UserError(f"face indices must lie in [0, {verts_Vx3.shape[0]}), got [{faces_Fx3.min()}, "
                    f"{faces_Fx3.max()}]", path)
  return verts_Vx3.astype(np.float32)


def face_areas(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> np.ndarray:
  """Triangle areas `(F,)`."""
  corners_Fx3x3 = np.asarray(verts_Vx3, dtype=np.float64)[np.asarray(faces_Fx3)]
  cross_Fx3 = np.cross(corners_Fx3x3[:, 1] - corners_Fx3x3[:, 0], corners_Fx3x3[:, 2] - corners_Fx3x3[:, 0])
  return 0.5 * np.linalg.norm(cross_Fx3, axis=-1)


def sample_surface(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, num_points: int,
                   seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """Area-weighted uniform samples of a triangle surface, deterministic by `seed`.

  Returns `(points_Nx3 float32, normals_Nx3 float32, face_index_N int64, barycentric_Nx3 float32)`: a point is
  `sum_k barycentric[k] * verts[faces[face_index, k]]`, its normal the unit normal of its face (right-handed
  with the face's winding). Zero-area faces are never chosen.
  """
  verts_Vx3 = np.asarray(verts_Vx3, dtype=np.float64)
  faces_Fx3 = np.asarray(faces_Fx3, dtype=np.int64)
  if num_points < 0:
    raise UserError(f"num_points must be non-negative, got {num_points}")
  corners_Fx3x3 = verts_Vx3[faces_Fx3]
  cross_Fx3 = np.cross(corners_Fx3x3[:, 1] - corners_Fx3x3[:, 0], corners_Fx3x3[:, 2] - corners_Fx3x3[:, 0])
  double_area_F = np.linalg.norm(cross_Fx3, axis=-1)
  total = double_area_F.sum()
  if not np.isfinite(total) or total <= 0:
    raise UserError("the mesh has no surface area to sample")
  rng = np.random.default_rng(seed)
  cdf_F = np.cumsum(double_area_F) / total
  # side='right' with u in [0, 1) never lands on a zero-area face (its cdf step has zero width).
  face_N = np.minimum(np.searchsorted(cdf_F, rng.random(num_points), side="right"), len(cdf_F) - 1)
  # Uniform on a triangle: fold the unit square's upper half back (r1 + r2 <= 1), no square roots needed.
  r_Nx2 = rng.random((num_points, 2))
  flip_N = r_Nx2.sum(axis=1) > 1.0
  r_Nx2[flip_N] = 1.0 - r_Nx2[flip_N]
  bary_Nx3 = np.stack([1.0 - r_Nx2[:, 0] - r_Nx2[:, 1], r_Nx2[:, 0], r_Nx2[:, 1]], axis=1)
  points_Nx3 = np.einsum("nk,nkc->nc", bary_Nx3, corners_Fx3x3[face_N])
  normals_Nx3 = cross_Fx3[face_N] / double_area_F[face_N, None]
  return (points_Nx3.astype(np.float32), normals_Nx3.astype(np.float32), face_N.astype(np.int64),
          bary_Nx3.astype(np.float32))


def interpolate_barycentric(values_VxC: np.ndarray, faces_Fx3: np.ndarray, face_index_N: np.ndarray,
                            barycentric_Nx3: np.ndarray) -> np.ndarray:
  """Per-vertex values carried to surface samples: `(..., V, C) -> (..., N, C)`.

  Leading axes (frames of an animation, a batch) are kept: with every frame's vertices this gives each sampled
  point's trajectory. Computed in float64, returned in the input's float type (float32 for integer input).
  """
  values = np.asarray(values_VxC)
  corner_Nx3 = np.asarray(faces_Fx3, dtype=np.int64)[np.asarray(face_index_N, dtype=np.int64)]
  gathered = np.take(values, corner_Nx3.reshape(-1), axis=-2)
  gathered = gathered.reshape(values.shape[:-2] + corner_Nx3.shape + values.shape[-1:])
  out = np.einsum("...nkc,nk->...nc", gathered.astype(np.float64), np.asarray(barycentric_Nx3, np.float64))
  return out.astype(values.dtype if np.issubdtype(values.dtype, np.floating) else np.float32)
