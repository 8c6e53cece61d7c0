"""The GLB building blocks of the writers (`io.export`, `io.rig_export`): one binary glTF file assembled in memory
(`GlbBuilder`), the checks of a mesh's arrays, its triangle primitive with normals and appearance, skins, key times,
and the encodings of rotation keys and top-k skinning weights.

Conventions are those of `io.export`'s docstring.
"""

from __future__ import annotations

import cv2
import numpy as np
import pygltflib

from blarm_jax.errors import UserError
from blarm_jax.geometry import rotation_to_quaternion, sign_continuous, vertex_normals

FLOAT = pygltflib.FLOAT
UBYTE = pygltflib.UNSIGNED_BYTE
USHORT = pygltflib.UNSIGNED_SHORT
UINT = pygltflib.UNSIGNED_INT
ARRAY_BUFFER = pygltflib.ARRAY_BUFFER
ELEMENT_ARRAY_BUFFER = pygltflib.ELEMENT_ARRAY_BUFFER
_TYPE_BY_WIDTH = {1: pygltflib.SCALAR, 2: pygltflib.VEC2, 3: pygltflib.VEC3, 4: pygltflib.VEC4, 16: pygltflib.MAT4}


def unit_normals(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> np.ndarray:
  """glTF's NORMAL: unit float32 vertex normals, +z for a vertex on no (non-degenerate) face."""
  return vertex_normals(verts_Vx3, faces_Fx3, fallback="z").astype(np.float32)


def key_quaternions(rot_TxNx3x3: np.ndarray) -> np.ndarray:
  """glTF's rotation keys of rotations over time `(T, ..., 3, 3)`: float32 unit quaternions, sign-continuous in t."""
  quat = rotation_to_quaternion(rot_TxNx3x3)
  return sign_continuous(quat.reshape(quat.shape[0], -1, 4)).reshape(quat.shape).astype(np.float32)


def top_k_weights(weights_VxK: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
  """The k largest weights per vertex (descending), renormalized to sum 1, and their component indices.

  With fewer than k components the rest are padded with weight 0 (component index 0).
  """
  w = np.asarray(weights_VxK, dtype=np.float64)
  num_v, num_k = w.shape
  take = min(k, num_k)
  idx_Vxk = np.argsort(-w, axis=1, kind="stable")[:, :take]
  val_Vxk = np.take_along_axis(w, idx_Vxk, axis=1)
  val_Vxk = val_Vxk / val_Vxk.sum(axis=1, keepdims=True)
  if take < k:
    idx_Vxk = np.concatenate([idx_Vxk, np.zeros((num_v, k - take), np.int64)], axis=1)
    val_Vxk = np.concatenate([val_Vxk, np.zeros((num_v, k - take))], axis=1)
  return val_Vxk, idx_Vxk


def float32_weights(val_Vxk: np.ndarray) -> np.ndarray:
  """float32 weights whose float32 sum is 1 to rounding: the residual goes onto the largest weight."""
  w32 = val_Vxk.astype(np.float32)
  w32[:, 0] += (1.0 - w32.astype(np.float64).sum(axis=1)).astype(np.float32)
  return w32


def trs_matrix(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray) -> np.ndarray:
  out = np.zeros(rot_Nx3x3.shape[:-2] + (4, 4))
  out[..., :3, :3] = rot_Nx3x3
  out[..., :3, 3] = trans_Nx3
  out[..., 3, 3] = 1.0
  return out


# ----------------------------------------------------------------------------------------------- GLB builder


class GlbBuilder:
  """Collects binary data, buffer views and accessors for one GLB with a single buffer."""

  def __init__(self, name: str):
    self.gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="blarm_jax"))
    self.gltf.scene = 0
    self.gltf.scenes = [pygltflib.Scene(name=name, nodes=[])]
    self._blob = bytearray()

  def view(self, data: bytes, target: int | None = None) -> int:
    # 4-byte alignment of every view keeps every accessor (largest component: 4 bytes) aligned.
    self._blob.extend(b"\0" * (-len(self._blob) % 4))
    self.gltf.bufferViews.append(pygltflib.BufferView(
        buffer=0, byteOffset=len(self._blob), byteLength=len(data), target=target))
    self._blob.extend(data)
    return len(self.gltf.bufferViews) - 1

  def accessor(self, array: np.ndarray, component_type: int, *, target: int | None = None,
               normalized: bool = False, bounds: bool = False) -> int:
    """Adds an accessor of the (N, C) or (N,) array, stored as little-endian `component_type`."""
    dtype = {FLOAT: "<f4", UBYTE: "u1", USHORT: "<u2", UINT: "<u4"}[component_type]
    data = np.ascontiguousarray(array, dtype=dtype)
    count = data.shape[0]
    width = int(np.prod(data.shape[1:])) if data.ndim > 1 else 1
    acc = pygltflib.Accessor(bufferView=self.view(data.tobytes(), target), componentType=component_type,
                             count=count, type=_TYPE_BY_WIDTH[width], normalized=normalized or None)
    if bounds:
      flat = data.reshape(count, width)
      acc.min = [float(v) for v in flat.min(axis=0)]
      acc.max = [float(v) for v in flat.max(axis=0)]
    self.gltf.accessors.append(acc)
    return len(self.gltf.accessors) - 1

  def node(self, node: pygltflib.Node, root: bool = False) -> int:
    self.gltf.nodes.append(node)
    index = len(self.gltf.nodes) - 1
    if root:
      self.gltf.scenes[0].nodes.append(index)
    return index

  def material(self, name: str, texture_rgb: np.ndarray | None, vertex_alpha: bool) -> int:
    """A matte material; with a texture, the PNG-encoded image as base color."""
    pbr = pygltflib.PbrMetallicRoughness(metallicFactor=0.0, roughnessFactor=1.0)
    alpha_mode = "BLEND" if vertex_alpha else "OPAQUE"
    if texture_rgb is not None:
      image = np.ascontiguousarray(texture_rgb, dtype=np.uint8)
      if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
      code = cv2.COLOR_RGBA2BGRA if image.shape[-1] == 4 else cv2.COLOR_RGB2BGR
      ok, png = cv2.imencode(".png", cv2.cvtColor(image, code))
      if not ok:
        raise UserError("could not PNG-encode the texture")
      self.gltf.images.append(pygltflib.Image(bufferView=self.view(png.tobytes()), mimeType="image/png"))
      self.gltf.samplers.append(pygltflib.Sampler(magFilter=pygltflib.LINEAR,
                                                  minFilter=pygltflib.LINEAR_MIPMAP_LINEAR,
                                                  wrapS=pygltflib.REPEAT, wrapT=pygltflib.REPEAT))
      self.gltf.textures.append(pygltflib.Texture(source=len(self.gltf.images) - 1,
                                                  sampler=len(self.gltf.samplers) - 1))
      pbr.baseColorTexture = pygltflib.TextureInfo(index=len(self.gltf.textures) - 1)
      if image.shape[-1] == 4 and int(image[..., 3].min()) < 255:
        alpha_mode = "BLEND"
    self.gltf.materials.append(pygltflib.Material(name=name, pbrMetallicRoughness=pbr, alphaMode=alpha_mode,
                                                  doubleSided=True))
    return len(self.gltf.materials) - 1

  def to_bytes(self) -> bytes:
    self._blob.extend(b"\0" * (-len(self._blob) % 4))
    self.gltf.buffers = [pygltflib.Buffer(byteLength=len(self._blob))]
    self.gltf.set_binary_blob(bytes(self._blob))
    return b"".join(self.gltf.save_to_bytes())


