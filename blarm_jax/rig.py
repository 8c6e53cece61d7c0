"""From blended rigid components to a skeleton: bones at the joints, in a hierarchy, only the ones that move something.

The input is what the skinned export receives: rest vertices `x_v` (V, 3), skinning weights `w_vk` (V, K) and
each component's world motion `G_k(t) = (R_tk, t_tk)` (rest pose -> frame t, the root component already composed
in), so that the animation is the blend  y_tv = sum_k w_vk G_k(t) x_v.  `build_rig` turns them into a tree of B <= K
bones (`Rig`), in the steps below (thresholds in `RigConfig`; lengths are fractions of the rest pose's bounding-box
diagonal `diag`).

Steps 1-3 simplify the blend within one budget: together they move no vertex in any frame by more than
`blend_tolerance * diag` (default 0.1% of the diagonal) from the input's blend, measured exactly on every vertex and
frame (the error e_tv = rig's blend - input's blend is carried through the steps). Whatever would spend more stays:
an influence, a component, a bone. So the export of the rig reproduces the input's blend as the flat export does, to
within its top-k error plus this budget.
1. Influences. A vertex drops its weights below `min_influence`, smallest first (its largest always kept), and is
   renormalized, while a bound of the move this causes, sum_dropped w_vk |G_k x_v - y_v| / (1 - sum_dropped w_vk)
   (max over the clip), stays within `prune_share` of the budget.
2. Negligible components. A component whose total weight is below `min_mass_fraction * V`, lightest first, goes if
   the blend can do without it: its weights go to the component whose motion keeps the blend closest to the
   input's on its vertices, or, where no single one does, those vertices get new weights over the other components
   (non-negative least squares towards the input's trajectories, rows summing to one), whichever fits the budget
   first; otherwise it stays (it then moves something that nothing else does).
3. Components that move together. Two touching components a and b (a the heavier) become one, a, that carries
   both weights (s_v = w_va + w_vb) and moves by one motion G, while the blend stays within the budget; the cost of
   the merge is exactly the largest distance from the input's blend after it,
      max_{t,v} |e_tv + s_v G(t) x_v - w_va G_a(t) x_v - w_vb G_b(t) x_v|,
   with G the cheapest of G_a, G_b and the weighted least-squares rigid motion (Kabsch, weights s_v^2) that takes
   each x_v to where the pair's share of the blend should put it; cheapest merge first. (Keeping one of the two
   motions is not enough: where a fit split one rigid part into components whose motions differ away from their
   own vertices, each reproduces the part only where it dominates, and the part's own motion is their fit.) Two
   components touch when one vertex carries both (each by at least `min_influence`), a face joins vertices
   dominated by each, or vertices dominated by each lie within `touch_distance * diag` of each other (parts may be
   separate pieces of one mesh).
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
5. Tree. First the parts: the components left move the blend's vertices as no other does by more than the budget,
   but a fit may still split one part of the object into several of them (they differ where the part bends into
   its neighbours, by less than the part moves against them). Touching components are grouped, cheapest first,
   while one motion (`merge` with no error so far) keeps every vertex of the group within `part_tolerance * diag`
   (default 1% of the diagonal) of the blend: a joint that moves no vertex by more than that over the clip is not
   one of the skeleton's. The heaviest component of a part is its bone, the part's others are leaves under it
   (their motions are kept: the blend is not changed here). Then a minimum spanning tree over the touching pairs
   of the parts' bones of at least `min_mass_fraction * V` total weight (the major ones), weighted by those
   residuals (pairs that do not touch join only where the mesh's pieces leave the touching graph disconnected).
   Its top, the bone named `root`, is the heaviest component (most total weight: the body); it carries the whole
   motion, the root component's included, so a rigid object gives exactly one bone. The other minor components
   (light, kept by step 2 because they move vertices as nothing else does, and not in a major one's part) are
   leaves, each under the major component it shares most weight with (weights on common vertices, or vertices
   near the other's), so they do not reshape the tree of the parts.
6. Bones. Ordered depth first from the root (a parent's index is below its children's). Bone i's head is its joint
   with its parent (the root's: the weighted centroid of its vertices); its tail is its only child's head, or else
   the head moved along the main axis (largest principal direction of its vertices) to the far end of its
   vertices. Each bone's rest frame is at its head with its local +Y along head -> tail (the convention of Blender's
   bones), so an importer that draws bones along +Y draws them from joint to joint.
   Names: `root` for bone 0, `bone_PP_CC` for bone CC whose parent is bone PP (two digits, more when needed).

`local_motion` turns the bones' world motions into what a glTF node hierarchy animates: each bone's local transform
relative to its parent's joint, with translation keys only where the bone truly slides (its local translation, i.e.
the motion of its joint that rotation about its head does not explain, leaves its rest value by more than
`slide_tolerance * diag`, default 0.01% of the diagonal, in some frame); computed top-down from the parent's motion
as written, so a dropped slide moves the bone's vertices by at most that and does not accumulate down the tree.
The hierarchy thus reproduces the bones' world motions to within `slide_tolerance` (and float32).

Cost. Every cost above is a maximum over vertices and frames, and steps 2, 3 and 5 each take the smallest of many
(the target of a fold, the cheapest pair). On a dense mesh (tens of thousands of vertices) evaluating them all is
most of the builder's time, so they are found by lazy greedy search: a cost's maximum over a fixed sample of the
vertices (`BOUND_SAMPLE` of them, `bound_sample`) bounds it from below, and a cost is evaluated on every vertex only
where its bound could make it the smallest. The choice is the one that evaluating every cost would make, ties
included (`_lazy_argmin`); on a mesh of at most twice the sample every bound is the cost. The blend and the moves
are single matrix products over the vertices (`_features`, `_affine`), and the merge's Kabsch fit comes from
weighted sums of them (`_share_fit`), so no step builds an array of every vertex in every frame but the error.

Pure numpy (scipy's KD-tree for the distances, its NNLS for step 2's new weights); no file formats here (see `blarm_jax.io.rig_export`).

One algorithm, above ~500 lines on purpose: the steps are small functions that only `build_rig` calls, in order,
and this docstring (a tenth of the file) is their specification; split by step, it would be spread over modules.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
from scipy.optimize import nnls
from scipy.spatial import cKDTree

from blarm_jax import geometry


@dataclasses.dataclass(frozen=True)
class RigConfig:
  """Thresholds of `build_rig` (see the module docstring); lengths are fractions of the bounding-box diagonal.

  `blend_tolerance` is the budget of steps 1-3 (the most they may move any vertex in any frame from the input's
  blend), `prune_share` the part of it that step 1 may spend; `part_tolerance` how far one motion may leave a
  part's vertices from the blend for its components to be one part of the skeleton (step 5: it changes the tree,
  not the blend); `slide_tolerance` is what `local_motion` may leave out
  of a bone's translation (the exporter's default).
  """

  min_influence: float = 0.01
  min_mass_fraction: float = 0.01
  blend_tolerance: float = 1e-3
  prune_share: float = 0.5
  part_tolerance: float = 1e-2
  touch_distance: float = 0.02
  joint_min_angle_deg: float = 2.0
  joint_reach: float = 0.1
  slide_tolerance: float = 1e-4

  def validate(self) -> RigConfig:
    for name in ("min_influence", "min_mass_fraction", "blend_tolerance", "prune_share", "part_tolerance",
                 "touch_distance", "joint_min_angle_deg", "joint_reach", "slide_tolerance"):
      value = getattr(self, name)
      if not (np.isfinite(value) and value >= 0):
        raise ValueError(f"RigConfig.{name}={value}: must be a finite number >= 0")
    if self.prune_share > 1:
      raise ValueError(f"RigConfig.prune_share={self.prune_share}: must be at most 1")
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
      `component_NN` is column NN - 1) merged into it, the one the others were merged into first (the bone moves
      by that component's motion, or by a motion fitted to the merged components' blend: step 3).
    heads: (B, 3) rest-pose joint positions.
    tails: (B, 3) rest-pose bone ends (head -> tail is the bone's +Y).
    rest_world: (B, 4, 4) each bone's rest frame (rotation taking +Y along the bone, translation its head).
    weights: (V, B) skinning weights over the bones (rows sum to 1; each bone weights some vertex).
    world_rot: (T, B, 3, 3) each bone's world motion (rest pose -> frame t).
    world_trans: (T, B, 3).
    joint_residual: (B,) RMS motion of each joint between the bone and its parent over the clip (0 for the root).
    joint_from_motion: (B,) whether the joint is the least-moving point (True) or the boundary fallback (False);
      False for the root.
    minor: (B,) whether the bone is a leaf kept for the blend's sake, not a part of the skeleton: a light
      component's, or one of a part's other components (module docstring, step 5).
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
  minor: np.ndarray

  @property
  def num_bones(self) -> int:
    return len(self.names)

  def depths(self) -> np.ndarray:
    depth = np.zeros(self.num_bones, np.int64)
    for i in range(1, self.num_bones):
      depth[i] = depth[self.parents[i]] + 1
    return depth


# ----------------------------------------------------------------------------------------------- steps 1-3


def moved(rest_Vx3: np.ndarray, rot_Tx3x3: np.ndarray, trans_Tx3: np.ndarray) -> np.ndarray:
  """(T, V, 3): the vertices carried by one rigid motion, G(t) x_v (a batched matrix product: numpy's einsum
  without a path is several times slower, and the rig of a dense mesh calls this hundreds of times)."""
  return np.asarray(rest_Vx3) @ np.swapaxes(np.asarray(rot_Tx3x3), -1, -2) + np.asarray(trans_Tx3)[:, None]


def blend(weights_VxK: np.ndarray, rest_Vx3: np.ndarray, rot_TxKx3x3: np.ndarray, trans_TxKx3: np.ndarray
          ) -> np.ndarray:
  """(T, V, 3): the blend sum_k w_vk G_k(t) x_v, as one matrix product: the rows w_vk [x_v, 1] (V, 4K) times the
  motions [R_tk | t_tk] stacked (4K, 3T) (a three-operand einsum is some 50 times slower on a dense mesh)."""
  weights_VxK = np.asarray(weights_VxK, np.float64)
  num_v, num_t = weights_VxK.shape[0], np.shape(rot_TxKx3x3)[0]
  return (_features(weights_VxK, rest_Vx3) @ _affine(rot_TxKx3x3, trans_TxKx3)).reshape(num_v, num_t, 3
                                                                                        ).transpose(1, 0, 2)


def _features(weights_VxM: np.ndarray, rest_Vx3: np.ndarray) -> np.ndarray:
  """(V, 4M): w_vi [x_v, 1], the rows that `_affine`'s motions multiply."""
  rest_h = np.concatenate([np.asarray(rest_Vx3, np.float64), np.ones((len(rest_Vx3), 1))], axis=1)
  return (np.asarray(weights_VxM, np.float64)[:, :, None] * rest_h[:, None, :]).reshape(len(rest_Vx3), -1)


