"""Writers for results: a skinned (rigged) GLB, a morph-target GLB, per-frame meshes and an animation .npz.

Conventions shared by every writer here:
- Positions are written as given (world space of the caller); rotations act on column vectors, x' = R x + t.
- `uv` follows glTF's TEXCOORD_0 convention: (0, 0) is the top-left corner of `texture`, whose row 0 is the
  image's top row (numpy image order). It is written unchanged.
- `vertex_colors` (V, 3|4) uint8 become COLOR_0 as normalized RGBA bytes (alpha 255 when absent); a texture wins
  over vertex colors when both are given, as glTF multiplies them and the texture is the original appearance.
- Every file is written atomically (`blarm_jax.io.atomic`): it appears whole under its final name or not at all.

The skinned GLB is a real rig. Each weighted component is one bone (a joint node); the bones sit under one
armature node. Each bone's rest pose is placed at the weighted centroid of the vertices it drives (with the
matching inverse bind matrix, a pure translation), so the rig looks like a rig in Blender and three.js instead of a
pile of bones at the origin. Optionally the root component is its own bone (the parent of all others), carrying
the global motion, and the other bones carry their root-relative motion: grabbing the root moves the whole object.
glTF skinning computes  v' = sum_j w_j (jointWorld_j IBM_j) v  and ignores the mesh node's own transform, so the
mesh node sits at the scene root with no transform.
"""

from __future__ import annotations

import dataclasses
import os
import re

import cv2
import numpy as np
import pygltflib

from blarm_jax.errors import UserError
from blarm_jax.geometry import (blend_world, nearest_rotation, quaternion_to_rotation, rotation_to_quaternion,
                                sign_continuous, vertex_normals)
from blarm_jax.io import atomic

_FLOAT = pygltflib.FLOAT
_UBYTE = pygltflib.UNSIGNED_BYTE
_USHORT = pygltflib.UNSIGNED_SHORT
_UINT = pygltflib.UNSIGNED_INT
_ARRAY_BUFFER = pygltflib.ARRAY_BUFFER
_ELEMENT_ARRAY_BUFFER = pygltflib.ELEMENT_ARRAY_BUFFER
_TYPE_BY_WIDTH = {1: pygltflib.SCALAR, 2: pygltflib.VEC2, 3: pygltflib.VEC3, 4: pygltflib.VEC4, 16: pygltflib.MAT4}


@dataclasses.dataclass(frozen=True)
class ExportReport:
  """What `write_skinned_glb` wrote and how far its top-k skinning is from the exact blend.

  `topk_max_error` is the largest vertex distance, over all frames and vertices, between what a glTF client
  computes from the file (float32 data, top-k renormalized weights, quaternions) and the exact blend of the full
  weights with the given transforms, evaluated in float64. `bbox_diagonal` is the diagonal of the bounding box of
  the exact animated vertices over all frames.
  """

  path: str
  num_frames: int
  num_vertices: int
  num_bones: int
  max_influences: int
  topk_max_error: float
  bbox_diagonal: float

  @property
  def relative_error(self) -> float:
    """`topk_max_error` as a fraction of the bounding-box diagonal."""
    return self.topk_max_error / self.bbox_diagonal if self.bbox_diagonal > 0 else self.topk_max_error


# ----------------------------------------------------------------------------------------------- small math