def check_mesh(path, verts_Vx3, faces_Fx3, vertex_colors, uv, texture) -> tuple[np.ndarray, np.ndarray]:
  verts_Vx3 = np.asarray(verts_Vx3)
  faces_Fx3 = np.asarray(faces_Fx3)
  if verts_Vx3.ndim != 2 or verts_Vx3.shape[1] != 3 or verts_Vx3.shape[0] < 3:
    raise UserError(f"vertices must have shape (V>=3, 3), got {verts_Vx3.shape}", path)
  num_v = verts_Vx3.shape[0]
  if faces_Fx3.ndim != 2 or faces_Fx3.shape[1] != 3 or faces_Fx3.shape[0] < 1:
    raise UserError(f"faces must have shape (F>=1, 3), got {faces_Fx3.shape}", path)
  if faces_Fx3.min() < 0 or faces_Fx3.max() >= num_v:
    raise UserError(f"face indices must lie in [0, {num_v}), got [{faces_Fx3.min()}, {faces_Fx3.max()}]", path)
  if vertex_colors is not None and (np.shape(vertex_colors)[0] != num_v or np.shape(vertex_colors)[-1] not in (3, 4)):
    raise UserError(f"vertex_colors must have shape ({num_v}, 3|4), got {np.shape(vertex_colors)}", path)
  if uv is not None and np.shape(uv) != (num_v, 2):
    raise UserError(f"uv must have shape ({num_v}, 2), got {np.shape(uv)}", path)
  if texture is not None and uv is None:
    raise UserError("a texture needs uv coordinates", path)
  if texture is not None and (np.ndim(texture) not in (2, 3) or (np.ndim(texture) == 3 and np.shape(texture)[-1] not in (3, 4))):
    raise UserError(f"texture must have shape (H, W, 3|4), got {np.shape(texture)}", path)
  return verts_Vx3, faces_Fx3.astype(np.int64)


