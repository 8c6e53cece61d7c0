"""The articulation's first start: turns of the components about their joints, found from the silhouettes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import jax.numpy as jnp
import pytest
from scipy.spatial.transform import Rotation

from blarm_jax import geometry
from blarm_jax.fit import articulate, camera as fit_camera, pose_search, stage
from blarm_jax.ops import projection as proj
from blarm_jax.render import render_sequence

SIZE = 128


def _strip(num_x: int = 40, num_y: int = 4):
  """A flat strip along x (z = 0) in three parts by x: [-2, -1) part 0, [-1, 1) part 1, [1, 2] part 2. No vertex
  lies on a boundary, so every edge between two parts straddles x = -1 or x = 1."""
  xs = -1.95 + 0.1 * np.arange(num_x)
  ys = np.linspace(-0.3, 0.3, num_y)
  verts = np.array([[x, y, 0.0] for x in xs for y in ys])
  index = np.arange(num_x * num_y).reshape(num_x, num_y)
  faces = []
  for i in range(num_x - 1):
    for j in range(num_y - 1):
      a, b, c, d = index[i, j], index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]
      faces += [(a, b, c), (a, c, d)]
  labels = np.digitize(verts[:, 0], [-1.0, 1.0])
  weights = np.eye(3)[labels]
  return verts, np.array(faces, np.int64), weights


def test_the_joint_tree_of_three_parts():
  verts, faces, weights = _strip()
  tree = pose_search.joint_tree(verts, faces, weights)
  # The middle part dominates the most vertices: the root; the two ends hang on it at their boundaries.
  assert tree.parents.tolist() == [1, -1, 1]
  assert tree.order[0] == 1 and sorted(tree.order) == [0, 1, 2]
  np.testing.assert_allclose(tree.pivots[0], [-1.0, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(tree.pivots[2], [1.0, 0.0, 0.0], atol=1e-12)
  assert tree.movable.tolist() == [0, 2]


def test_forward_kinematics_carries_the_subtree():
  pivots = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.5, 0.0]])
  tree = pose_search.JointTree(parents=np.array([-1, 0, 1]), order=(0, 1, 2), pivots=pivots,
                               movable=np.array([1, 2], np.int32))
  turn_1 = Rotation.from_rotvec([0.0, 0.0, 0.7]).as_matrix()
  turn_2 = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
  local = np.stack([np.eye(3), turn_1, turn_2])
  rot, trans = pose_search.forward(jnp.asarray(local), tree.parents, tree.order, tree.pivots)
  rot, trans = np.asarray(rot, np.float64), np.asarray(trans, np.float64)

  def about(turn, pivot):
    return lambda x: turn @ (x - pivot) + pivot
  move_1 = about(turn_1, pivots[1])
  x = np.array([2.7, -0.4, 0.3])
  # Part 2 turns about its own joint, then goes where part 1's turn takes it.
  np.testing.assert_allclose(rot[2] @ x + trans[2], move_1(about(turn_2, pivots[2])(x)), atol=1e-6)
  np.testing.assert_allclose(rot[1] @ x + trans[1], move_1(x), atol=1e-6)
  np.testing.assert_allclose(rot[0], np.eye(3), atol=1e-7)
  # A joint stays where its parent takes it.
  np.testing.assert_allclose(rot[2] @ pivots[2] + trans[2], move_1(pivots[2]), atol=1e-6)


def test_subtrees_and_the_grown_grid():
  # A tree 0 <- 1 <- 2, 0 <- 3: part 1's subtree holds 2, the root's everything, a leaf only itself.
  below = pose_search.subtrees(np.array([-1, 0, 1, 0]))
  assert below.tolist() == [[True, True, True, True], [False, True, True, False], [False, False, True, False],
                            [False, False, False, True]]
  # Growing by one cell is the maximum over each 3 x 3 neighbourhood, the outside counting as empty.
  grid = (np.random.default_rng(0).uniform(size=(2, 9, 7)) > 0.8).astype(np.float32)
  padded = np.pad(grid, ((0, 0), (1, 1), (1, 1)))
  brute = np.max([padded[:, i:i + 9, j:j + 7] for i in range(3) for j in range(3)], axis=0)
  np.testing.assert_array_equal(np.asarray(pose_search._grown(jnp.asarray(grid))), brute)


def test_the_search_finds_a_limb_turned_in_the_image():
  """Part 2 of the strip turns about its joint by 20 then 40 degrees in the image plane; the masks are drawn by the
  face-id renderer, not by the search's own splatting."""
  verts, faces, weights = _strip()
  view = np.eye(4)
  view[2, 3] = -6.0
  camera = fit_camera.FitCamera(view, 40.0, SIZE, SIZE)
  angles = np.radians([0.0, 20.0, 40.0])
  posed = []
  for angle in angles:
    turn = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
    moved = verts.copy()
    on_2 = weights[:, 2] > 0.5
    moved[on_2] = (verts[on_2] - [1.0, 0.0, 0.0]) @ turn.T + [1.0, 0.0, 0.0]
    posed.append(moved)
  masks = stage.silhouettes(np.stack(posed), faces, camera)
  still_rot = np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
  rot, trans, tree = pose_search.search_turns(verts, faces, weights, camera, masks, still_rot, np.zeros((3, 3)))
  for t, angle in enumerate(angles):
    found = Rotation.from_matrix(rot[t, 2]).as_rotvec()
    assert abs(np.degrees(found[2] - angle)) < 4.0, (t, np.degrees(found))
    # The other end and the root do not move where the silhouette does not ask them to.
    assert Rotation.from_matrix(rot[t, 0]).magnitude() < 1e-6 and Rotation.from_matrix(rot[t, 1]).magnitude() < 1e-6
    # Part 2's joint stays on the root's end.
    np.testing.assert_allclose(rot[t, 2] @ tree.pivots[2] + trans[t, 2], tree.pivots[2], atol=1e-5)