def _unit_normals(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> np.ndarray:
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


def _float32_weights(val_Vxk: np.ndarray) -> np.ndarray:
  """float32 weights whose float32 sum is 1 to rounding: the residual goes onto the largest weight."""
  w32 = val_Vxk.astype(np.float32)
  w32[:, 0] += (1.0 - w32.astype(np.float64).sum(axis=1)).astype(np.float32)
  return w32


def _trs_matrix(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray) -> np.ndarray:
  out = np.zeros(rot_Nx3x3.shape[:-2] + (4, 4))
  out[..., :3, :3] = rot_Nx3x3
  out[..., :3, 3] = trans_Nx3
  out[..., 3, 3] = 1.0
  return out


# ----------------------------------------------------------------------------------------------- GLB builder


class _GlbBuilder:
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
    dtype = {_FLOAT: "<f4", _UBYTE: "u1", _USHORT: "<u2", _UINT: "<u4"}[component_type]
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


def _check_mesh(path, verts_Vx3, faces_Fx3, vertex_colors, uv, texture) -> tuple[np.ndarray, np.ndarray]:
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


def _add_mesh(builder: _GlbBuilder, name: str, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
              vertex_colors, uv, texture, extra_attributes: dict[str, int] | None = None) -> int:
  """Adds one triangle primitive (positions, normals, appearance, optional skin attributes); returns the mesh."""
  num_v = verts_Vx3.shape[0]
  attrs = pygltflib.Attributes()
  attrs.POSITION = builder.accessor(verts_Vx3, _FLOAT, target=_ARRAY_BUFFER, bounds=True)
  attrs.NORMAL = builder.accessor(_unit_normals(verts_Vx3, faces_Fx3), _FLOAT, target=_ARRAY_BUFFER)
  vertex_alpha = False
  if texture is not None:
    attrs.TEXCOORD_0 = builder.accessor(np.asarray(uv, np.float32), _FLOAT, target=_ARRAY_BUFFER)
  elif vertex_colors is not None:
    colors = np.asarray(vertex_colors, dtype=np.uint8)
    if colors.shape[-1] == 3:
      colors = np.concatenate([colors, np.full((num_v, 1), 255, np.uint8)], axis=1)
    vertex_alpha = int(colors[:, 3].min()) < 255
    # RGBA bytes: a VEC3 of bytes would break the 4-byte alignment glTF requires of vertex attributes.
    attrs.COLOR_0 = builder.accessor(colors, _UBYTE, target=_ARRAY_BUFFER, normalized=True)
  for key, value in (extra_attributes or {}).items():
    setattr(attrs, key, value)
  index_type = _USHORT if num_v <= 65535 else _UINT
  indices = builder.accessor(faces_Fx3.reshape(-1), index_type, target=_ELEMENT_ARRAY_BUFFER, bounds=True)
  material = builder.material(f"{name}_material", texture, vertex_alpha)
  builder.gltf.meshes.append(pygltflib.Mesh(name=name, primitives=[
      pygltflib.Primitive(attributes=attrs, indices=indices, material=material, mode=pygltflib.TRIANGLES)]))
  return len(builder.gltf.meshes) - 1


def _key_times(num_frames: int, fps: float, path) -> np.ndarray:
  if not (np.isfinite(fps) and fps > 0):
    raise UserError(f"fps must be positive, got {fps}", path)
  return (np.arange(num_frames, dtype=np.float64) / fps).astype(np.float32)


# ----------------------------------------------------------------------------------------------- skinned GLB


def _bone_centers(rest_Vx3: np.ndarray, weights_Vxk: np.ndarray, idx_Vxk: np.ndarray, num_bones: int) -> np.ndarray:
  """Weighted centroid of the vertices each bone drives (exported weights); unused bones: the box center."""
  mass_K = np.zeros(num_bones)
  moment_Kx3 = np.zeros((num_bones, 3))
  for slot in range(idx_Vxk.shape[1]):
    np.add.at(mass_K, idx_Vxk[:, slot], weights_Vxk[:, slot])
    np.add.at(moment_Kx3, idx_Vxk[:, slot], weights_Vxk[:, slot, None] * rest_Vx3)
  box_center_3 = (rest_Vx3.min(axis=0) + rest_Vx3.max(axis=0)) / 2
  used_K = mass_K > 1e-12
  centers_Kx3 = np.tile(box_center_3, (num_bones, 1))
  centers_Kx3[used_K] = moment_Kx3[used_K] / mass_K[used_K, None]
  return centers_Kx3


def _add_skin(builder: _GlbBuilder, name: str, mesh: int, armature: int, bone_nodes: list[int],
              ibm_Jx4x4: np.ndarray) -> None:
  """The skin (joints `bone_nodes`, inverse bind matrices `ibm_Jx4x4`) and the skinned mesh node at the scene root."""
  # glTF matrices are column-major: the transpose of numpy's row-major flattening.
  ibm_acc = builder.accessor(np.swapaxes(ibm_Jx4x4, -1, -2).reshape(len(bone_nodes), 16), _FLOAT)
  builder.gltf.skins.append(pygltflib.Skin(name=f"{name}_skin", joints=bone_nodes, inverseBindMatrices=ibm_acc,
                                           skeleton=armature))
  builder.node(pygltflib.Node(name=f"{name}_mesh", mesh=mesh, skin=0), root=True)


def write_skinned_glb(path: str | os.PathLike, rest_verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
                      weights_VxK: np.ndarray, world_rot_TxKx3x3: np.ndarray, world_trans_TxKx3: np.ndarray,
                      fps: float, *, vertex_colors: np.ndarray | None = None, uv: np.ndarray | None = None,
                      texture: np.ndarray | None = None, max_influences: int = 4, name: str = "blarm",
                      root_rot_Tx3x3: np.ndarray | None = None,
                      root_trans_Tx3: np.ndarray | None = None) -> ExportReport:
  """Writes a rigged GLB: one bone per weighted component, TRS keys per frame, top-k vertex influences.

  The bones reproduce the world transforms `x -> R_tk x + t_tk` of the components (see
  `blarm_jax.ops.skinning.component_world_transforms`). With `root_rot_Tx3x3`/`root_trans_Tx3` (the root
  component's transform) a root bone carrying that motion becomes the parent of every component bone, whose keys are
  then root-relative; the skinned result is the same. Keys are LINEAR, one per frame at t / fps; rotations are
  unit quaternions made sign-continuous over time. Each vertex keeps its `max_influences` (4 or 8) largest weights,
  renormalized (JOINTS_0/WEIGHTS_0, plus JOINTS_1/WEIGHTS_1 for 8).

  Returns:
    An `ExportReport` with the top-k error against the exact blend of the full weights.
  """
  path = os.fspath(path)
  rest_verts_Vx3, faces_Fx3 = _check_mesh(path, rest_verts_Vx3, faces_Fx3, vertex_colors, uv, texture)
  rest = rest_verts_Vx3.astype(np.float64)
  num_v = rest.shape[0]
  weights = np.asarray(weights_VxK, dtype=np.float64)
  rot = np.asarray(world_rot_TxKx3x3, dtype=np.float64)
  trans = np.asarray(world_trans_TxKx3, dtype=np.float64)
  if max_influences not in (4, 8):
    raise UserError(f"max_influences must be 4 or 8, got {max_influences}", path)
  if weights.ndim != 2 or weights.shape[0] != num_v or weights.shape[1] < 1:
    raise UserError(f"weights must have shape ({num_v}, K>=1), got {weights.shape}", path)
  num_k = weights.shape[1]
  if rot.ndim != 4 or rot.shape[1:] != (num_k, 3, 3) or rot.shape[0] < 1:
    raise UserError(f"world rotations must have shape (T, {num_k}, 3, 3), got {rot.shape}", path)
  num_t = rot.shape[0]
  if trans.shape != (num_t, num_k, 3):
    raise UserError(f"world translations must have shape ({num_t}, {num_k}, 3), got {trans.shape}", path)
  if not (np.all(np.isfinite(weights)) and np.all(np.isfinite(rot)) and np.all(np.isfinite(trans))
          and np.all(np.isfinite(rest))):
    raise UserError("vertices, weights or transforms contain NaN or infinite values", path)
  if weights.min() < 0:
    raise UserError("skinning weights must be non-negative", path)
  if np.any(weights.sum(axis=1) <= 0):
    raise UserError(f"vertex {int(np.argmin(weights.sum(axis=1)))} has no skinning weight", path)
  has_root = root_rot_Tx3x3 is not None or root_trans_Tx3 is not None
  if has_root:
    root_rot = np.asarray(root_rot_Tx3x3 if root_rot_Tx3x3 is not None else np.tile(np.eye(3), (num_t, 1, 1)),
                          dtype=np.float64)
    root_trans = np.asarray(root_trans_Tx3 if root_trans_Tx3 is not None else np.zeros((num_t, 3)),
                            dtype=np.float64)
    if root_rot.shape != (num_t, 3, 3) or root_trans.shape != (num_t, 3):
      raise UserError(f"root transform must have shapes ({num_t}, 3, 3) and ({num_t}, 3), got "
                      f"{root_rot.shape} and {root_trans.shape}", path)
  times_T = _key_times(num_t, fps, path)

  # Skin attributes: joint j + offset is component j (offset 1 when joint 0 is the root bone).
  offset = 1 if has_root else 0
  num_joints = num_k + offset
  top_w_Vxk, top_idx_Vxk = top_k_weights(weights, max_influences)
  w32_Vxk = _float32_weights(top_w_Vxk)
  # Unused slots point at joint 0: the validator (and the spec's advice) wants zero weights on joint 0.
  joints_Vxk = np.where(w32_Vxk > 0, top_idx_Vxk + offset, 0)

  # Bone rests at centroids: jointWorld_k(t) = M_k(t) T(c_k) so that jointWorld_k IBM_k = M_k with IBM_k = T(-c_k).
  centers_Kx3 = _bone_centers(rest, top_w_Vxk, top_idx_Vxk, num_k).astype(np.float32).astype(np.float64)
  world_rot = nearest_rotation(rot)
  joint_world_trans_TxKx3 = np.einsum("tkij,kj->tki", world_rot, centers_Kx3) + trans
  if has_root:
    root_center_3 = ((rest.min(axis=0) + rest.max(axis=0)) / 2).astype(np.float32).astype(np.float64)
    root_rot = nearest_rotation(root_rot)
    root_joint_trans_Tx3 = root_rot @ root_center_3 + root_trans
    # Local of a child under the root joint: (M_0 T(c_0))^-1 M_k T(c_k).
    inv_rot_Tx3x3 = np.swapaxes(root_rot, -1, -2)
    local_rot = np.einsum("tij,tkjl->tkil", inv_rot_Tx3x3, world_rot)
    local_trans = np.einsum("tij,tkj->tki", inv_rot_Tx3x3, joint_world_trans_TxKx3 - root_joint_trans_Tx3[:, None])
  else:
    local_rot, local_trans = world_rot, joint_world_trans_TxKx3
  local_quat_TxKx4 = key_quaternions(local_rot)
  local_trans32 = local_trans.astype(np.float32)

  builder = _GlbBuilder(name)
  skin_attrs = {}
  joint_type = _UBYTE if num_joints <= 256 else _USHORT
  for s in range(max_influences // 4):
    sl = slice(4 * s, 4 * s + 4)
    skin_attrs[f"JOINTS_{s}"] = builder.accessor(joints_Vxk[:, sl], joint_type, target=_ARRAY_BUFFER)
    skin_attrs[f"WEIGHTS_{s}"] = builder.accessor(w32_Vxk[:, sl], _FLOAT, target=_ARRAY_BUFFER)
  mesh = _add_mesh(builder, f"{name}_mesh", rest_verts_Vx3.astype(np.float32), faces_Fx3, vertex_colors, uv,
                   texture, skin_attrs)

  armature = builder.node(pygltflib.Node(name=name), root=True)
  bone_nodes = []
  if has_root:
    root_node = builder.node(pygltflib.Node(name="root", translation=[float(v) for v in root_center_3]))
    builder.gltf.nodes[armature].children.append(root_node)
    bone_nodes.append(root_node)
  parent = bone_nodes[0] if has_root else armature
  digits = max(2, len(str(num_k)))
  for k in range(num_k):
    rest_t = centers_Kx3[k] - (root_center_3 if has_root else 0.0)
    node = builder.node(pygltflib.Node(name=f"component_{k + 1:0{digits}d}",
                                       translation=[float(v) for v in rest_t]))
    builder.gltf.nodes[parent].children.append(node)
    bone_nodes.append(node)
  all_centers = np.concatenate([root_center_3[None], centers_Kx3]) if has_root else centers_Kx3
  _add_skin(builder, name, mesh, armature, bone_nodes,
            _trs_matrix(np.tile(np.eye(3), (num_joints, 1, 1)), -all_centers))

  # One animation: LINEAR translation and rotation keys per bone, sharing one time accessor.
  time_acc = builder.accessor(times_T, _FLOAT, bounds=True)
  samplers, channels = [], []
  tracks = [(bone_nodes[offset + k], local_trans32[:, k], local_quat_TxKx4[:, k]) for k in range(num_k)]
  if has_root:
    root_quat = key_quaternions(root_rot)
    tracks.insert(0, (bone_nodes[0], root_joint_trans_Tx3.astype(np.float32), root_quat))
  for node, trans_Tx3, quat_Tx4 in tracks:
    for target_path, values in (("translation", trans_Tx3), ("rotation", quat_Tx4)):
      samplers.append(pygltflib.AnimationSampler(input=time_acc, output=builder.accessor(values, _FLOAT),
                                                 interpolation=pygltflib.ANIM_LINEAR))
      channels.append(pygltflib.AnimationChannel(
          sampler=len(samplers) - 1, target=pygltflib.AnimationChannelTarget(node=node, path=target_path)))
  builder.gltf.animations.append(pygltflib.Animation(name=f"{name}_motion", samplers=samplers, channels=channels))

  glb = builder.to_bytes()
  atomic.write_bytes(path, glb)

  # Error of the file's skinning (as a glTF client computes it from the float32 data) against the exact blend.
  exact_TxVx3 = blend_world(rot, trans, weights, rest)
  if has_root:
    parent_rot, parent_trans = quaternion_to_rotation(root_quat), root_joint_trans_Tx3.astype(np.float32)
    joint_rot = np.einsum("tij,tkjl->tkil", parent_rot, quaternion_to_rotation(local_quat_TxKx4))
    joint_trans = np.einsum("tij,tkj->tki", parent_rot, local_trans32) + parent_trans[:, None]
  else:
    joint_rot, joint_trans = quaternion_to_rotation(local_quat_TxKx4), local_trans32.astype(np.float64)
  skin_trans = joint_trans - np.einsum("tkij,kj->tki", joint_rot, centers_Kx3)
  dense_w_VxK = np.zeros((num_v, num_k))
  np.add.at(dense_w_VxK, (np.arange(num_v)[:, None], top_idx_Vxk), w32_Vxk.astype(np.float64))
  file_TxVx3 = blend_world(joint_rot, skin_trans, dense_w_VxK, rest_verts_Vx3.astype(np.float32))
  err = float(np.linalg.norm(file_TxVx3 - exact_TxVx3, axis=-1).max())
  lo, hi = exact_TxVx3.reshape(-1, 3).min(axis=0), exact_TxVx3.reshape(-1, 3).max(axis=0)
  return ExportReport(path=path, num_frames=num_t, num_vertices=num_v, num_bones=num_joints,
                      max_influences=max_influences, topk_max_error=err,
                      bbox_diagonal=float(np.linalg.norm(hi - lo)))


# ----------------------------------------------------------------------------------------------- morph GLB


def _check_frames(path, verts_TxVx3) -> np.ndarray:
  verts_TxVx3 = np.asarray(verts_TxVx3)
  if verts_TxVx3.ndim != 3 or verts_TxVx3.shape[0] < 1 or verts_TxVx3.shape[2] != 3:
    raise UserError(f"vertices must have shape (T>=1, V, 3), got {verts_TxVx3.shape}", path)
  if not np.all(np.isfinite(verts_TxVx3)):
    raise UserError("vertices contain NaN or infinite values", path)
  return verts_TxVx3.astype(np.float32)


def write_morph_glb(path: str | os.PathLike, verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, fps: float, *,
                    vertex_colors: np.ndarray | None = None, uv: np.ndarray | None = None,
                    texture: np.ndarray | None = None, name: str = "blarm", morph_normals: bool = True) -> str:
  """Writes a GLB whose base mesh is frame 0 and whose morph target t (t >= 1) is frame t minus frame 0.

  A weights animation with one LINEAR key per frame (at t / fps) makes exactly target t active at frame t (all
  zero at frame 0), so the vertices at key times are the input frames exactly; between keys the vertices move
  linearly from one frame to the next. With `morph_normals`, targets also carry normal deltas so shading follows.
  """
  path = os.fspath(path)
  verts_TxVx3 = _check_frames(path, verts_TxVx3)
  _, faces_Fx3 = _check_mesh(path, verts_TxVx3[0], faces_Fx3, vertex_colors, uv, texture)
  num_t = verts_TxVx3.shape[0]
  times_T = _key_times(num_t, fps, path)
  builder = _GlbBuilder(name)
  mesh = _add_mesh(builder, f"{name}_mesh", verts_TxVx3[0], faces_Fx3, vertex_colors, uv, texture)
  if num_t > 1:
    prim = builder.gltf.meshes[mesh].primitives[0]
    base_normals = _unit_normals(verts_TxVx3[0], faces_Fx3)
    digits = max(2, len(str(num_t - 1)))
    for t in range(1, num_t):
      target = pygltflib.Attributes()
      target.POSITION = builder.accessor(verts_TxVx3[t] - verts_TxVx3[0], _FLOAT, target=_ARRAY_BUFFER, bounds=True)
      if morph_normals:
        target.NORMAL = builder.accessor(_unit_normals(verts_TxVx3[t], faces_Fx3) - base_normals, _FLOAT,
                                         target=_ARRAY_BUFFER)
      prim.targets.append(target)
    builder.gltf.meshes[mesh].weights = [0.0] * (num_t - 1)
    builder.gltf.meshes[mesh].extras = {"targetNames": [f"frame_{t:0{digits}d}" for t in range(1, num_t)]}
    weights_TxN = np.zeros((num_t, num_t - 1), np.float32)
    weights_TxN[np.arange(1, num_t), np.arange(num_t - 1)] = 1.0
  node = builder.node(pygltflib.Node(name=f"{name}_mesh", mesh=mesh), root=True)
  if num_t > 1:
    sampler = pygltflib.AnimationSampler(input=builder.accessor(times_T, _FLOAT, bounds=True),
                                         output=builder.accessor(weights_TxN.reshape(-1), _FLOAT),
                                         interpolation=pygltflib.ANIM_LINEAR)
    channel = pygltflib.AnimationChannel(sampler=0, target=pygltflib.AnimationChannelTarget(node=node, path="weights"))
    builder.gltf.animations.append(pygltflib.Animation(name=f"{name}_motion", samplers=[sampler], channels=[channel]))
  atomic.write_bytes(path, builder.to_bytes())
  return path


# ----------------------------------------------------------------------------------------------- per-frame meshes

_FRAME_FILE = re.compile(r"^mesh_(\d+)\.glb$")


def frame_mesh_name(index: int, num_frames: int) -> str:
  """`mesh_00.glb`, `mesh_01.glb`, ...: two digits, more when the frame count needs them."""
  return f"mesh_{index:0{max(2, len(str(num_frames - 1)))}d}.glb"


def write_frame_meshes(folder: str | os.PathLike, verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, *,
                       vertex_colors: np.ndarray | None = None, uv: np.ndarray | None = None,
                       texture: np.ndarray | None = None, name: str = "blarm") -> list[str]:
  """Writes one static GLB per frame (ActionBench's layout), vertex order and count as given.

  Stale `mesh_NN.glb` files of an earlier, longer (or differently numbered) export in the same folder are removed
  after the new ones are written, so a folder always holds exactly one sequence.
  """
  folder = os.fspath(folder)
  verts_TxVx3 = _check_frames(folder, verts_TxVx3)
  _, faces_Fx3 = _check_mesh(folder, verts_TxVx3[0], faces_Fx3, vertex_colors, uv, texture)
  if os.path.exists(folder) and not os.path.isdir(folder):
    raise UserError("exists and is not a folder", folder)
  os.makedirs(folder, exist_ok=True)
  num_t = verts_TxVx3.shape[0]
  paths = []
  for t in range(num_t):
    builder = _GlbBuilder(f"{name}_{t}")
    mesh = _add_mesh(builder, f"{name}_mesh", verts_TxVx3[t], faces_Fx3, vertex_colors, uv, texture)
    builder.node(pygltflib.Node(name=f"{name}_mesh", mesh=mesh), root=True)
    out = os.path.join(folder, frame_mesh_name(t, num_t))
    atomic.write_bytes(out, builder.to_bytes())
    paths.append(out)
  keep = {os.path.basename(p) for p in paths}
  for entry in os.listdir(folder):
    if _FRAME_FILE.match(entry) and entry not in keep:
      os.remove(os.path.join(folder, entry))
  return paths


# ----------------------------------------------------------------------------------------------- npz


def write_animation_npz(path: str | os.PathLike, rotations: np.ndarray, translations: np.ndarray,
                        weights: np.ndarray, vertices: np.ndarray, faces: np.ndarray, fps: float,
                        **extra: np.ndarray) -> str:
  """Writes the raw prediction (`rotations (T,J,3,3)`, `translations (T,J,3)`, `weights (V,K)`, `vertices
  (T,V,3)`, `faces (F,3)`, `fps`) plus any extra arrays to a compressed .npz without pickled objects."""
  path = os.fspath(path)
  arrays = {"rotations": rotations, "translations": translations, "weights": weights, "vertices": vertices,
            "faces": faces, "fps": np.float64(fps)}
  for key, value in extra.items():
    if key in arrays:
      raise UserError(f"extra array '{key}' clashes with a standard key", path)
    arrays[key] = value
  out = {}
  for key, value in arrays.items():
    try:
      arr = np.asarray(value)
    except ValueError:
      arr = np.asarray(None)
    if arr.dtype == object:
      raise UserError(f"array '{key}' is not numeric or string data (it would need pickling)", path)
    out[key] = arr
  with atomic.atomic_path(path) as tmp:
    with open(tmp, "wb") as fh:
      np.savez_compressed(fh, **out)
  return path