def add_mesh(builder: GlbBuilder, name: str, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
              vertex_colors, uv, texture, extra_attributes: dict[str, int] | None = None) -> int:
  """Adds one triangle primitive (positions, normals, appearance, optional skin attributes); returns the mesh."""
  num_v = verts_Vx3.shape[0]
  attrs = pygltflib.Attributes()
  attrs.POSITION = builder.accessor(verts_Vx3, FLOAT, target=ARRAY_BUFFER, bounds=True)
  attrs.NORMAL = builder.accessor(unit_normals(verts_Vx3, faces_Fx3), FLOAT, target=ARRAY_BUFFER)
  vertex_alpha = False
  if texture is not None:
    attrs.TEXCOORD_0 = builder.accessor(np.asarray(uv, np.float32), FLOAT, target=ARRAY_BUFFER)
  elif vertex_colors is not None:
    colors = np.asarray(vertex_colors, dtype=np.uint8)
    if colors.shape[-1] == 3:
      colors = np.concatenate([colors, np.full((num_v, 1), 255, np.uint8)], axis=1)
    vertex_alpha = int(colors[:, 3].min()) < 255
    # RGBA bytes: a VEC3 of bytes would break the 4-byte alignment glTF requires of vertex attributes.
    attrs.COLOR_0 = builder.accessor(colors, UBYTE, target=ARRAY_BUFFER, normalized=True)
  for key, value in (extra_attributes or {}).items():
    setattr(attrs, key, value)
  index_type = USHORT if num_v <= 65535 else UINT
  indices = builder.accessor(faces_Fx3.reshape(-1), index_type, target=ELEMENT_ARRAY_BUFFER, bounds=True)
  material = builder.material(f"{name}_material", texture, vertex_alpha)
  builder.gltf.meshes.append(pygltflib.Mesh(name=name, primitives=[
      pygltflib.Primitive(attributes=attrs, indices=indices, material=material, mode=pygltflib.TRIANGLES)]))
  return len(builder.gltf.meshes) - 1


def key_times(num_frames: int, fps: float, path) -> np.ndarray:
  if not (np.isfinite(fps) and fps > 0):
    raise UserError(f"fps must be positive, got {fps}", path)
  return (np.arange(num_frames, dtype=np.float64) / fps).astype(np.float32)


def add_skin(builder: GlbBuilder, name: str, mesh: int, armature: int, bone_nodes: list[int],
              ibm_Jx4x4: np.ndarray) -> None:
  """The skin (joints `bone_nodes`, inverse bind matrices `ibm_Jx4x4`) and the skinned mesh node at the scene root."""
  # glTF matrices are column-major: the transpose of numpy's row-major flattening.
  ibm_acc = builder.accessor(np.swapaxes(ibm_Jx4x4, -1, -2).reshape(len(bone_nodes), 16), FLOAT)
  builder.gltf.skins.append(pygltflib.Skin(name=f"{name}_skin", joints=bone_nodes, inverseBindMatrices=ibm_acc,
                                           skeleton=armature))
  builder.node(pygltflib.Node(name=f"{name}_mesh", mesh=mesh, skin=0), root=True)