def _affine(rot_TxMx3x3: np.ndarray, trans_TxMx3: np.ndarray) -> np.ndarray:
  """(4M, 3T): the motions [R_ti | t_ti] of M components, row 4i + j, column 3t + r holding [R | t]_{t,i,r,j}."""
  affine_TxMx3x4 = np.concatenate([np.asarray(rot_TxMx3x3, np.float64),
                                   np.asarray(trans_TxMx3, np.float64)[..., None]], axis=-1)
  num_t, num_m = affine_TxMx3x4.shape[:2]
  return affine_TxMx3x4.transpose(1, 3, 0, 2).reshape(4 * num_m, 3 * num_t)


def _shift(weights_OxM: np.ndarray, rest_Ox3: np.ndarray, rot_TxMx3x3: np.ndarray, trans_TxMx3: np.ndarray,
           motion: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
  """(T, O, 3): how far moving the members' shares of the blend by one motion G moves the vertices,
  sum_i w_oi (G(t) - G_i(t)) x_o."""
  delta_rot = np.asarray(motion[0], np.float64)[:, None] - rot_TxMx3x3
  delta_trans = np.asarray(motion[1], np.float64)[:, None] - trans_TxMx3
  num_o, num_t = len(rest_Ox3), delta_rot.shape[0]
  return (_features(weights_OxM, rest_Ox3) @ _affine(delta_rot, delta_trans)).reshape(num_o, num_t, 3
                                                                                      ).transpose(1, 0, 2)


def _largest(error_TxOx3: np.ndarray | None, shift_TxOx3: np.ndarray) -> float:
  """max_{t,o} |e_to + shift_to| (the error of the same vertices; no error so far where it is None)."""
  if shift_TxOx3.shape[1] == 0:
    return 0.0
  moved_TxOx3 = shift_TxOx3 if error_TxOx3 is None else shift_TxOx3 + error_TxOx3
  return float(np.sqrt(np.max(np.einsum("toi,toi->to", moved_TxOx3, moved_TxOx3))))


def _lazy_argmin(bounds: list[float], evaluate: Callable[[int], float]) -> tuple[int, float]:
  """The index and value of the smallest of the values `evaluate(i)` (the first index among equal ones, as
  `np.argmin` over all of them), given lower bounds of them: only values whose bound could make them the
  smallest are evaluated."""
  best_i, best = -1, np.inf
  for i in sorted(range(len(bounds)), key=lambda i: (bounds[i], i)):
    if best_i >= 0 and bounds[i] > best:
      break
    value = evaluate(i)
    if best_i < 0 or value < best or (value == best and i < best_i):
      best_i, best = i, value
  return best_i, best


# The vertices whose maximum bounds a cost from below in the greedy steps: every one up to twice this many, else
# this many spread over the vertex order (a cost's maximum over them is a lower bound of its maximum over all).
BOUND_SAMPLE = 2048


def bound_sample(num_v: int, size: int | None = None) -> np.ndarray:
  """(V,) bool: the vertices that bound the greedy steps' costs (all of them on a small mesh; `size` defaults to
  `BOUND_SAMPLE`)."""
  size = BOUND_SAMPLE if size is None else size
  sample = np.zeros(num_v, bool)
  if num_v <= 2 * size:
    sample[:] = True
  else:
    sample[np.unique(np.linspace(0, num_v - 1, size).round().astype(np.int64))] = True
  return sample


def prune_weights(weights_VxK: np.ndarray, min_influence: float, cost_VxK: np.ndarray | None = None,
                  budget: float = np.inf) -> np.ndarray:
  """Step 1: weights below `min_influence` set to 0 (each vertex's largest kept), rows renormalized.

  With `cost_VxK` (how far component k's motion takes vertex v from the vertex's blend, max over the clip), a
  vertex drops its smallest influences, smallest first, only while the bound of the move this causes,
  sum_{dropped} w_vk cost_vk / (1 - sum_{dropped} w_vk), stays within `budget`.
  """
  w = np.asarray(weights_VxK, np.float64)
  num_v, num_k = w.shape
  order_VxK = np.argsort(w, axis=1, kind="stable")
  rows = np.arange(num_v)[:, None]
  w_sorted = w[rows, order_VxK]
  cost_sorted = np.zeros_like(w) if cost_VxK is None else np.asarray(cost_VxK, np.float64)[rows, order_VxK]
  dropped_mass = np.cumsum(w_sorted, axis=1)
  bound = np.cumsum(w_sorted * cost_sorted, axis=1) / np.maximum(1.0 - dropped_mass, 1e-12)
  drop_sorted = np.cumprod((w_sorted < min_influence) & (bound <= budget), axis=1).astype(bool)
  drop_sorted[:, -1] = False  # the largest
  drop = np.zeros_like(drop_sorted)
  drop[rows, order_VxK] = drop_sorted
  w = np.where(drop, 0.0, w)
  return w / w.sum(axis=1, keepdims=True)


def fold_cost(weights_V: np.ndarray, rest_Vx3: np.ndarray, rot_b_Tx3x3: np.ndarray, trans_b_Tx3: np.ndarray,
              rot_a_Tx3x3: np.ndarray, trans_a_Tx3: np.ndarray, error_TxVx3: np.ndarray | None = None,
              sample_V: np.ndarray | None = None) -> float:
  """The largest vertex displacement (any frame) from giving b's weights to a:  max_{t,v} w_v |G_a(t) x_v -
  G_b(t) x_v|;  with `error_TxVx3` (how far the vertices already are from where they should be), the largest
  distance after the move instead:  max_{t,v} |e_tv + w_v (G_a(t) - G_b(t)) x_v|  over the vertices b weights.
  With `sample_V` (V,) bool, the maximum over the sampled vertices only: a lower bound."""
  on = np.flatnonzero((weights_V > 0) if sample_V is None else (weights_V > 0) & sample_V)
  shift_TxOx3 = _shift(weights_V[on, None], rest_Vx3[on], rot_b_Tx3x3[:, None], trans_b_Tx3[:, None],
                       (rot_a_Tx3x3, trans_a_Tx3))
  return _largest(None if error_TxVx3 is None else error_TxVx3[:, on], shift_TxOx3)


def fold(weights_VxK: np.ndarray, error_TxVx3: np.ndarray, rest_Vx3: np.ndarray, rot_TxKx3x3: np.ndarray,
         trans_TxKx3: np.ndarray, b: int, a: int, motion: tuple[np.ndarray, np.ndarray] | None = None) -> None:
  """Gives b's weights to a (in place), updating the blend's error e_tv; with `motion` (rotations (T, 3, 3),
  translations (T, 3)), a then moves by it (its columns of `rot_TxKx3x3`, `trans_TxKx3` replaced)."""
  if motion is None:
    motion = rot_TxKx3x3[:, a], trans_TxKx3[:, a]
  rot_Tx3x3, trans_Tx3 = np.array(motion[0]), np.array(motion[1])
  on = np.flatnonzero((weights_VxK[:, b] > 0) | (weights_VxK[:, a] > 0))
  error_TxVx3[:, on] += _shift(weights_VxK[on][:, [a, b]], rest_Vx3[on], rot_TxKx3x3[:, [a, b]],
                               trans_TxKx3[:, [a, b]], (rot_Tx3x3, trans_Tx3))
  weights_VxK[:, a] += weights_VxK[:, b]
  weights_VxK[:, b] = 0.0
  rot_TxKx3x3[:, a], trans_TxKx3[:, a] = rot_Tx3x3, trans_Tx3


def merge(weights_VxK: np.ndarray, error_TxVx3: np.ndarray | None, rest_Vx3: np.ndarray, rot_TxKx3x3: np.ndarray,
          trans_TxKx3: np.ndarray, members: list[int] | tuple[int, ...], sample_V: np.ndarray | None = None
          ) -> tuple[float, tuple[np.ndarray, np.ndarray] | None]:
  """The cost of moving components `members` by one motion (step 3's merge, step 5's parts): the cheapest of the
  members' own motions and the least-squares rigid motion of their vertices' blend (the weighted Kabsch fit of
  where the members' share of the blend should take each vertex, the error so far removed). Returns the cost,
  max_{t,v} |e_tv + s_v G(t) x_v - sum_k w_vk G_k(t) x_v|  (s_v = sum_k w_vk over the members; e = 0 where
  `error_TxVx3` is None), and that motion.

  With `sample_V` (V,) bool, the same maximum over the sampled vertices only, a lower bound of the cost, and None
  for the motion; unless the sample holds every vertex the members weight, when the cost is exact as above."""
  members = list(members)
  on = np.flatnonzero((weights_VxK[:, members] > 0).any(axis=1))
  w_OxM = weights_VxK[on][:, members]
  rest_Ox3 = np.asarray(rest_Vx3, np.float64)[on]
  rot_m, trans_m = rot_TxKx3x3[:, members], trans_TxKx3[:, members]
  error_TxOx3 = None if error_TxVx3 is None else error_TxVx3[:, on]  # gathered once for every candidate
  candidates = [(rot_m[:, i], trans_m[:, i]) for i in range(len(members))]
  if len(on) >= 3:
    candidates.append(_share_fit(w_OxM, rest_Ox3, rot_m, trans_m, error_TxOx3))

  def cost(i, where_O):
    return _largest(None if error_TxOx3 is None else error_TxOx3[:, where_O],
                    _shift(w_OxM[where_O], rest_Ox3[where_O], rot_m, trans_m, candidates[i]))

  sampled_O = np.flatnonzero(bound_sample(len(on)) if sample_V is None else sample_V[on])
  bounds = [cost(i, sampled_O) for i in range(len(candidates))]
  if len(sampled_O) == len(on):
    best = int(np.argmin(bounds))
    return bounds[best], candidates[best]
  if sample_V is not None:
    return min(bounds), None
  best, value = _lazy_argmin(bounds, lambda i: cost(i, slice(None)))
  return value, candidates[best]


def _share_fit(w_OxM: np.ndarray, rest_Ox3: np.ndarray, rot_TxMx3x3: np.ndarray, trans_TxMx3: np.ndarray,
               error_TxOx3: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
  """`merge`'s Kabsch candidate: the rigid motion taking each x_o to y_to = (share_to - e_to) / s_o with weights
  s_o^2 (share_to = sum_i w_oi G_i(t) x_o), from its weighted sums; every one of them is a matrix product over
  the vertices, none an array of every vertex in every frame but the error's."""
  s_O = w_OxM.sum(axis=1)
  s2_O = s_O ** 2
  mu_src_3 = s2_O @ rest_Ox3 / s2_O.sum()
  centred_Ox3 = rest_Ox3 - mu_src_3
  # sum_o s_o^2 y_to = sum_o s_o (share_to - e_to), and sum_o s_o^2 (x_o - mu) y_to^T likewise; the share's as the
  # features times the motions.
  features_OxF = _features(w_OxM, rest_Ox3)
  affine_Fx3T = _affine(rot_TxMx3x3, trans_TxMx3)
  num_t = rot_TxMx3x3.shape[0]
  sum_y_Tx3 = ((s_O @ features_OxF) @ affine_Fx3T).reshape(num_t, 3)
  cross_Tx3x3 = ((s_O[:, None] * centred_Ox3).T @ features_OxF @ affine_Fx3T).reshape(3, num_t, 3).transpose(1, 0, 2)
  if error_TxOx3 is not None:
    sum_y_Tx3 = sum_y_Tx3 - np.einsum("o,toj->tj", s_O, error_TxOx3)
    cross_Tx3x3 = cross_Tx3x3 - np.matmul((s_O[:, None] * centred_Ox3).T[None], error_TxOx3)
  return geometry.rigid_from_moments(mu_src_3, sum_y_Tx3 / s2_O.sum(), cross_Tx3x3)


def refit_vertices(on_O: np.ndarray, candidates_OxK: np.ndarray, rest_Vx3: np.ndarray, world_rot_TxKx3x3: np.ndarray,
                   world_trans_TxKx3: np.ndarray, target_TxVx3: np.ndarray, stop_above: float = np.inf,
                   order_O: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """New weights (O, K) for the vertices `on_O`, over their candidate components only, whose blend follows the
  target trajectories best (non-negative least squares over the clip, rows summing to one), and each vertex's
  largest distance from its target over the clip (O,). The vertices are solved in `order_O` (indices into
  `on_O`; default their order), and the first one farther than `stop_above` ends it: those left get distance
  inf (the caller then wants none of the new weights)."""
  num_k = world_rot_TxKx3x3.shape[1]
  out_OxK = np.zeros((len(on_O), num_k))
  dist_O = np.full(len(on_O), np.inf)
  for i in (range(len(on_O)) if order_O is None else order_O):
    v = on_O[i]
    cand = np.flatnonzero(candidates_OxK[i])
    if cand.size == 0:
      dist_O[i] = np.inf
      continue
    p_TxCx3 = (np.einsum("tcij,j->tci", world_rot_TxKx3x3[:, cand], rest_Vx3[v]) + world_trans_TxKx3[:, cand])
    y_Tx3 = target_TxVx3[:, v]
    scale = 1e3 * (1.0 + float(np.abs(y_Tx3).max()))  # the sum-to-one row, weighted to hold
    lhs = np.concatenate([p_TxCx3.transpose(0, 2, 1).reshape(-1, cand.size), np.full((1, cand.size), scale)])
    rhs = np.concatenate([y_Tx3.reshape(-1), [scale]])
    u = nnls(lhs, rhs)[0]
    if not u.sum() > 0:
      dist_O[i] = np.inf
      continue
    u = u / u.sum()
    out_OxK[i, cand] = u
    dist_O[i] = float(np.linalg.norm(np.einsum("tci,c->ti", p_TxCx3, u) - y_Tx3, axis=-1).max())
    if dist_O[i] > stop_above:
      break
  return out_OxK, dist_O


def drop_components(weights_VxK: np.ndarray, small_K: np.ndarray, rest_Vx3: np.ndarray,
                    world_rot_TxKx3x3: np.ndarray, world_trans_TxKx3: np.ndarray, error_TxVx3: np.ndarray,
                    near_VxK: np.ndarray, budget: float, sample_V: np.ndarray | None = None) -> np.ndarray:
  """Step 2 (in place on the weights and the error): each component of `small_K`, lightest first, goes if the
  blend can do without it within `budget`, else stays. Its weights go to the component (not small, or small and
  kept) whose motion keeps the blend closest to the input's (the smallest `fold_cost` with the error so far,
  found with the costs' maxima over `sample_V` as lower bounds: `_lazy_argmin`); or, when no single one does,
  the vertices it weights get new weights over the other components they carry or lie near (`refit_vertices`,
  towards the input's blend, its heaviest vertices first). Returns (K,) which components are left."""
  if sample_V is None:
    sample_V = bound_sample(len(rest_Vx3))
  mass_K = weights_VxK.sum(axis=0)
  alive_K = mass_K > 0
  pending_K = np.asarray(small_K, bool) & alive_K
  exact_TxVx3 = blend(weights_VxK, rest_Vx3, world_rot_TxKx3x3, world_trans_TxKx3) - error_TxVx3
  for c in np.flatnonzero(pending_K)[np.argsort(mass_K[pending_K], kind="stable")]:
    pending_K[c] = False
    targets_K = alive_K & ~pending_K
    targets_K[c] = False
    targets = np.flatnonzero(targets_K)
    if targets.size == 0:
      continue
    def cost(k, sample=None):
      return fold_cost(weights_VxK[:, c], rest_Vx3, world_rot_TxKx3x3[:, c], world_trans_TxKx3[:, c],
                       world_rot_TxKx3x3[:, k], world_trans_TxKx3[:, k], error_TxVx3, sample)

    best, best_cost = _lazy_argmin([cost(k, sample_V) for k in targets], lambda i: cost(targets[i]))
    if best_cost <= budget:
      fold(weights_VxK, error_TxVx3, rest_Vx3, world_rot_TxKx3x3, world_trans_TxKx3, c, int(targets[best]))
      alive_K[c] = False
      continue
    on_O = np.flatnonzero(weights_VxK[:, c] > 0)
    candidates_OxK = targets_K | (pending_K & (weights_VxK[on_O] > 0))
    new_OxK, dist_O = refit_vertices(on_O, candidates_OxK, rest_Vx3, world_rot_TxKx3x3, world_trans_TxKx3,
                                     exact_TxVx3, budget, np.argsort(-weights_VxK[on_O, c], kind="stable"))
    if dist_O.max() <= budget:
      weights_VxK[on_O] = new_OxK
      error_TxVx3[:, on_O] = (blend(new_OxK, rest_Vx3[on_O], world_rot_TxKx3x3, world_trans_TxKx3)
                              - exact_TxVx3[:, on_O])
      alive_K[c] = False
  return alive_K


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


def parts(weights_VxB: np.ndarray, rest_Vx3: np.ndarray, rot_TxBx3x3: np.ndarray, trans_TxBx3: np.ndarray,
          touch_BxB: np.ndarray, tolerance: float) -> np.ndarray:
  """Step 5's parts: (B,) for each bone the heaviest bone of its part. Touching parts join, cheapest first, while
  one motion moves the union's vertices to within `tolerance` of their blend (`merge` with no error so far)."""
  num_b = weights_VxB.shape[1]
  sample_V = bound_sample(len(rest_Vx3))
  groups = {b: [b] for b in range(num_b)}
  touch = np.array(touch_BxB, bool)

  def cost(a, b, sample=sample_V):  # (cost, True), or (a lower bound of it, False)
    value, motion = merge(weights_VxB, None, rest_Vx3, rot_TxBx3x3, trans_TxBx3, groups[a] + groups[b], sample)
    return value, motion is not None

  # Lazy greedy: the cheapest pair by the values held, each a cost or a lower bound of one; a bound that comes
  # first is replaced by its cost (in place, so ties go as they would with every cost known) until a cost does.
  costs = {(a, b): cost(a, b) for a in range(num_b) for b in range(a + 1, num_b) if touch[a, b]}
  while costs:
    (a, b), (best, exact) = min(costs.items(), key=lambda item: item[1][0])
    if best > tolerance:
      break
    if not exact:
      costs[(a, b)] = cost(a, b, None)[0], True
      continue
    groups[a] += groups.pop(b)
    touch[a] |= touch[b]
    touch[:, a] |= touch[:, b]
    touch[a, a] = False
    costs = {key: value for key, value in costs.items() if a not in key and b not in key}
    for c in groups:
      if c != a and touch[a, c]:
        costs[(min(a, c), max(a, c))] = cost(min(a, c), max(a, c))
  mass_B = weights_VxB.sum(axis=0)
  out = np.empty(num_b, np.int64)
  for members in groups.values():
    out[members] = max(members, key=lambda k: (mass_B[k], -k))
  return out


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
  rot = np.array(world_rot_TxKx3x3, np.float64)  # copies: step 3 gives merged components new motions
  trans = np.array(world_trans_TxKx3, np.float64)
  w = np.asarray(weights_VxK, np.float64)
  num_v, num_k = w.shape
  if rest.shape != (num_v, 3) or rot.ndim != 4 or rot.shape[1:] != (num_k, 3, 3) or trans.shape != rot.shape[:3]:
    raise ValueError(f"shapes do not match: rest {rest.shape}, weights {w.shape}, rotations {rot.shape}, "
                     f"translations {trans.shape}")
  lo, hi = rest.min(axis=0), rest.max(axis=0)
  diag = float(np.linalg.norm(hi - lo)) or 1.0
  faces = np.asarray(faces_Fx3, np.int64).reshape(-1, 3)

  # Steps 1-3 change the blend within one budget, tracked exactly: error_TxVx3 = (the rig's blend) - (the input's).
  budget = cfg.blend_tolerance * diag
  w = w / w.sum(axis=1, keepdims=True)
  exact_TxVx3 = blend(w, rest, rot, trans)
  cost_VxK = np.stack([np.linalg.norm(moved(rest, rot[:, k], trans[:, k]) - exact_TxVx3, axis=-1).max(axis=0)
                       for k in range(num_k)], axis=1)
  w = prune_weights(w, cfg.min_influence, cost_VxK, cfg.prune_share * budget)
  error_TxVx3 = blend(w, rest, rot, trans) - exact_TxVx3
  mass_K = w.sum(axis=0)
  small_K = mass_K < cfg.min_mass_fraction * num_v
  small_K[np.argmax(mass_K)] = False
  # Where the parts meet is read from the influences of at least min_influence (those step 1 kept below it for
  # the blend's sake are not contacts).
  def contacts(w):
    return np.where(w >= cfg.min_influence, w, 0.0)

  near_VxK = touching(contacts(w), faces, rest, cfg.touch_distance * diag)[1]
  sample_V = bound_sample(num_v)  # the vertices whose maxima bound the greedy steps' costs
  kept = np.flatnonzero(drop_components(w, small_K, rest, rot, trans, error_TxVx3, near_VxK, budget, sample_V))
  w, rot, trans = w[:, kept], rot[:, kept], trans[:, kept]
  groups = [[int(k)] for k in kept]

  # Step 3: merge the cheapest touching pair while the blend stays within the budget (the heavier survives).
  touch, near_VxM = touching(contacts(w), faces, rest, cfg.touch_distance * diag)
  cost: dict[tuple[int, int], tuple[float, tuple[np.ndarray, np.ndarray]]] = {}

  def pair_cost(a, b, sample=sample_V):  # (cost, motion), or (a lower bound of the cost, None)
    return merge(w, error_TxVx3, rest, rot, trans, (a, b), sample)

  def key_of(c, d):
    return (c, d) if (w[:, c].sum(), -c) >= (w[:, d].sum(), -d) else (d, c)

  alive = list(range(len(groups)))
  for i, c in enumerate(alive):
    for d in alive[i + 1:]:
      if touch[c, d]:
        cost[key_of(c, d)] = pair_cost(*key_of(c, d))
  while cost:  # lazy greedy, as in `parts`
    (a, b), (best, motion) = min(cost.items(), key=lambda item: item[1][0])
    if best > budget:
      break
    if motion is None:
      cost[(a, b)] = pair_cost(a, b, None)
      continue
    changed_V = (w[:, b] > 0) | (w[:, a] > 0)
    fold(w, error_TxVx3, rest, rot, trans, b, a, motion)
    groups[a] += groups[b]
    near_VxM[:, a] |= near_VxM[:, b]
    touch[a] |= touch[b]
    touch[:, a] |= touch[:, b]
    touch[a, a] = False
    touch[b] = touch[:, b] = False
    alive.remove(b)
    # The pairs with a or b, and those whose vertices the merge moved, are costed again (the heavier first).
    stale = [key for key in cost if a in key or b in key or np.any(w[changed_V][:, list(key)] > 0)]
    for key in stale:
      del cost[key]
    for i, c in enumerate(alive):
      for d in alive[i + 1:]:
        if touch[c, d] and key_of(c, d) not in cost:
          cost[key_of(c, d)] = pair_cost(*key_of(c, d))
  w, rot, trans, near_VxM = w[:, alive], rot[:, alive], trans[:, alive], near_VxM[:, alive]
  touch = touch[np.ix_(alive, alive)]
  groups = [groups[a] for a in alive]
  num_b = len(alive)

  # Steps 4-5: joints of the candidate pairs, then the tree.
  min_angle = np.deg2rad(cfg.joint_min_angle_deg)
  labels_V = np.argmax(w, axis=1)

  def joint(a, b):
    prior = boundary_point(rest, contacts(w), near_VxM, a, b)
    q, _, from_motion = fit_joint(rot[:, a], trans[:, a], rot[:, b], trans[:, b], prior, min_angle)
    pair = rest[(w[:, a] >= cfg.min_influence) | (w[:, b] >= cfg.min_influence)]
    margin = cfg.touch_distance * diag
    inside = np.all(q >= pair.min(axis=0) - margin) and np.all(q <= pair.max(axis=0) + margin)
    if not inside or np.linalg.norm(q - prior) > cfg.joint_reach * diag:
      q, from_motion = prior, False
    q = np.clip(q, lo, hi)
    residual = joint_residual(rot[:, a] - rot[:, b], trans[:, a] - trans[:, b], q)
    radius = min(float(np.sqrt(np.mean(np.sum(np.square(rest[w[:, c] >= cfg.min_influence] - prior), -1))))
                 for c in (a, b))
    sliding = slide_residual(rot[:, a], trans[:, a], rot[:, b], trans[:, b], prior, radius)
    if sliding < residual:
      q, residual, from_motion = np.clip(prior, lo, hi), sliding, False
    return q, residual, from_motion

  # The tree of the major components (total weight at least min_mass_fraction * V); the minor ones, kept only
  # because the budget needs them, are leaves under the major component they share most weight with.
  mass_B = w.sum(axis=0)
  top = int(np.argmax(mass_B))
  part_B = parts(w, rest, rot, trans, touch, cfg.part_tolerance * diag)
  major_B = (part_B == np.arange(num_b)) & (mass_B >= cfg.min_mass_fraction * num_v)
  major_B[top] = True
  major = np.flatnonzero(major_B)
  joints: dict[tuple[int, int], tuple[np.ndarray, float, bool]] = {}
  edges = []
  for i, a in enumerate(major):
    for b in major[i + 1:]:
      if touch[a, b]:
        joints[(a, b)] = joints[(b, a)] = joint(a, b)
        edges.append((joints[(a, b)][1], i, int(np.searchsorted(major, b))))
  # Separate pieces that touch nothing: joined by their cheapest pairs, after every touching pair.
  offset = 1.0 + sum(e[0] for e in edges)
  for i, a in enumerate(major):
    for j in range(i + 1, len(major)):
      b = major[j]
      if not touch[a, b]:
        edges.append((offset + float(np.sqrt(np.mean(np.sum(np.square(trans[:, a] - trans[:, b]), -1)))), i, j))
  parents_major = spanning_tree(len(major), edges, int(np.searchsorted(major, top)))
  parents_in = np.full(num_b, -1, np.int64)
  parents_in[major] = np.where(parents_major < 0, -1, major[np.maximum(parents_major, 0)])
  for m in np.flatnonzero(~major_B):
    if major_B[part_B[m]]:
      parents_in[m] = part_B[m]
      continue
    share_B = contacts(w)[:, m] @ (contacts(w) + near_VxM)
    share_B[~major_B] = -1.0
    parents_in[m] = int(np.argmax(share_B))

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
             joint_from_motion=from_motion, minor=~major_B[order_arr])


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
