"""From blended rigid components to a skeleton: bones at the joints, in a hierarchy, only the ones that move something.

The input is what the skinned export receives: rest vertices `x_v` (V, 3), skinning weights `w_vk` (V, K) and
each component's world motion `G_k(t) = (R_tk, t_tk)` (rest pose -> frame t, the root component already composed
in), so that the animation is the blend  y_tv = sum_k w_vk G_k(t) x_v.  `build_rig` turns them into a tree of B <= K
bones (`Rig`), in these steps (thresholds in `RigConfig`; lengths are fractions of the rest pose's bounding-box
diagonal `diag`):

1. Influences. Weights below `min_influence` are dropped and each vertex renormalized over the rest (its largest
   weight is always kept).
2. Negligible components. A component whose total weight is below `min_mass_fraction * V` is dropped: its weights
   go to the kept component whose motion follows its own best on its vertices (least squares over the clip), so
   each vertex's weights still sum to one and move it nearly as before.
3. Components that move together. Component b is folded into a touching component a (weights added, a's motion
   kept) while that moves no vertex in any frame by more than `merge_tolerance * diag`; the cost of the fold is
   exactly  max_{t,v} w_vb |G_b(t) x_v - G_a(t) x_v|,  cheapest fold first. Two components touch when one vertex
   carries both (above `min_influence`), a face joins vertices dominated by each, or vertices dominated by each lie
   within `touch_distance * diag` of each other (parts may be separate pieces of one mesh).
4. Joints. For a pair (a, b) the joint is the rest-pose point q that moves least between them over the clip,
      min_q  sum_t |G_a(t) q - G_b(t) q|^2,
   a linear least squares (Le and Deng 2014) solved in the directions the motion determines: the eigenvectors of
   its normal matrix whose eigenvalue per frame exceeds angle0^2 (angle0 = `joint_min_angle_deg`; the eigenvalues
   are about the squared relative rotation angles). In the other directions q keeps the coordinates of q0, the
   centre of the pair's boundary (the vertices both weight, or dominated by one and within `touch_distance` of the
   other): where the relative rotation stays below about angle0 the motion cannot tell (a prismatic joint, a nearly
   still joint) and q is the boundary point; along a hinge's axis q is the axis point nearest the boundary. A q
   outside the bounding box of the pair's vertices (grown by `touch_distance * diag`) or farther than
   `joint_reach * diag` from q0 is replaced by q0, and every head is clipped into the rest pose's bounding box. The
   joint's residual, sqrt(mean_t |G_a(t) q - G_b(t) q|^2), measures how far the pair is from sharing a joint. A
   pair may instead slide (a prismatic joint): when b's motion relative to a, seen at q0, is closer to a
   translation along one fixed axis (`slide_residual`) than any point is to fixed, the joint is q0 and the
   residual the sliding one.
5. Tree. A minimum spanning tree over the touching pairs, weighted by those residuals (pairs that do not touch join
   only where the mesh's pieces leave the touching graph disconnected). Its top, the bone named `root`, is the
   heaviest component (most total weight: the body); it carries the whole motion, the root component's included,
   so a rigid object gives exactly one bone.
6. Bones. Ordered depth first from the root (a parent's index is below its children's). Bone i's head is its joint
   with its parent (the root's: the weighted centroid of its vertices); its tail is its only child's head, or else
   the head moved along the main axis (largest principal direction of its vertices) to the far end of its
   vertices. Each bone's rest frame is at its head with its local +Y along head -> tail (the convention of Blender's
   bones), so an importer that draws bones along +Y draws them from joint to joint.
   Names: `root` for bone 0, `bone_PP_CC` for bone CC whose parent is bone PP (two digits, more when needed).

`local_motion` turns the bones' world motions into what a glTF node hierarchy animates: each bone's local transform
relative to its parent's joint, with translation keys only where the bone truly slides (its local translation
leaves its rest value by more than `slide_tolerance * diag`); computed top-down from the parent's motion as written,
so the error of a dropped slide does not accumulate down the tree.

Pure numpy (scipy's KD-tree for the distances); no file formats here (see `blarm_jax.io.rig_export`).

One algorithm, above ~500 lines on purpose: the steps are small functions that only `build_rig` calls, in order,
and this docstring (a tenth of the file) is their specification; split by step, it would be spread over modules.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree


@dataclasses.dataclass(frozen=True)
class RigConfig:
  """Thresholds of `build_rig` (see the module docstring); lengths are fractions of the bounding-box diagonal."""

  min_influence: float = 0.01
  min_mass_fraction: float = 0.01
  merge_tolerance: float = 2e-3
  touch_distance: float = 0.02
  joint_min_angle_deg: float = 2.0
  joint_reach: float = 0.1
  slide_tolerance: float = 1e-4

  def validate(self) -> RigConfig:
    for name in ("min_influence", "min_mass_fraction", "merge_tolerance", "touch_distance", "joint_min_angle_deg",
                 "joint_reach", "slide_tolerance"):
      value = getattr(self, name)
      if not (np.isfinite(value) and value >= 0):
        raise ValueError(f"RigConfig.{name}={value}: must be a finite number >= 0")
    if self.min_influence >= 0.5:
      raise ValueError(f"RigConfig.min_influence={self.min_influence}: must be below 0.5")
    return self


@dataclasses.dataclass(frozen=True)
class Rig:
  """A bone hierarchy for a blend of rigid components (B bones, V vertices, T frames).

  Attributes:
    names: (B,) bone names, `root` first (module docstring, step 6).
    parents: (B,) int64, -1 for the root; `parents[i] < i`.
    components: (B,) for each bone, the indices (0-based columns of the input's K weights; the flat rig's
      `component_NN` is column NN - 1) merged into it, the component whose motion it carries first.
    heads: (B, 3) rest-pose joint positions.
    tails: (B, 3) rest-pose bone ends (head -> tail is the bone's +Y).
    rest_world: (B, 4, 4) each bone's rest frame (rotation taking +Y along the bone, translation its head).
    weights: (V, B) skinning weights over the bones (rows sum to 1; each bone weights some vertex).
    world_rot: (T, B, 3, 3) each bone's world motion (rest pose -> frame t).
    world_trans: (T, B, 3).
    joint_residual: (B,) RMS motion of each joint between the bone and its parent over the clip (0 for the root).
    joint_from_motion: (B,) whether the joint is the least-moving point (True) or the boundary fallback (False);
      False for the root.
  """

  names: tuple[str, ...]
  parents: np.ndarray
  components: tuple[tuple[int, ...], ...]
  heads: np.ndarray
  tails: np.ndarray
  rest_world: np.ndarray
  weights: np.ndarray
  world_rot: np.ndarray
  world_trans: np.ndarray
  joint_residual: np.ndarray
  joint_from_motion: np.ndarray

  @property
  def num_bones(self) -> int:
    return len(self.names)

  def depths(self) -> np.ndarray:
    depth = np.zeros(self.num_bones, np.int64)
    for i in range(1, self.num_bones):
      depth[i] = depth[self.parents[i]] + 1
    return depth


# ----------------------------------------------------------------------------------------------- steps 1-2


def prune_weights(weights_VxK: np.ndarray, min_influence: float) -> np.ndarray:
  """Step 1: weights below `min_influence` set to 0 (each vertex's largest kept), rows renormalized."""
  w = np.asarray(weights_VxK, np.float64)
  keep = w >= min_influence
  keep[np.arange(len(w)), np.argmax(w, axis=1)] = True
  w = np.where(keep, w, 0.0)
  return w / w.sum(axis=1, keepdims=True)


def drop_components(weights_VxK: np.ndarray, keep_K: np.ndarray, rest_Vx3: np.ndarray, world_rot_TxKx3x3: np.ndarray,
                    world_trans_TxKx3: np.ndarray) -> np.ndarray:
  """Step 2: each component of `~keep_K` hands its weights to the kept component whose motion follows its own best
  on the vertices it weights (least squares: sum_v w_v sum_t |G_k(t) x_v - G_c(t) x_v|^2)."""
  out = np.asarray(weights_VxK, np.float64).copy()
  kept = np.flatnonzero(keep_K)
  for c in np.flatnonzero(~keep_K):
    on = np.flatnonzero(out[:, c] > 0)
    if on.size == 0:
      continue
    x = rest_Vx3[on]
    own_TxOx3 = np.einsum("tij,oj->toi", world_rot_TxKx3x3[:, c], x) + world_trans_TxKx3[:, c, None]
    kept_TxKxOx3 = (np.einsum("tkij,oj->tkoi", world_rot_TxKx3x3[:, kept], x) + world_trans_TxKx3[:, kept, None])
    cost_K = np.einsum("o,tkoi->k", out[on, c], np.square(kept_TxKxOx3 - own_TxOx3[:, None]))
    out[on, kept[np.argmin(cost_K)]] += out[on, c]
    out[:, c] = 0.0
  return out


# ----------------------------------------------------------------------------------------------- step 3


def touching(weights_VxK: np.ndarray, faces_Fx3: np.ndarray, rest_Vx3: np.ndarray, distance: float
             ) -> tuple[np.ndarray, np.ndarray]:
  """Which components touch (K, K) bool, and near (V, K): vertex v lies within `distance` of a vertex dominated by
  component k (its own included)."""
  w = np.asarray(weights_VxK, np.float64)
  num_v, num_k = w.shape
  labels_V = np.argmax(w, axis=1)
  support = (w > 0).astype(np.float64)
  touch = (support.T @ support) > 0
  if len(faces_Fx3):
    corner_labels = labels_V[np.asarray(faces_Fx3)]
    for i, j in ((0, 1), (1, 2), (0, 2)):
      touch[corner_labels[:, i], corner_labels[:, j]] = True
  near_VxK = np.zeros((num_v, num_k), bool)
  for k in range(num_k):
    members = np.flatnonzero(labels_V == k)
    near_VxK[members, k] = True
    if members.size and distance > 0:
      d, _ = cKDTree(rest_Vx3[members]).query(rest_Vx3, distance_upper_bound=distance)
      near_VxK[np.isfinite(d), k] = True
  for k in range(num_k):
    touch[k] |= near_VxK[labels_V == k].any(axis=0)
  touch |= touch.T
  np.fill_diagonal(touch, False)
  return touch, near_VxK


def fold_cost(weights_V: np.ndarray, rest_Vx3: np.ndarray, rot_b_Tx3x3: np.ndarray, trans_b_Tx3: np.ndarray,
              rot_a_Tx3x3: np.ndarray, trans_a_Tx3: np.ndarray) -> float:
  """The largest vertex displacement (any frame) from giving b's weights to a:
  max_{t,v} w_v |G_b(t) x_v - G_a(t) x_v|."""
  on = np.flatnonzero(weights_V > 0)
  if on.size == 0:
    return 0.0
  diff_TxOx3 = (np.einsum("tij,oj->toi", rot_b_Tx3x3 - rot_a_Tx3x3, rest_Vx3[on])
                + (trans_b_Tx3 - trans_a_Tx3)[:, None])
  return float((np.linalg.norm(diff_TxOx3, axis=-1) * weights_V[on][None]).max())


# ----------------------------------------------------------------------------------------------- step 4


def fit_joint(rot_a_Tx3x3: np.ndarray, trans_a_Tx3: np.ndarray, rot_b_Tx3x3: np.ndarray, trans_b_Tx3: np.ndarray,
              prior_3: np.ndarray, min_angle_rad: float) -> tuple[np.ndarray, float, bool]:
  """The point that moves least between two motions, `prior_3` where they do not tell (module docstring, step 4).

  Returns `(q, residual, from_motion)`: `residual` is sqrt(mean_t |G_a(t) q - G_b(t) q|^2) and `from_motion`
  whether the relative rotation (mean square of |R_a - R_b|) is large enough to place q (above `min_angle_rad`).
  """
  m_Tx3x3 = np.asarray(rot_a_Tx3x3, np.float64) - rot_b_Tx3x3
  d_Tx3 = np.asarray(trans_a_Tx3, np.float64) - trans_b_Tx3
  num_t = m_Tx3x3.shape[0]
  normal_3x3 = np.einsum("tji,tjk->ik", m_Tx3x3, m_Tx3x3)
  rhs_3 = -np.einsum("tji,tj->i", m_Tx3x3, d_Tx3)
  # The least squares in the directions the motion determines (eigenvalues of the normal matrix per frame above
  # angle0^2: |R_a - R_b|_2 = 2 sin(angle / 2)); the prior's coordinates in the others.
  prior_3 = np.asarray(prior_3, np.float64)
  eigval_3, eigvec_3x3 = np.linalg.eigh(normal_3x3)
  determined_3 = eigval_3 / num_t > min_angle_rad ** 2
  coords_3 = eigvec_3x3.T @ prior_3
  coords_3[determined_3] = (eigvec_3x3.T @ rhs_3)[determined_3] / eigval_3[determined_3]
  q = eigvec_3x3 @ coords_3
  return q, joint_residual(m_Tx3x3, d_Tx3, q), bool(determined_3.any())


def joint_residual(m_Tx3x3: np.ndarray, d_Tx3: np.ndarray, q_3: np.ndarray) -> float:
  return float(np.sqrt(np.mean(np.sum(np.square(m_Tx3x3 @ q_3 + d_Tx3), axis=-1))))


def slide_residual(rot_a_Tx3x3: np.ndarray, trans_a_Tx3: np.ndarray, rot_b_Tx3x3: np.ndarray,
                   trans_b_Tx3: np.ndarray, point_3: np.ndarray, radius: float) -> float:
  """How far b is from sliding on a along one fixed axis through `point_3` (a prismatic joint).

  With D(t) = G_a(t)^-1 G_b(t), the RMS over frames of: the motion of `point_3` under D(t) off its principal
  direction, and the relative rotation's motion at `radius` from the axis (radius * angle, from |R - I|_F^2 =
  4 (1 - cos angle)). Zero for an exact prismatic joint; comparable with `joint_residual` (both are distances).
  """
  rel_rot = np.einsum("tji,tjk->tik", rot_a_Tx3x3, rot_b_Tx3x3)
  rel_trans = np.einsum("tji,tj->ti", rot_a_Tx3x3, np.asarray(trans_b_Tx3) - trans_a_Tx3)
  motion_Tx3 = rel_rot @ point_3 + rel_trans - point_3
  axis_3 = np.linalg.svd(motion_Tx3, full_matrices=False)[2][0]
  off_axis_Tx3 = motion_Tx3 - np.outer(motion_Tx3 @ axis_3, axis_3)
  angle_sq_T = np.sum(np.square(rel_rot - np.eye(3)), axis=(-1, -2)) / 2
  return float(np.sqrt(np.mean(np.sum(np.square(off_axis_Tx3), -1) + radius ** 2 * angle_sq_T)))


def boundary_point(rest_Vx3: np.ndarray, weights_VxK: np.ndarray, near_VxK: np.ndarray, a: int, b: int) -> np.ndarray:
  """The centre of the boundary between components a and b: vertices weighting both, or dominated by one and near
  the other; for a pair that does not touch, the midpoint of their closest two vertices."""
  labels_V = np.argmax(weights_VxK, axis=1)
  both = (weights_VxK[:, a] > 0) & (weights_VxK[:, b] > 0)
  contact = ((labels_V == a) & near_VxK[:, b]) | ((labels_V == b) & near_VxK[:, a])
  region = both | contact
  if region.any():
    return rest_Vx3[region].mean(axis=0)
  of_a, of_b = rest_Vx3[labels_V == a], rest_Vx3[labels_V == b]
  if len(of_a) == 0 or len(of_b) == 0:
    return rest_Vx3[(weights_VxK[:, a] > 0) | (weights_VxK[:, b] > 0)].mean(axis=0)
  dist, index = cKDTree(of_a).query(of_b)
  closest = int(np.argmin(dist))
  return (of_b[closest] + of_a[index[closest]]) / 2


# ----------------------------------------------------------------------------------------------- step 5


def spanning_tree(num_nodes: int, edges: list[tuple[float, int, int]], root: int) -> np.ndarray:
  """Kruskal's minimum spanning tree over `(cost, a, b)` edges, as parents (-1 at `root`); a forest is an error."""
  group = list(range(num_nodes))

  def find(i):
    while group[i] != i:
      group[i] = group[group[i]]
      i = group[i]
    return i

  adjacent: list[list[int]] = [[] for _ in range(num_nodes)]
  for _, a, b in sorted(edges):
    ga, gb = find(a), find(b)
    if ga != gb:
      group[ga] = gb
      adjacent[a].append(b)
      adjacent[b].append(a)
  parents = np.full(num_nodes, -2, np.int64)
  parents[root] = -1
  stack = [root]
  while stack:
    node = stack.pop()
    for other in adjacent[node]:
      if parents[other] == -2:
        parents[other] = node
        stack.append(other)
  if np.any(parents == -2):
    raise ValueError("the edges do not connect every node")
  return parents


# ----------------------------------------------------------------------------------------------- step 6


def bone_names(parents: np.ndarray) -> tuple[str, ...]:
  """`root` for bone 0, `bone_PP_CC` for bone CC under bone PP (two digits, more when the count needs them)."""
  digits = max(2, len(str(len(parents) - 1)))
  return tuple("root" if p < 0 else f"bone_{p:0{digits}d}_{i:0{digits}d}" for i, p in enumerate(parents))


def rest_frames(heads_Bx3: np.ndarray, tails_Bx3: np.ndarray) -> np.ndarray:
  """(B, 4, 4): at each head, the shortest-arc rotation taking +Y to head -> tail."""
  heads_Bx3 = np.asarray(heads_Bx3, np.float64)
  out = np.tile(np.eye(4), (len(heads_Bx3), 1, 1))
  out[:, :3, 3] = heads_Bx3
  y = np.array([0.0, 1.0, 0.0])
  for i, (head, tail) in enumerate(zip(heads_Bx3, np.asarray(tails_Bx3, np.float64))):
    direction = tail - head
    length = np.linalg.norm(direction)
    if not length > 0:
      continue
    direction = direction / length
    axis = np.cross(y, direction)
    sin, cos = np.linalg.norm(axis), float(y @ direction)
    if sin < 1e-12:
      out[i, :3, :3] = np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])  # a half turn about X
      continue
    k = axis / sin
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    out[i, :3, :3] = np.eye(3) + sin * kx + (1 - cos) * (kx @ kx)
  return out