def test_the_tracks_score_the_turns():
  """Masks that never change (the rest silhouette) and tracks on part 2 that follow its turn by 25 degrees in the
  image plane: scored by the silhouette alone the part stays; with the tracks, it turns with them. The tracks'
  pixels are projected here with the camera's own pinhole model (`ops.projection.project`)."""
  verts, faces, weights = _strip()
  view = np.eye(4)
  view[2, 3] = -6.0
  camera = fit_camera.FitCamera(view, 40.0, SIZE, SIZE)
  rng = np.random.default_rng(0)
  on_2 = np.nonzero(weights[faces].mean(axis=1)[:, 2] > 0.99)[0]
  face = rng.choice(on_2, 200)
  bary = rng.dirichlet(np.ones(3), 200)
  points = np.einsum("nj,njc->nc", bary, verts[faces[face]])
  angle = np.radians(25.0)
  pixels = []
  for a in (0.0, angle):
    moved = (points - [1.0, 0.0, 0.0]) @ Rotation.from_rotvec([0.0, 0.0, a]).as_matrix().T + [1.0, 0.0, 0.0]
    eye = moved @ view[:3, :3].T + view[:3, 3]
    pixels.append(np.asarray(proj.project(jnp.asarray(eye), jnp.asarray(camera.intrinsics))[0]))
  tracks = SimpleNamespace(track_born=np.zeros(200, np.int64), tracks=SimpleNamespace(face=face, bary=bary),
                           track_pixels=np.stack(pixels).astype(np.float32), track_alive=np.ones((2, 200), bool))
  masks = np.repeat(stage.silhouettes(verts[None], faces, camera), 2, axis=0)
  still_rot = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
  found = {}
  for weight in (0.0, 2.0):
    settings = pose_search.SearchSettings(track_weight=weight)
    rot, _, _ = pose_search.search_turns(verts, faces, weights, camera, masks, still_rot, np.zeros((2, 3)), settings,
                                         tracks=tracks)
    found[weight] = np.degrees(Rotation.from_matrix(rot[1, 2]).as_rotvec())
  assert np.abs(found[0.0]).max() < 1e-3, found
  assert abs(found[2.0][2] - 25.0) < 4.0 and np.abs(found[2.0][:2]).max() < 4.0, found


def test_the_shading_tells_a_turn_towards_the_camera_from_one_away():
  """Part 2 of the strip turns about the camera's vertical axis by 35 degrees, towards the camera in one video and
  away from it in the other, under a light from the right (rendered by the renderer, not the search). Seen from
  far away with a narrow view the two silhouettes differ only by the perspective, and the silhouette alone gets
  one of the two signs wrong; the shading does not (the turned faces point to or from the light): with it the
  search finds both."""
  verts, faces, weights = _strip(num_y=7)
  # Bumps on parts 0 and 1, so that frame 0 shows the light on normals of every direction; part 2 stays flat.
  bumpy = verts[:, 0] < 1.0
  verts[bumpy, 2] = 0.1 * np.sin(2.0 * np.pi * verts[bumpy, 0]) + 0.6 * np.square(verts[bumpy, 1])
  view = np.eye(4)
  view[2, 3] = -90.0
  camera = fit_camera.FitCamera(view, 3.1, SIZE, SIZE)
  on_2 = weights[:, 2] > 0.5
  wrong = {0.0: 0, 1.0: 0}
  for angle in (35.0, -35.0):
    turn = Rotation.from_rotvec([0.0, np.radians(angle), 0.0]).as_matrix()
    moved = verts.copy()
    moved[on_2] = (verts[on_2] - [1.0, 0.0, 0.0]) @ turn.T + [1.0, 0.0, 0.0]
    frames, coverage = render_sequence(np.stack([verts, moved]).astype(np.float32), faces, camera.render_camera(),
                                       width=SIZE, height=SIZE, light_dir=(1.0, 0.0, 1.0))
    masks = np.asarray(coverage) > 0.5
    still_rot = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    for weight in wrong:
      rot, _, _ = pose_search.search_turns(verts, faces, weights, camera, masks, still_rot, np.zeros((2, 3)),
                                           pose_search.SearchSettings(shading_weight=weight),
                                           frames_TxHxWx3=np.asarray(frames))
      found = np.degrees(Rotation.from_matrix(rot[1, 2]).as_rotvec())
      ok = abs(found[1] - angle) < 6.0 and abs(found[0]) < 6.0 and abs(found[2]) < 6.0
      wrong[weight] += int(not ok)
  assert wrong[1.0] == 0 and wrong[0.0] >= 1, wrong


