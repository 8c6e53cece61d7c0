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

import numpy as np
import pygltflib

from blarm_jax.errors import UserError
from blarm_jax.geometry import blend_world, nearest_rotation, quaternion_to_rotation
from blarm_jax.io import atomic
from blarm_jax.io.glb import (ARRAY_BUFFER, FLOAT, UBYTE, USHORT, GlbBuilder, add_mesh, add_skin, check_mesh,
                              float32_weights, key_quaternions, key_times, top_k_weights, trs_matrix, unit_normals)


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
  rest_verts_Vx3, faces_Fx3 = check_mesh(path, rest_verts_Vx3, faces_Fx3, vertex_colors, uv, texture)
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
  times_T = key_times(num_t, fps, path)

  # Skin attributes: joint j + offset is component j (offset 1 when joint 0 is the root bone).
  offset = 1 if has_root else 0
  num_joints = num_k + offset
  top_w_Vxk, top_idx_Vxk = top_k_weights(weights, max_influences)
  w32_Vxk = float32_weights(top_w_Vxk)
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

  builder = GlbBuilder(name)
  skin_attrs = {}
  joint_type = UBYTE if num_joints <= 256 else USHORT
  for s in range(max_influences // 4):
    sl = slice(4 * s, 4 * s + 4)
    skin_attrs[f"JOINTS_{s}"] = builder.accessor(joints_Vxk[:, sl], joint_type, target=ARRAY_BUFFER)
    skin_attrs[f"WEIGHTS_{s}"] = builder.accessor(w32_Vxk[:, sl], FLOAT, target=ARRAY_BUFFER)
  mesh = add_mesh(builder, f"{name}_mesh", rest_verts_Vx3.astype(np.float32), faces_Fx3, vertex_colors, uv,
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
  add_skin(builder, name, mesh, armature, bone_nodes,
            trs_matrix(np.tile(np.eye(3), (num_joints, 1, 1)), -all_centers))

  # One animation: LINEAR translation and rotation keys per bone, sharing one time accessor.
  time_acc = builder.accessor(times_T, FLOAT, bounds=True)
  samplers, channels = [], []
  tracks = [(bone_nodes[offset + k], local_trans32[:, k], local_quat_TxKx4[:, k]) for k in range(num_k)]
  if has_root:
    root_quat = key_quaternions(root_rot)
    tracks.insert(0, (bone_nodes[0], root_joint_trans_Tx3.astype(np.float32), root_quat))
  for node, trans_Tx3, quat_Tx4 in tracks:
    for target_path, values in (("translation", trans_Tx3), ("rotation", quat_Tx4)):
      samplers.append(pygltflib.AnimationSampler(input=time_acc, output=builder.accessor(values, FLOAT),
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
  _, faces_Fx3 = check_mesh(path, verts_TxVx3[0], faces_Fx3, vertex_colors, uv, texture)
  num_t = verts_TxVx3.shape[0]
  times_T = key_times(num_t, fps, path)
  builder = GlbBuilder(name)
  mesh = add_mesh(builder, f"{name}_mesh", verts_TxVx3[0], faces_Fx3, vertex_colors, uv, texture)
  if num_t > 1:
    prim = builder.gltf.meshes[mesh].primitives[0]
    base_normals = unit_normals(verts_TxVx3[0], faces_Fx3)
    digits = max(2, len(str(num_t - 1)))
    for t in range(1, num_t):
      target = pygltflib.Attributes()
      target.POSITION = builder.accessor(verts_TxVx3[t] - verts_TxVx3[0], FLOAT, target=ARRAY_BUFFER, bounds=True)
      if morph_normals:
        target.NORMAL = builder.accessor(unit_normals(verts_TxVx3[t], faces_Fx3) - base_normals, FLOAT,
                                         target=ARRAY_BUFFER)
      prim.targets.append(target)
    builder.gltf.meshes[mesh].weights = [0.0] * (num_t - 1)
    builder.gltf.meshes[mesh].extras = {"targetNames": [f"frame_{t:0{digits}d}" for t in range(1, num_t)]}
    weights_TxN = np.zeros((num_t, num_t - 1), np.float32)
    weights_TxN[np.arange(1, num_t), np.arange(num_t - 1)] = 1.0
  node = builder.node(pygltflib.Node(name=f"{name}_mesh", mesh=mesh), root=True)
  if num_t > 1:
    sampler = pygltflib.AnimationSampler(input=builder.accessor(times_T, FLOAT, bounds=True),
                                         output=builder.accessor(weights_TxN.reshape(-1), FLOAT),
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
  _, faces_Fx3 = check_mesh(folder, verts_TxVx3[0], faces_Fx3, vertex_colors, uv, texture)
  if os.path.exists(folder) and not os.path.isdir(folder):
    raise UserError("exists and is not a folder", folder)
  os.makedirs(folder, exist_ok=True)
  num_t = verts_TxVx3.shape[0]
  paths = []
  for t in range(num_t):
    builder = GlbBuilder(f"{name}_{t}")
    mesh = add_mesh(builder, f"{name}_mesh", verts_TxVx3[t], faces_Fx3, vertex_colors, uv, texture)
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