def _tail_along_axis(head_3: np.ndarray, points_Nx3: np.ndarray, weights_N: np.ndarray, min_length: float
                     ) -> np.ndarray:
  """The head moved along the points' largest principal direction (pointing at their bulk) to their far end."""
  w = weights_N / weights_N.sum()
  centroid = w @ points_Nx3
  centered = points_Nx3 - centroid
  _, vecs = np.linalg.eigh((centered * w[:, None]).T @ centered)
  axis = vecs[:, -1]
  if axis @ (centroid - head_3) < 0:
    axis = -axis
  reach = float(((points_Nx3 - head_3) @ axis).max())
  return head_3 + axis * max(reach, min_length)


# ----------------------------------------------------------------------------------------------- the builder


def build_rig(rest_Vx3: np.ndarray, faces_Fx3: np.ndarray, weights_VxK: np.ndarray, world_rot_TxKx3x3: np.ndarray,
              world_trans_TxKx3: np.ndarray, config: RigConfig = RigConfig()) -> Rig:
  """The rig of a blend of rigid components (module docstring, steps 1-6)."""
  cfg = config.validate()
  rest = np.asarray(rest_Vx3, np.float64)
  rot = np.asarray(world_rot_TxKx3x3, np.float64)
  trans = np.asarray(world_trans_TxKx3, np.float64)
  w = np.asarray(weights_VxK, np.float64)
  num_v, num_k = w.shape
  if rest.shape != (num_v, 3) or rot.ndim != 4 or rot.shape[1:] != (num_k, 3, 3) or trans.shape != rot.shape[:3]:
    raise ValueError(f"shapes do not match: rest {rest.shape}, weights {w.shape}, rotations {rot.shape}, "
                     f"translations {trans.shape}")
  lo, hi = rest.min(axis=0), rest.max(axis=0)
  diag = float(np.linalg.norm(hi - lo)) or 1.0
  faces = np.asarray(faces_Fx3, np.int64).reshape(-1, 3)

  # Steps 1-2.
  w = prune_weights(w, cfg.min_influence)
  keep_K = w.sum(axis=0) >= cfg.min_mass_fraction * num_v
  keep_K[np.argmax(w.sum(axis=0))] = True
  w = prune_weights(drop_components(w, keep_K, rest, rot, trans), cfg.min_influence)
  kept = np.flatnonzero(w.sum(axis=0) > 0)
  w, rot, trans = w[:, kept], rot[:, kept], trans[:, kept]
  groups = [[int(k)] for k in kept]

  # Step 3: fold the cheapest touching pair while it stays below the tolerance.
  touch, near_VxM = touching(w, faces, rest, cfg.touch_distance * diag)
  tolerance = cfg.merge_tolerance * diag
  cost: dict[tuple[int, int], float] = {}

  def pair_cost(b, a):
    return fold_cost(w[:, b], rest, rot[:, b], trans[:, b], rot[:, a], trans[:, a])

  alive = list(range(len(groups)))
  for a in alive:
    for b in alive:
      if touch[a, b]:
        cost[(b, a)] = pair_cost(b, a)
  while cost:
    (b, a), best = min(cost.items(), key=lambda item: item[1])
    if best > tolerance:
      break
    w[:, a] += w[:, b]
    w[:, b] = 0.0
    groups[a] += groups[b]
    near_VxM[:, a] |= near_VxM[:, b]
    touch[a] |= touch[b]
    touch[:, a] |= touch[:, b]
    touch[a, a] = False
    touch[b] = touch[:, b] = False
    alive.remove(b)
    cost = {key: value for key, value in cost.items() if b not in key and a not in key}
    for c in alive:
      if touch[a, c]:
        cost[(a, c)] = pair_cost(a, c)
        cost[(c, a)] = pair_cost(c, a)
  w, rot, trans, near_VxM = w[:, alive], rot[:, alive], trans[:, alive], near_VxM[:, alive]
  touch = touch[np.ix_(alive, alive)]
  groups = [groups[a] for a in alive]
  num_b = len(alive)

  # Steps 4-5: joints of the candidate pairs, then the tree.
  min_angle = np.deg2rad(cfg.joint_min_angle_deg)
  labels_V = np.argmax(w, axis=1)

  def joint(a, b):
    prior = boundary_point(rest, w, near_VxM, a, b)
    q, _, from_motion = fit_joint(rot[:, a], trans[:, a], rot[:, b], trans[:, b], prior, min_angle)
    pair = rest[(w[:, a] > 0) | (w[:, b] > 0)]
    margin = cfg.touch_distance * diag
    inside = np.all(q >= pair.min(axis=0) - margin) and np.all(q <= pair.max(axis=0) + margin)
    if not inside or np.linalg.norm(q - prior) > cfg.joint_reach * diag:
      q, from_motion = prior, False
    q = np.clip(q, lo, hi)
    residual = joint_residual(rot[:, a] - rot[:, b], trans[:, a] - trans[:, b], q)
    radius = min(float(np.sqrt(np.mean(np.sum(np.square(rest[w[:, c] > 0] - prior), -1)))) for c in (a, b))
    sliding = slide_residual(rot[:, a], trans[:, a], rot[:, b], trans[:, b], prior, radius)
    if sliding < residual:
      q, residual, from_motion = np.clip(prior, lo, hi), sliding, False
    return q, residual, from_motion

  joints: dict[tuple[int, int], tuple[np.ndarray, float, bool]] = {}
  edges = []
  for a in range(num_b):
    for b in range(a + 1, num_b):
      if touch[a, b]:
        joints[(a, b)] = joints[(b, a)] = joint(a, b)
        edges.append((joints[(a, b)][1], a, b))
  # Separate pieces that touch nothing: joined by their cheapest pairs, after every touching pair.
  offset = 1.0 + sum(e[0] for e in edges)
  for a in range(num_b):
    for b in range(a + 1, num_b):
      if not touch[a, b]:
        edges.append((offset + float(np.sqrt(np.mean(np.sum(np.square(trans[:, a] - trans[:, b]), -1)))), a, b))
  mass_B = w.sum(axis=0)
  top = int(np.argmax(mass_B))
  parents_in = spanning_tree(num_b, edges, top)

  # Step 6: depth-first order (heavier children first), heads, tails, names.
  children: list[list[int]] = [[] for _ in range(num_b)]
  for node, parent in enumerate(parents_in):
    if parent >= 0:
      children[parent].append(node)
  order, stack = [], [top]
  while stack:
    node = stack.pop()
    order.append(node)
    stack.extend(sorted(children[node], key=lambda c: mass_B[c]))
  position = {node: i for i, node in enumerate(order)}
  parents = np.array([-1 if parents_in[n] < 0 else position[int(parents_in[n])] for n in order], np.int64)
  heads = np.empty((num_b, 3))
  residuals = np.zeros(num_b)
  from_motion = np.zeros(num_b, bool)
  for i, node in enumerate(order):
    if parents_in[node] < 0:
      heads[i] = (w[:, node] @ rest) / mass_B[node]
    else:
      pair = (int(parents_in[node]), node)
      if pair not in joints:
        joints[pair] = joint(*pair)
      heads[i], residuals[i], from_motion[i] = joints[pair]
  tails = np.empty((num_b, 3))
  min_length = 1e-3 * diag
  for i, node in enumerate(order):
    kids = [position[c] for c in children[node]]
    if len(kids) == 1 and np.linalg.norm(heads[kids[0]] - heads[i]) > min_length:
      tails[i] = heads[kids[0]]
    else:
      on = w[:, node] > 0
      tails[i] = _tail_along_axis(heads[i], rest[on], w[on, node], min_length)
  order_arr = np.asarray(order)
  return Rig(names=bone_names(parents), parents=parents, components=tuple(tuple(groups[n]) for n in order),
             heads=heads, tails=tails, rest_world=rest_frames(heads, tails), weights=w[:, order_arr],
             world_rot=rot[:, order_arr], world_trans=trans[:, order_arr], joint_residual=residuals,
             joint_from_motion=from_motion)


