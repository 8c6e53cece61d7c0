"""The rig builder against known skeletons: the generator's true trees and pivots, hand-made hinges and slides."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from blarm_jax import rig as rig_lib
from blarm_jax.data import synthetic

MOVING = synthetic.SyntheticConfig(static_joint_prob=0.0, root_static_prob=0.0, static_sequence_prob=0.0)


def _frame0_relative(truth: synthetic.SyntheticRig):
  """Part motions from frame 0 (the rest pose of a fit) and the true pivots at frame 0."""
  world = truth.transforms @ np.linalg.inv(truth.transforms[0])[None]
  carrier = truth.transforms[0][np.maximum(truth.parents, 0)]
  pivots0 = np.einsum("pij,pj->pi", carrier[:, :3, :3], truth.pivots) + carrier[:, :3, 3]
  return world, pivots0


def _bone_parts(rig: rig_lib.Rig, truth_weights_VxP: np.ndarray) -> np.ndarray:
  """The true part each bone overlaps most (by weight)."""
  return np.argmax(rig.weights.T @ truth_weights_VxP, axis=1)


def _box_points(lo, hi, n, rng):
  return rng.uniform(lo, hi, size=(n, 3))


def _two_parts(rng, child_motion_Tx4x4, num_v=400):
  """Bar A on x in [0, 1], bar B on x in [1, 2], weights blending over x in [0.9, 1.1]; A still, B moved."""
  rest = np.concatenate([_box_points([0, 0, 0], [1, 0.2, 0.2], num_v // 2, rng),
                         _box_points([1, 0, 0], [2, 0.2, 0.2], num_v // 2, rng)])
  wb = np.clip((rest[:, 0] - 0.9) / 0.2, 0, 1)
  weights = np.stack([1 - wb, wb], axis=1)
  num_t = child_motion_Tx4x4.shape[0]
  world = np.tile(np.eye(4), (num_t, 2, 1, 1))
  world[:, 1] = child_motion_Tx4x4
  return rest, weights, world


def _about(pivot, rot_Tx3x3):
  out = np.tile(np.eye(4), (len(rot_Tx3x3), 1, 1))
  out[:, :3, :3] = rot_Tx3x3
  out[:, :3, 3] = pivot - rot_Tx3x3 @ pivot
  return out


# ----------------------------------------------------------------------------------------------- true skeletons


@pytest.mark.parametrize("seed", range(10))
def test_true_components_give_the_true_tree_and_joints_near_the_true_pivots(seed):
  seq, truth = synthetic.generate_with_rig(seed, num_frames=24, config=MOVING)
  world, pivots0 = _frame0_relative(truth)
  rest = seq.vertices[0].astype(np.float64)
  # Every moving part its own part of the skeleton (by default a joint that moves no vertex by 1% of the diagonal
  # is not one; test_a_part_split_into_two_components_is_one_bone_with_a_leaf).
  rig = rig_lib.build_rig(rest, seq.faces, truth.weights, world[..., :3, :3], world[..., :3, 3],
                          rig_lib.RigConfig(part_tolerance=0.0))
  part_B = _bone_parts(rig, truth.weights)
  # One bone per part, and each bone's parent is its part's true parent.
  assert sorted(part_B) == list(range(len(truth.parents)))
  assert part_B[0] == 0 and rig.names[0] == "root"
  np.testing.assert_array_equal([truth.parents[p] for p in part_B[1:]], part_B[rig.parents[1:]])
  diag = np.linalg.norm(rest.max(0) - rest.min(0))
  for b in range(1, rig.num_bones):
    error = np.linalg.norm(rig.heads[b] - pivots0[part_B[b]]) / diag
    # A ball or two-hinge joint is a point the motion fixes; a hinge fixes only its axis (the head is the axis point
    # nearest the parts' contact); a slide fixes nothing and its head sits at the contact of the two parts.
    kind, dofs = truth.joint_types[part_B[b]], truth.joint_dofs[part_B[b]]
    bound = 0.06 if kind == "prismatic" else 0.025 if dofs == 1 else 0.002
    assert error < bound, (b, kind, dofs, error)


def test_a_still_joint_merges_its_parts_into_one_bone():
  rng = np.random.default_rng(0)
  rest, weights, world = _two_parts(rng, _about(np.array([1, 0.1, 0.1]), np.tile(np.eye(3), (6, 1, 1))))
  world[:, :, :3, 3] += rng.normal(size=(6, 1, 3)) * 0.3  # both move together
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  assert rig.names == ("root",) and rig.num_bones == 1
  np.testing.assert_allclose(rig.weights, 1.0)


def test_a_rigid_object_gives_one_bone_whatever_its_components():
  rng = np.random.default_rng(1)
  rest = rng.normal(size=(300, 3))
  logits = rng.normal(size=(300, 7)) * 3
  weights = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
  rot = Rotation.random(10, random_state=2).as_matrix()
  trans = rng.normal(size=(10, 3))
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, np.repeat(rot[:, None], 7, 1),
                          np.repeat(trans[:, None], 7, 1))
  assert rig.num_bones == 1 and rig.parents.tolist() == [-1]
  assert sorted(rig.components[0]) == list(range(7))
  np.testing.assert_allclose(rig.world_rot[:, 0], rot, atol=1e-12)
  assert np.all(rig.heads >= rest.min(0)) and np.all(rig.heads <= rest.max(0))


def _rod(start, end, n):
  return start + np.linspace(0.0, 1.0, n)[:, None] * (np.asarray(end, float) - start)


def test_components_that_split_a_rigid_part_merge_into_its_motion():
  # Two rods meeting at the origin, each weighted to its own component, moved by one rigid motion G; but each
  # component's motion is G after a turn about its own rod, which leaves its rod where G puts it and moves the other
  # rod. Keeping either motion moves the other rod by up to 0.3 * |rod|; the part's own motion, fitted to the blend,
  # moves nothing.
  num_t, n = 8, 50
  rest = np.concatenate([_rod(np.zeros(3), [1.0, 0, 0], n), _rod(np.zeros(3), [0, 1.0, 0], n)])
  weights = np.repeat(np.eye(2), n, axis=0)
  rng = np.random.default_rng(4)
  g_rot = Rotation.from_rotvec(rng.normal(size=(num_t, 3)) * 0.4).as_matrix()
  g_trans = rng.normal(size=(num_t, 3)) * 0.2
  turns = [Rotation.from_rotvec(np.outer(np.full(num_t, 0.3), axis)).as_matrix() for axis in np.eye(3)[:2]]
  rot = np.stack([g_rot @ turn for turn in turns], axis=1)
  trans = np.repeat(g_trans[:, None], 2, axis=1)  # the turns' axes pass through the origin
  still = np.zeros((num_t, len(rest), 3))
  cost, (m_rot, m_trans) = rig_lib.merge(weights, still, rest, rot, trans, (0, 1))
  assert cost < 1e-9
  np.testing.assert_allclose(m_rot, g_rot, atol=1e-9)
  np.testing.assert_allclose(m_trans, g_trans, atol=1e-9)
  kept_a = np.linalg.norm(rig_lib.moved(rest[n:], rot[:, 0], trans[:, 0]) - rig_lib.moved(rest[n:], g_rot, g_trans),
                          axis=-1).max()
  assert kept_a > 0.25
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, rot, trans)
  assert rig.num_bones == 1
  np.testing.assert_allclose(rig.world_rot[:, 0], g_rot, atol=1e-9)


def test_a_part_split_into_two_components_is_one_bone_with_a_leaf():
  # A bar moved rigidly, its two halves by components whose motions differ by a turn of up to 1 degree about the
  # middle: one motion for both leaves the blend by more than its budget (0.1% of the diagonal), less than a
  # part's tolerance (1%).
  rng = np.random.default_rng(5)
  angle = np.deg2rad(1.0) * np.sin(np.linspace(0.0, 3.0, 12))
  turn = _about(np.array([1.0, 0.1, 0.1]), Rotation.from_rotvec(angle[:, None] * [0.0, 0.0, 1.0]).as_matrix())
  rest, weights, world = _two_parts(rng, turn)
  lift = _about(np.zeros(3), Rotation.from_rotvec(rng.normal(size=(12, 3)) * 0.3).as_matrix())
  world = lift[:, None] @ world
  diag = np.linalg.norm(rest.max(0) - rest.min(0))
  far = np.linalg.norm(rig_lib.moved(rest, world[:, 0, :3, :3], world[:, 0, :3, 3])
                       - rig_lib.moved(rest, world[:, 1, :3, :3], world[:, 1, :3, 3]), axis=-1).max() / diag
  assert 0.002 < far < 0.01
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  assert rig.parents.tolist() == [-1, 0] and rig.minor.tolist() == [False, True]
  exact = rig_lib.blend(weights, rest, world[..., :3, :3], world[..., :3, 3])
  assert np.abs(rig_lib.blend(rig.weights, rest, rig.world_rot, rig.world_trans) - exact).max() <= 1e-3 * diag
  every_part = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3],
                                 rig_lib.RigConfig(part_tolerance=0.0))
  assert every_part.parents.tolist() == [-1, 0] and every_part.minor.tolist() == [False, False]


# ----------------------------------------------------------------------------------------------- joints


def test_a_ball_joint_head_is_its_pivot():
  rng = np.random.default_rng(2)
  pivot = np.array([1.0, 0.1, 0.1])
  rot = Rotation.from_rotvec(rng.normal(size=(12, 3)) * 0.5).as_matrix()
  rest, weights, world = _two_parts(rng, _about(pivot, rot))
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  assert rig.num_bones == 2 and rig.parents.tolist() == [-1, 0]
  assert rig.joint_from_motion[1]
  np.testing.assert_allclose(rig.heads[1], pivot, atol=1e-3)
  assert rig.joint_residual[1] < 1e-3


def test_a_hinge_head_lies_on_its_axis_at_the_boundary():
  rng = np.random.default_rng(3)
  pivot, axis = np.array([1.0, 0.1, 0.1]), np.array([0.0, 0.0, 1.0])
  rot = Rotation.from_rotvec(np.linspace(-0.8, 0.8, 12)[:, None] * axis).as_matrix()
  rest, weights, world = _two_parts(rng, _about(pivot, rot))
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  head = rig.heads[1]
  off_axis = (head - pivot) - ((head - pivot) @ axis) * axis
  assert np.linalg.norm(off_axis) < 1e-3
  # Along the axis: the height of the vertices the two parts share (the bars span z in [0, 0.2]).
  shared = rest[(weights > 0.01).all(axis=1)]
  assert abs(head[2] - shared[:, 2].mean()) < 0.01


def test_a_slide_keeps_its_head_at_the_contact_and_gets_translation_keys():
  rng = np.random.default_rng(4)
  num_t = 10
  slide = np.tile(np.eye(4), (num_t, 1, 1))
  slide[:, 0, 3] = np.linspace(0, 0.3, num_t)
  rest, weights, world = _two_parts(rng, slide)
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  assert rig.num_bones == 2 and not rig.joint_from_motion[1]
  assert abs(rig.heads[1, 0] - 1.0) < 0.05  # the contact of the two bars, x = 1
  motion = rig_lib.local_motion(rig.parents, rig.rest_world, rig.world_rot, rig.world_trans, 1e-6)
  assert motion.slides.tolist() == [True, True]
  # A hinge does not slide: its local translation is its rest value.
  rest, weights, world = _two_parts(rng, _about(np.array([1, 0.1, 0.1]), Rotation.from_rotvec(
      np.linspace(0, 1, num_t)[:, None] * [0, 1, 0]).as_matrix()))
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  diag = np.linalg.norm(rest.max(0) - rest.min(0))
  motion = rig_lib.local_motion(rig.parents, rig.rest_world, rig.world_rot, rig.world_trans, 1e-4 * diag)
  assert motion.slides.tolist() == [True, False]


def test_local_motion_composes_back_to_the_world_motion():
  rng = np.random.default_rng(5)
  parents = np.array([-1, 0, 1, 1, 0])
  rest_world = np.tile(np.eye(4), (5, 1, 1))
  rest_world[:, :3, :3] = Rotation.random(5, random_state=6).as_matrix()
  rest_world[:, :3, 3] = rng.normal(size=(5, 3))
  rot = Rotation.random(8 * 5, random_state=7).as_matrix().reshape(8, 5, 3, 3)
  trans = rng.normal(size=(8, 5, 3))
  motion = rig_lib.local_motion(parents, rest_world, rot, trans, slide_tolerance=0.0)
  skin = motion.joint_world @ np.linalg.inv(rest_world)[None]
  np.testing.assert_allclose(skin[..., :3, :3], rot, atol=1e-12)
  np.testing.assert_allclose(skin[..., :3, 3], trans, atol=1e-12)
  # The hierarchy by hand: world = parent's world @ local.
  local = np.tile(np.eye(4), (8, 5, 1, 1))
  local[..., :3, :3], local[..., :3, 3] = motion.local_rot, motion.local_trans
  np.testing.assert_allclose(motion.joint_world[:, 2], motion.joint_world[:, 1] @ local[:, 2], atol=1e-12)
  np.testing.assert_allclose(motion.joint_world[:, 1], local[:, 0] @ local[:, 1], atol=1e-12)


# ----------------------------------------------------------------------------------------------- pruning, names


def _blend_error(rig: rig_lib.Rig, rest, weights, world) -> float:
  """The largest distance (any frame) between the rig's blend and the input's, as a fraction of the diagonal."""
  exact = rig_lib.blend(weights / weights.sum(1, keepdims=True), rest, world[..., :3, :3], world[..., :3, 3])
  built = rig_lib.blend(rig.weights, rest, rig.world_rot, rig.world_trans)
  return float(np.linalg.norm(built - exact, axis=-1).max() / np.linalg.norm(rest.max(0) - rest.min(0)))


def test_negligible_components_and_influences_are_pruned():
  seq, truth = synthetic.generate_with_rig(3, num_frames=12, config=MOVING)
  world, _ = _frame0_relative(truth)
  rest = seq.vertices[0].astype(np.float64)
  num_p = len(truth.parents)
  rng = np.random.default_rng(8)
  # Two extra components: one with no weight, one with only tiny influences that moves nearly as the root part
  # (a turn of half a degree about the object's centre); and tiny noise on every part.
  weights = np.concatenate([truth.weights, np.zeros((len(rest), 1)), rng.uniform(0, 0.004, (len(rest), 1))], 1)
  weights[:, :num_p] += rng.uniform(0, 0.0002, (len(rest), num_p))
  weights /= weights.sum(1, keepdims=True)
  nudge = _about(rest.mean(0), Rotation.from_rotvec(rng.normal(size=(len(world), 3)) * np.deg2rad(0.5) / np.sqrt(3)
                                                    ).as_matrix())
  extra = np.concatenate([world, world[:, :1], world[:, :1] @ nudge[:, None]], axis=1)
  rig = rig_lib.build_rig(rest, seq.faces, weights, extra[..., :3, :3], extra[..., :3, 3])
  used = {c for group in rig.components for c in group}
  assert num_p not in used and num_p + 1 not in used
  assert rig.num_bones == num_p
  assert np.all(rig.weights.max(axis=0) > 0)  # every bone weights some vertex
  # Influences below min_influence go wherever that keeps the blend within budget: nearly all of them here.
  small = (rig.weights > 0) & (rig.weights < rig_lib.RigConfig().min_influence)
  assert small.sum() < 0.02 * (weights < rig_lib.RigConfig().min_influence).sum()
  np.testing.assert_allclose(rig.weights.sum(1), 1.0)
  assert _blend_error(rig, rest, weights, extra) <= rig_lib.RigConfig().blend_tolerance + 1e-9
  lo, hi = rest.min(0), rest.max(0)
  assert np.all((rig.heads >= lo) & (rig.heads <= hi))


def test_a_light_component_that_moves_its_vertices_alone_is_kept():
  rng = np.random.default_rng(10)
  num_t = 8
  hinge = _about(np.array([1, 0.1, 0.1]), Rotation.from_rotvec(np.linspace(0, 0.6, num_t)[:, None] * [0, 0, 1]
                                                               ).as_matrix())
  rest, weights, world = _two_parts(rng, hinge)
  # A third component owns three vertices at the far end of bar B (0.75% of the vertices, below
  # min_mass_fraction) and moves them out of the bar: no other component, nor any blend of them, follows it.
  tip = np.argsort(rest[:, 0])[-3:]
  weights = np.concatenate([weights, np.zeros((len(rest), 1))], axis=1)
  weights[tip] = [0.0, 0.4, 0.6]
  lift = hinge.copy()
  lift[:, 1, 3] += np.linspace(0, 0.3, num_t)
  world = np.concatenate([world, lift[:, None]], axis=1)
  rig = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3])
  assert rig.num_bones == 3 and sorted(c for group in rig.components for c in group) == [0, 1, 2]
  assert _blend_error(rig, rest, weights, world) <= rig_lib.RigConfig().blend_tolerance
  # With a budget of 15% of the diagonal it is folded away, moving the tip by about 0.6 * 0.3 (9% of the diagonal);
  # the hinge stays (folding bar B moves its end by about 0.6, 30%).
  loose = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, world[..., :3, :3], world[..., :3, 3],
                            rig_lib.RigConfig(blend_tolerance=0.15))
  assert loose.num_bones == 2 and _blend_error(loose, rest, weights, world) > 0.05


def test_names_follow_the_tree():
  seq, truth = synthetic.generate_with_rig(0, num_frames=12, config=MOVING)
  world, _ = _frame0_relative(truth)
  rig = rig_lib.build_rig(seq.vertices[0], seq.faces, truth.weights, world[..., :3, :3], world[..., :3, 3])
  assert rig.names[0] == "root" and rig.parents[0] == -1
  for i in range(1, rig.num_bones):
    assert rig.parents[i] < i
    assert rig.names[i] == f"bone_{rig.parents[i]:02d}_{i:02d}"
  assert rig_lib.bone_names(np.array([-1] + [0] * 120))[-1] == "bone_000_120"
  text = rig_lib.describe(rig)
  assert text.splitlines()[0].startswith("root") and len(text.splitlines()) == rig.num_bones


def test_rest_frames_point_y_along_the_bone():
  rng = np.random.default_rng(10)
  heads = rng.normal(size=(6, 3))
  tails = heads + rng.normal(size=(6, 3))
  tails[4] = heads[4] + [0, -2.0, 0]  # straight down: the half turn
  tails[5] = heads[5] + [0, 3.0, 0]
  frames = rig_lib.rest_frames(heads, tails)
  for i in range(6):
    direction = (tails[i] - heads[i]) / np.linalg.norm(tails[i] - heads[i])
    np.testing.assert_allclose(frames[i, :3, 1], direction, atol=1e-12)
    np.testing.assert_allclose(frames[i, :3, :3] @ frames[i, :3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frames[i, :3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(frames[i, :3, 3], heads[i])


# ----------------------------------------------------------------------------------------------- dense meshes


def test_blend_is_each_vertex_sum_of_its_weighted_motions():
  rng = np.random.default_rng(11)
  rest = rng.normal(size=(7, 3))
  weights = rng.random((7, 3))
  rot = Rotation.random(4 * 3, random_state=3).as_matrix().reshape(4, 3, 3, 3)
  trans = rng.normal(size=(4, 3, 3))
  expected = np.array([[sum(weights[v, k] * (rot[t, k] @ rest[v] + trans[t, k]) for k in range(3))
                        for v in range(7)] for t in range(4)])
  np.testing.assert_allclose(rig_lib.blend(weights, rest, rot, trans), expected, rtol=0, atol=1e-12)


def test_the_lazy_argmin_is_numpys_argmin_of_the_values_and_skips_what_its_bounds_rule_out():
  bounds = [0.1, 0.5, 0.2, 2.0]
  values = [1.0, 0.6, 0.6, 2.5]  # the smallest bound's value is not the smallest; 1 and 2 tie
  evaluated = []

  def evaluate(i):
    evaluated.append(i)
    return values[i]

  assert rig_lib._lazy_argmin(bounds, evaluate) == (int(np.argmin(values)), 0.6)
  assert sorted(evaluated) == [0, 1, 2]


def _spiked_bars(rng, num_t=8):
  """Three bars along x (a still body on [0, 2], a limb on [2, 4] turning up to 30 degrees about z at x = 2, and
  a tip on [4, 6] that follows the limb and turns 4 degrees more about x = 4), one-hot weights, 6,000 vertices:
  more than the greedy steps' bound sample holds. Four of the tip's vertices, none of them in that sample, are
  moved onto a spike reaching y = 8, where the tip's extra turn moves them by more than a part's tolerance."""
  num_v = 6000
  rest = np.sort(rng.uniform([0, 0, 0], [6, 0.3, 0.3], size=(num_v, 3)), axis=0)
  rest[:, 1:] = rng.uniform(0, 0.3, size=(num_v, 2))
  unsampled_tip = np.flatnonzero(~rig_lib.bound_sample(num_v) & (rest[:, 0] > 5.0))[:4]
  rest[unsampled_tip] = [[5.5, 2.0, 0.1], [5.5, 4.0, 0.1], [5.5, 6.0, 0.1], [5.5, 8.0, 0.1]]
  weights = np.eye(3)[np.digitize(rest[:, 0], [2.0, 4.0])]
  angle = np.deg2rad(30.0) * np.sin(np.linspace(0.0, 2.5, num_t))
  limb = _about(np.array([2.0, 0.15, 0.15]), Rotation.from_rotvec(angle[:, None] * [0, 0, 1.0]).as_matrix())
  extra = _about(np.array([4.0, 0.15, 0.15]),
                 Rotation.from_rotvec(np.deg2rad(4.0) * np.sin(np.linspace(0.0, 3.0, num_t))[:, None]
                                      * [0, 0, 1.0]).as_matrix())
  world = np.stack([np.tile(np.eye(4), (num_t, 1, 1)), limb, limb @ extra], axis=1)
  return rest, weights, world, unsampled_tip


def test_a_merge_bound_from_the_sample_stays_below_the_cost_that_every_vertex_gives():
  rest, weights, world, spike = _spiked_bars(np.random.default_rng(12))
  rot, trans = world[..., :3, :3], world[..., :3, 3]
  error = np.random.default_rng(13).normal(size=(rot.shape[0], len(rest), 3)) * 1e-3
  cost, (m_rot, m_trans) = rig_lib.merge(weights, error, rest, rot, trans, (1, 2))
  bound, no_motion = rig_lib.merge(weights, error, rest, rot, trans, (1, 2), rig_lib.bound_sample(len(rest)))
  assert no_motion is None and bound < cost

  # The cost by its definition, on every vertex the pair weights: the cheapest of the members' motions and the
  # Kabsch fit of where the pair's share of the blend should take each vertex (weights s^2).
  on = np.flatnonzero(weights[:, 1:].sum(1) > 0)
  s = weights[on, 1:].sum(1)
  share = sum(weights[on, k][None, :, None] * rig_lib.moved(rest[on], rot[:, k], trans[:, k]) for k in (1, 2))

  def brute(g_rot, g_trans):
    return np.linalg.norm(error[:, on] + s[None, :, None] * rig_lib.moved(rest[on], g_rot, g_trans) - share,
                          axis=-1).max()

  from blarm_jax import geometry
  kabsch = geometry.rigid_fit(rest[on], (share - error[:, on]) / s[None, :, None], s ** 2)
  expected = min(brute(rot[:, 1], trans[:, 1]), brute(rot[:, 2], trans[:, 2]), brute(*kabsch))
  np.testing.assert_allclose(cost, expected, rtol=1e-12)
  np.testing.assert_allclose(brute(m_rot, m_trans), cost, rtol=1e-12)
  # Above a part's tolerance (1% of the diagonal) on the spike alone, which the sample misses.
  tolerance = 0.01 * np.linalg.norm(rest.max(0) - rest.min(0))
  assert rig_lib.merge(weights, None, rest, rot, trans, (1, 2))[0] > tolerance
  assert rig_lib.merge(weights, None, rest, rot, trans, (1, 2), rig_lib.bound_sample(len(rest)))[0] < tolerance


def test_the_lazy_greedy_builds_the_rig_that_every_exact_cost_builds(monkeypatch):
  rest, weights, world, _ = _spiked_bars(np.random.default_rng(12))
  rot, trans = world[..., :3, :3], world[..., :3, 3]
  lazy = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, rot, trans)
  monkeypatch.setattr(rig_lib, "BOUND_SAMPLE", 10 ** 9)
  exact = rig_lib.build_rig(rest, np.zeros((0, 3), int), weights, rot, trans)
  # The tip's extra turn moves the spike by more than a part's tolerance (1% of the diagonal): three parts, three
  # major bones, however few vertices show it.
  assert exact.num_bones == 3 and not exact.minor.any()
  assert lazy.parents.tolist() == exact.parents.tolist() and lazy.minor.tolist() == exact.minor.tolist()
  assert lazy.components == exact.components
  np.testing.assert_array_equal(lazy.weights, exact.weights)
  np.testing.assert_array_equal(lazy.world_rot, exact.world_rot)
  np.testing.assert_array_equal(lazy.heads, exact.heads)
