"""The skinned GLB with a bone hierarchy (`blarm_jax.rig`): bones at the joints, parented, only those that deform.

Layout of the file: one armature node (the scene's root) holding the bone `root`; every other bone is a child of its
parent bone's node. Each bone node's rest TRS puts its local frame at its head with +Y along the bone (head ->
tail), so the inverse bind matrices are the inverses of those rest frames (rotation and translation). Each node's
`extras` carries `tail` (rest-pose end of the bone) and `components` (which of the input's components, numbered as
the flat rig's `component_NN`, were merged into it). The animation has a rotation channel per bone and a
translation channel only for the root and for bones that slide (`blarm_jax.rig.local_motion`). Keys are LINEAR, one
per frame at t / fps. The mesh node sits at the scene root with no transform (glTF skinning ignores it).

`write_rig_glb` reports, as `io.export.write_skinned_glb` does, the largest vertex distance between what a glTF
client computes from the file (float32 TRS, top-k weights) and the exact blend of the input's full weights and
component motions: here that includes what building the rig changed (pruned influences, dropped and merged
components: at most `RigConfig.blend_tolerance` of the diagonal, 0.1% by default) and the translations left out of
bones that do not slide (at most `RigConfig.slide_tolerance`, 0.01%).
"""

from __future__ import annotations

import os

import numpy as np
import pygltflib

from blarm_jax import rig as rig_lib
from blarm_jax.errors import UserError
from blarm_jax.geometry import blend_world, nearest_rotation, quaternion_to_rotation
from blarm_jax.io import atomic
from blarm_jax.io.export import ExportReport
from blarm_jax.io.glb import (ARRAY_BUFFER, FLOAT, UBYTE, USHORT, GlbBuilder, add_mesh, add_skin, check_mesh,
                              float32_weights, key_quaternions, key_times, top_k_weights)