# ----------------------------------------------------------------------------------------------- local motion


def _matrix(rot, trans) -> np.ndarray:
  out = np.zeros(np.shape(rot)[:-2] + (4, 4))
  out[..., :3, :3] = rot
  out[..., :3, 3] = trans
  out[..., 3, 3] = 1.0
  return out


def _inverse(mat_Nx4x4: np.ndarray) -> np.ndarray:
  rot_t = np.swapaxes(mat_Nx4x4[..., :3, :3], -1, -2)
  return _matrix(rot_t, -np.einsum("...ij,...j->...i", rot_t, mat_Nx4x4[..., :3, 3]))


Quantizer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass(frozen=True)
class LocalMotion:
  """A bone hierarchy's animation as node transforms (B bones, T frames).

  Attributes:
    rest_local: (B, 4, 4) each bone's rest transform relative to its parent's rest frame (the root's: its rest frame).
    rest_world: (B, 4, 4) the rest frames that `rest_local` composes to (inverse bind matrices are their inverses).
    local_rot: (T, B, 3, 3) each bone's rotation relative to its parent's frame.
    local_trans: (T, B, 3) its translation there; equal to `rest_local`'s for bones that do not slide.
    slides: (B,) whether the bone needs translation keys (always the root).
    joint_world: (T, B, 4, 4) each bone's frame as the written hierarchy composes it; joint_world @ inv(rest_world)
      is the skinning transform, which reproduces the bone's world motion.
  """

  rest_local: np.ndarray
  rest_world: np.ndarray
  local_rot: np.ndarray
  local_trans: np.ndarray
  slides: np.ndarray
  joint_world: np.ndarray