def test_the_second_start_is_the_turns_from_no_motion(monkeypatch):
  """With `FitSettings.second_start = "turned_static"` (the default), the stage searches the turns twice: from the
  tracked pose (the first start) and from no motion (identity roots: part 2 of the strip, turned by 20 then 40
  degrees in the image, is found turned), and each articulation starts where its search ends; where the choice
  keeps the second, the result's root is no motion and its transforms blend to its vertices."""
  verts, faces, weights = _strip()
  view = np.eye(4)
  view[2, 3] = -6.0
  camera = fit_camera.FitCamera(view, 40.0, SIZE, SIZE)
  on_2 = weights[:, 2] > 0.5
  posed = []
  for angle in np.radians([0.0, 20.0, 40.0]):
    moved = verts.copy()
    turn = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
    moved[on_2] = (verts[on_2] - [1.0, 0.0, 0.0]) @ turn.T + [1.0, 0.0, 0.0]
    posed.append(moved)
  frames, coverage = render_sequence(np.stack(posed).astype(np.float32), faces, camera.render_camera(), width=SIZE,
                                     height=SIZE)
  searched, started = [], []
  real_search, real_articulate = pose_search.search_turns, articulate.articulate

  def search(*args, **kwargs):
    out = real_search(*args, **kwargs)
    searched.append((np.array(args[5]), np.array(args[6]), out))
    return out

  def articulated(rest, faces_, camera_, obs, track, start_rot, start_trans, *args, **kwargs):
    started.append((np.array(start_rot), np.array(start_trans)))
    return real_articulate(rest, faces_, camera_, obs, track, start_rot, start_trans, *args, **kwargs)
  monkeypatch.setattr(pose_search, "search_turns", search)
  monkeypatch.setattr(articulate, "articulate", articulated)
  monkeypatch.setattr(stage, "choose", lambda costs, margin=0.0: "fitted_from_static")
  assert stage.FitSettings().second_start == "turned_static"
  settings = stage.FitSettings(articulation=articulate.ArticulationSettings(steps=12))
  num_t = len(posed)
  result = stage.fit_animation(verts.astype(np.float32), faces, np.asarray(frames), np.asarray(coverage) > 0.5,
                               np.broadcast_to(np.eye(3), (num_t, 4, 3, 3)), np.zeros((num_t, 4, 3)),
                               weights.astype(np.float32), camera=camera, settings=settings, keep_candidates=True)
  assert len(searched) == 2 and len(started) == 2
  np.testing.assert_array_equal(searched[1][0], np.broadcast_to(np.eye(3), (num_t, 3, 3)))
  np.testing.assert_array_equal(searched[1][1], 0.0)
  assert np.degrees(Rotation.from_matrix(searched[1][2][0][-1, 2]).magnitude()) > 20.0
  for (_, _, (rot, trans, _)), (start_rot, start_trans) in zip(searched, started):
    np.testing.assert_array_equal(start_rot, rot)
    np.testing.assert_array_equal(start_trans, trans)
  assert result.choice == "fitted_from_static"
  np.testing.assert_allclose(result.rotations[:, 0], np.broadcast_to(np.eye(3), (num_t, 3, 3)), atol=1e-6)
  np.testing.assert_allclose(result.translations[:, 0], 0.0, atol=1e-6)
  _, (world_rot, world_trans) = geometry.world_from_relative(result.rotations.astype(np.float64),
                                                             result.translations.astype(np.float64))
  np.testing.assert_allclose(result.vertices, geometry.blend_world(world_rot, world_trans, result.weights, verts),
                             atol=1e-4)
  with pytest.raises(ValueError, match="second start"):
    stage.FitSettings(second_start="turned")