def float32_quantizer(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """What a glTF reader sees of TRS keys over time: sign-continuous float32 quaternions, float32 translations."""
  return quaternion_to_rotation(key_quaternions(rot_Nx3x3)), np.asarray(trans_Nx3, np.float32).astype(np.float64)


def write_rig_glb(path: str | os.PathLike, rest_verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
                  weights_VxK: np.ndarray, world_rot_TxKx3x3: np.ndarray, world_trans_TxKx3: np.ndarray,
                  fps: float, *, vertex_colors: np.ndarray | None = None, uv: np.ndarray | None = None,
                  texture: np.ndarray | None = None, max_influences: int = 4, name: str = "blarm",
                  config: rig_lib.RigConfig = rig_lib.RigConfig()) -> tuple[ExportReport, rig_lib.Rig]:
  """Builds the rig of the components (`blarm_jax.rig.build_rig`) and writes it as a skinned GLB.

  Arguments as `io.export.write_skinned_glb` (world motions of the weighted components, the root's composed in).

  Returns:
    `(report, rig)`: the top-k error against the exact blend of the full input weights, and the rig written.
  """
  path = os.fspath(path)
  rest_verts_Vx3, faces_Fx3 = check_mesh(path, rest_verts_Vx3, faces_Fx3, vertex_colors, uv, texture)
  rest = rest_verts_Vx3.astype(np.float64)
  num_v = rest.shape[0]
  weights = np.asarray(weights_VxK, np.float64)
  rot = np.asarray(world_rot_TxKx3x3, np.float64)
  trans = np.asarray(world_trans_TxKx3, np.float64)
  if max_influences not in (4, 8):
    raise UserError(f"max_influences must be 4 or 8, got {max_influences}", path)
  if weights.ndim != 2 or weights.shape[0] != num_v or weights.shape[1] < 1:
    raise UserError(f"weights must have shape ({num_v}, K>=1), got {weights.shape}", path)
  num_k = weights.shape[1]
  if rot.ndim != 4 or rot.shape[1:] != (num_k, 3, 3) or rot.shape[0] < 1 or trans.shape != rot.shape[:3]:
    raise UserError(f"world motions must have shapes (T, {num_k}, 3, 3) and (T, {num_k}, 3), got {rot.shape} "
                    f"and {trans.shape}", path)
  if not all(np.all(np.isfinite(a)) for a in (weights, rot, trans, rest)):
    raise UserError("vertices, weights or transforms contain NaN or infinite values", path)
  if weights.min() < 0 or np.any(weights.sum(axis=1) <= 0):
    raise UserError("skinning weights must be non-negative with a positive sum per vertex", path)
  num_t = rot.shape[0]
  times_T = key_times(num_t, fps, path)
  weights = weights / weights.sum(axis=1, keepdims=True)
  rot = nearest_rotation(rot)

  rig = rig_lib.build_rig(rest, faces_Fx3, weights, rot, trans, config)
  diag = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0))) or 1.0
  motion = rig_lib.local_motion(rig.parents, rig.rest_world, rig.world_rot, rig.world_trans,
                                config.slide_tolerance * diag, quantize=float32_quantizer)
  num_b = rig.num_bones

  top_w_Vxk, top_idx_Vxk = top_k_weights(rig.weights, max_influences)
  w32_Vxk = float32_weights(top_w_Vxk)
  joints_Vxk = np.where(w32_Vxk > 0, top_idx_Vxk, 0)

  builder = GlbBuilder(name)
  skin_attrs = {}
  for s in range(max_influences // 4):
    sl = slice(4 * s, 4 * s + 4)
    skin_attrs[f"JOINTS_{s}"] = builder.accessor(joints_Vxk[:, sl], UBYTE if num_b <= 256 else USHORT,
                                                 target=ARRAY_BUFFER)
    skin_attrs[f"WEIGHTS_{s}"] = builder.accessor(w32_Vxk[:, sl], FLOAT, target=ARRAY_BUFFER)
  mesh = add_mesh(builder, f"{name}_mesh", rest_verts_Vx3.astype(np.float32), faces_Fx3, vertex_colors, uv,
                   texture, skin_attrs)

  armature = builder.node(pygltflib.Node(name=name), root=True)
  rest_quat_Bx4 = key_quaternions(motion.rest_local[:, :3, :3])
  bone_nodes = []
  for i in range(num_b):
    node = builder.node(pygltflib.Node(
        name=rig.names[i], translation=[float(v) for v in motion.rest_local[i, :3, 3].astype(np.float32)],
        rotation=[float(v) for v in rest_quat_Bx4[i]],
        extras={"tail": [float(v) for v in rig.tails[i]], "components": [int(c) + 1 for c in rig.components[i]]}))
    parent = armature if rig.parents[i] < 0 else bone_nodes[rig.parents[i]]
    builder.gltf.nodes[parent].children.append(node)
    bone_nodes.append(node)
  ibm_Bx4x4 = np.linalg.inv(motion.rest_world)
  add_skin(builder, name, mesh, armature, bone_nodes, ibm_Bx4x4)

  time_acc = builder.accessor(times_T, FLOAT, bounds=True)
  samplers, channels = [], []
  for i in range(num_b):
    tracks = [("rotation", key_quaternions(motion.local_rot[:, i]))]
    if motion.slides[i]:
      tracks.insert(0, ("translation", motion.local_trans[:, i].astype(np.float32)))
    for target_path, values in tracks:
      samplers.append(pygltflib.AnimationSampler(input=time_acc, output=builder.accessor(values, FLOAT),
                                                 interpolation=pygltflib.ANIM_LINEAR))
      channels.append(pygltflib.AnimationChannel(
          sampler=len(samplers) - 1, target=pygltflib.AnimationChannelTarget(node=bone_nodes[i], path=target_path)))
  builder.gltf.animations.append(pygltflib.Animation(name=f"{name}_motion", samplers=samplers, channels=channels))
  atomic.write_bytes(path, builder.to_bytes())

  # The file's skinning, as a client computes it, against the exact blend of the input's full weights.
  exact_TxVx3 = blend_world(rot, trans, weights, rest)
  skin_TxBx4x4 = motion.joint_world @ ibm_Bx4x4.astype(np.float32).astype(np.float64)[None]
  dense_w_VxB = np.zeros((num_v, num_b))
  np.add.at(dense_w_VxB, (np.arange(num_v)[:, None], top_idx_Vxk), w32_Vxk.astype(np.float64))
  file_TxVx3 = blend_world(skin_TxBx4x4[..., :3, :3], skin_TxBx4x4[..., :3, 3], dense_w_VxB,
                           rest_verts_Vx3.astype(np.float32))
  err = float(np.linalg.norm(file_TxVx3 - exact_TxVx3, axis=-1).max())
  lo, hi = exact_TxVx3.reshape(-1, 3).min(axis=0), exact_TxVx3.reshape(-1, 3).max(axis=0)
  report = ExportReport(path=path, num_frames=num_t, num_vertices=num_v, num_bones=num_b,
                        max_influences=max_influences, topk_max_error=err, bbox_diagonal=float(np.linalg.norm(hi - lo)))
  return report, rig