def local_motion(parents: np.ndarray, rest_world_Bx4x4: np.ndarray, world_rot_TxBx3x3: np.ndarray,
                 world_trans_TxBx3: np.ndarray, slide_tolerance: float,
                 quantize: Quantizer | None = None) -> LocalMotion:
  """Local rest and animated transforms of a hierarchy whose bones move by `world` (rest pose -> frame t).

  Bone i's joint frame at frame t must be W_i(t) = G_i(t) Rest_i, so that W_i(t) Rest_i^-1 = G_i(t). Going down the
  tree, its local transform is  L_i(t) = What_p(t)^-1 W_i(t)  with What_p the parent's frame as written (after
  `quantize`, e.g. the float32 quaternions of a file, and after dropped slides), so rounding never accumulates. A bone
  whose local translation stays within `slide_tolerance` of its rest value keeps the rest value (no translation
  keys). `quantize(rot_Nx3x3, trans_Nx3)` returns what a reader of the written values sees (default: exact).
  """
  parents = np.asarray(parents, np.int64)
  quantize = quantize or (lambda r, t: (r, t))
  rest_world = np.asarray(rest_world_Bx4x4, np.float64)
  num_t, num_b = np.shape(world_rot_TxBx3x3)[:2]
  rest_local = np.empty_like(rest_world)
  effective_rest = np.empty_like(rest_world)
  for i, p in enumerate(parents):
    local = rest_world[i] if p < 0 else _inverse(effective_rest[p]) @ rest_world[i]
    r, t = quantize(local[None, :3, :3], local[None, :3, 3])
    rest_local[i] = _matrix(r[0], t[0])
    effective_rest[i] = rest_local[i] if p < 0 else effective_rest[p] @ rest_local[i]
  target_TxBx4x4 = _matrix(world_rot_TxBx3x3, world_trans_TxBx3) @ effective_rest[None]
  local_rot = np.empty((num_t, num_b, 3, 3))
  local_trans = np.empty((num_t, num_b, 3))
  joint_world = np.empty((num_t, num_b, 4, 4))
  slides = np.zeros(num_b, bool)
  for i, p in enumerate(parents):
    local = target_TxBx4x4[:, i] if p < 0 else _inverse(joint_world[:, p]) @ target_TxBx4x4[:, i]
    r, t = quantize(local[:, :3, :3], local[:, :3, 3])
    slides[i] = p < 0 or bool(np.linalg.norm(t - rest_local[i, :3, 3], axis=-1).max() > slide_tolerance)
    if not slides[i]:
      t = np.broadcast_to(rest_local[i, :3, 3], t.shape)
    local_rot[:, i], local_trans[:, i] = r, t
    local_TX4x4 = _matrix(r, t)
    joint_world[:, i] = local_TX4x4 if p < 0 else joint_world[:, p] @ local_TX4x4
  return LocalMotion(rest_local=rest_local, rest_world=effective_rest, local_rot=local_rot, local_trans=local_trans,
                     slides=slides, joint_world=joint_world)


# ----------------------------------------------------------------------------------------------- text


def describe(rig: Rig) -> str:
  """The hierarchy as an indented text tree: name, head, vertices it weights, components merged into it."""
  lines = []
  depth = rig.depths()
  counts = (rig.weights > 0).sum(axis=0)
  for i, name in enumerate(rig.names):
    head = ", ".join(f"{v:+.3f}" for v in rig.heads[i])
    label = ("  " * depth[i] + ("- " if depth[i] else "") + name).ljust(24)
    lines.append(f"{label} head ({head})  {int(counts[i])} vertices  components "
                 f"{','.join(str(c + 1) for c in rig.components[i])}")
  return "\n".join(lines)
