"""The fitting stage against rendered ground truth: rigid tracking, the objective's minimum, the camera search, the
articulation's image terms, and the welded exports of `python -m blarm_jax.infer`."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from blarm_jax import geometry
from blarm_jax.data import synthetic
from blarm_jax.fit import articulate, camera as fit_camera, observe, rigid, stage, weld, xla
from blarm_jax.ops import fitting
from blarm_jax.ops import projection as proj
from blarm_jax.render import camera as cam
from blarm_jax.render import render_sequence
from blarm_jax.render.face_ids import render_face_ids

SIZE = 128
TRACK_SIZE = 256  # the turning object: the fit's tracks are sub-pixel at the resolution the demo renders
FOV = 40.0


def _angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
  return float(np.degrees(Rotation.from_matrix(rot_a @ rot_b.T).magnitude()))


@pytest.fixture(scope="module")
def turning():
  """An asymmetric textured object turning about a tilted axis by 2.5 degrees a frame, seen by a known camera."""
  seq = synthetic.generate(2000003, num_frames=2).normalized()
  rest = seq.vertices[0].astype(np.float64)
  axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
  rots = Rotation.from_rotvec(np.radians(2.5) * np.arange(7)[:, None] * axis).as_matrix()
  shifts = np.arange(7)[:, None] * np.array([0.01, 0.0, 0.005])
  verts = np.einsum("tij,vj->tvi", rots, rest) + shifts[:, None]
  view = cam.orbit(25.0, 15.0, 2.4, fov_deg=FOV)
  frames, coverage = render_sequence(verts.astype(np.float32), seq.faces, view, width=TRACK_SIZE, uv=seq.uv,
                                     texture=seq.texture)
  camera = fit_camera.FitCamera(view.view_4x4, FOV, TRACK_SIZE, TRACK_SIZE)
  return seq, rest, rots, shifts, camera, np.asarray(frames), np.asarray(coverage) > 0.5


def test_a_turning_rigid_object_is_tracked_within_two_degrees(turning):
  seq, rest, rots, shifts, camera, frames, masks = turning
  obs = observe.observe(frames, masks)
  track = rigid.track_rigid(rest, seq.faces, camera, obs)
  errors = [_angle_deg(track.rotations[t], rots[t]) for t in range(len(rots))]
  assert max(errors) < 2.0, errors
  moved = np.einsum("tij,vj->tvi", track.rotations, rest) + track.translations[:, None]
  truth = np.einsum("tij,vj->tvi", rots, rest) + shifts[:, None]
  assert np.linalg.norm(moved - truth, axis=-1).mean() < 0.01


def test_the_rigid_shading_residuals_prefer_the_true_pose_and_have_their_gradients(turning):
  """Grey and smooth-shaded, so only the shading changes as the object turns; at frame 4's true pose the residuals
  are below those of frame 3's pose, and their gradients match finite differences."""
  seq, rest, rots, shifts, camera, _, _ = turning
  verts = np.einsum("tij,vj->tvi", rots, rest) + shifts[:, None]
  frames, coverage = render_sequence(verts.astype(np.float32), seq.faces, camera.render_camera(), width=TRACK_SIZE)
  points = rigid.shading_points(rest, seq.faces, camera, np.asarray(frames[0]), np.asarray(coverage[0]) > 0.5, 256)
  # The renderer's headlight, ambient 0.35 and diffuse 0.65 on grey 0.7: (0.245, 0, 0, 0.455), up to what face
  # normals in place of the render's smooth ones cost.
  np.testing.assert_allclose(points.light, [0.245, 0.0, 0.0, 0.455], atol=0.03)
  faces = np.asarray(seq.faces)
  args = (jnp.asarray(rest[faces[points.face]], jnp.float32), jnp.asarray(rigid.surface_points(
      rest, faces, points.face, points.bary), jnp.float32), jnp.asarray(frames[4], jnp.float32) / 255.0,
      jnp.asarray(camera.intrinsics, jnp.float32), jnp.asarray(points.template), jnp.asarray(points.shade0),
      jnp.asarray(points.light, jnp.float32), jnp.ones(len(points.face)))
  view = camera.view_4x4

  def residuals(t, trans=None):
    eye_rot = view[:3, :3] @ rots[t]
    eye_trans = view[:3, :3] @ shifts[t] + view[:3, 3] if trans is None else trans
    return rigid.shading_residuals(jnp.asarray(eye_rot, jnp.float32), jnp.asarray(eye_trans, jnp.float32), *args)
  at_truth, at_previous = (float(jnp.sum(jnp.square(residuals(t)))) for t in (4, 3))
  assert at_truth < 0.5 * at_previous
  with jax.enable_x64(True):  # (bilinear sampling is piecewise linear: small steps in float64)
    wide = [jnp.asarray(a, jnp.float64) for a in args]
    eye_rot = jnp.asarray(view[:3, :3] @ rots[4])
    check_grads(jax.jit(lambda tr: rigid.shading_residuals(eye_rot, tr, *wide)),
                (jnp.asarray(view[:3, :3] @ shifts[4] + view[:3, 3]),), order=1, modes=("fwd", "rev"), atol=1e-6,
                rtol=1e-6, eps=1e-8)


def test_smooth_pixels_are_those_whose_neighbours_show_faces_within_the_angle():
  """A hand-made face-id image: face 0 in the plane z = 0, face 1 turned from it by 20 degrees, face 2 by 60, and
  the background. A pixel is kept where its 3x3 neighbourhood, all in the image, holds only faces within the angle
  of its own."""
  def face_at(angle_deg, offset):
    a = np.radians(angle_deg)
    return [[offset, 0.0, 0.0], [offset + 1.0, 0.0, 0.0], [offset, np.cos(a), np.sin(a)]]
  verts = np.array(face_at(0, 0.0) + face_at(20, 2.0) + face_at(60, 4.0))
  faces = np.arange(9).reshape(3, 3)
  ids = np.full((6, 9), -1)
  ids[1:5, 1:4], ids[1:5, 4:6], ids[1:5, 6:8] = 0, 1, 2
  for angle, kept in ((10.0, {(2, 2), (3, 2)}),
                      (30.0, {(2, 2), (3, 2), (2, 3), (3, 3), (2, 4), (3, 4)})):
    got = rigid.smooth_pixels(ids, verts, faces, angle)
    assert set(zip(*np.nonzero(got))) == kept, (angle, np.argwhere(got))


def test_shading_points_away_from_creases_follow_a_faceted_mesh_s_shading():
  """A coarse icosphere rendered flat turns by 8 degrees: at the true pose, the shading model's residuals
  (`ops.fitting.shading_residuals`) at points whose neighbourhood lies on their own facet are a fraction of those
  at all points, where pixels that mix two facets' shades count (0.44 against 1.12 grey levels)."""
  import trimesh
  sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.4)
  rest, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
  turn = Rotation.from_euler("y", 8.0, degrees=True).as_matrix()
  verts = np.stack([rest, rest @ turn.T])
  view = cam.orbit(20.0, 15.0, 2.0, fov_deg=FOV)
  frames, coverage = render_sequence(verts.astype(np.float32), faces, view, width=SIZE, shading="flat")
  camera = fit_camera.FitCamera(view.view_4x4, FOV, SIZE, SIZE)
  mean_residual = {}
  for crease in (0.0, 5.0):
    points = rigid.shading_points(rest, faces, camera, np.asarray(frames[0]), np.asarray(coverage[0]) > 0.5, 400,
                                  crease_deg=crease)
    eye_rot = jnp.asarray(view.view_4x4[:3, :3] @ turn, jnp.float32)
    res = rigid.shading_residuals(eye_rot, jnp.asarray(view.view_4x4[:3, 3], jnp.float32),
                                  jnp.asarray(rest[faces[points.face]], jnp.float32),
                                  jnp.asarray(rigid.surface_points(rest, faces, points.face, points.bary), jnp.float32),
                                  jnp.asarray(frames[1], jnp.float32) / 255.0, jnp.asarray(camera.intrinsics, jnp.float32),
                                  jnp.asarray(points.template), jnp.asarray(points.shade0),
                                  jnp.asarray(points.light, jnp.float32), jnp.ones(len(points.face)))
    mean_residual[crease] = float(jnp.mean(jnp.abs(res))) * 255.0
    if crease:
      assert len(points.face) > 50
  assert mean_residual[5.0] < 0.5 and mean_residual[5.0] < 0.5 * mean_residual[0.0], mean_residual


def test_smooth_normals_give_the_render_s_light_and_its_shading_at_the_true_pose():
  """A coarse icosphere rendered smooth under a light from the upper left turns by 8 degrees. With the normals a
  renderer interpolates from the mesh's own vertices (`normal_groups`), the light estimated from frame 0 is the
  render's (ambient 0.35 and diffuse 0.65 of the grey 0.7, its direction in the camera's frame) and the shading
  model's residuals at frame 1's true pose are a fraction of those with the faces' normals (0.59 against 1.75 grey
  levels); the same mesh as a triangle soup shades flat, and there too the light is the render's."""
  import trimesh
  sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.4)
  rest, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
  turn = Rotation.from_euler("y", 8.0, degrees=True).as_matrix()
  verts = np.stack([rest, rest @ turn.T])
  view = cam.orbit(20.0, 15.0, 2.0, fov_deg=FOV)
  light_eye = np.array([-0.6, 0.5, 0.62]) / np.linalg.norm([-0.6, 0.5, 0.62])
  frames, coverage = render_sequence(verts.astype(np.float32), faces, view, width=SIZE,
                                     light_dir=view.view_4x4[:3, :3].T @ light_eye)
  camera = fit_camera.FitCamera(view.view_4x4, FOV, SIZE, SIZE)
  eye_rot = jnp.asarray(view.view_4x4[:3, :3] @ turn, jnp.float32)
  mask = np.asarray(coverage[0]) > 0.5
  residual, lights = {}, {}
  for name, groups in (("faces", None), ("smooth", weld.normal_groups(faces))):
    points = rigid.shading_points(rest, faces, camera, np.asarray(frames[0]), mask, 400, normal_groups_Fx3=groups)
    lights[name] = points.light
    if groups is None:
      normals = fitting.facing_normals(jnp.asarray(view.view_4x4, jnp.float32),
                                       jnp.asarray(verts[1][faces[points.face]], jnp.float32))
    else:
      normals = fitting.smooth_normals(jnp.asarray(view.view_4x4, jnp.float32), jnp.asarray(verts[1:], jnp.float32),
                                       jnp.asarray(faces), jnp.asarray(groups), jnp.asarray(points.face),
                                       jnp.asarray(points.bary, jnp.float32))[0]
    eye = rigid.surface_points(rest, faces, points.face, points.bary) @ np.asarray(eye_rot).T + view.view_4x4[:3, 3]
    pixels = proj.project(jnp.asarray(eye, jnp.float32), jnp.asarray(camera.intrinsics, jnp.float32))[0]
    colours = proj.bilinear(jnp.asarray(frames[1], jnp.float32) / 255.0, pixels)
    res = fitting.shading_residuals(colours, normals, jnp.asarray(points.template), jnp.asarray(points.shade0),
                                    jnp.asarray(points.light, jnp.float32))
    residual[name] = float(jnp.mean(jnp.abs(res))) * 255.0
  np.testing.assert_allclose(lights["smooth"], [0.245, *(0.455 * light_eye)], atol=0.01)
  assert residual["smooth"] < 0.5 * residual["faces"], residual
  soup_faces = np.arange(3 * len(faces)).reshape(-1, 3)
  soup = rest[faces].reshape(-1, 3)
  flat, flat_coverage = render_sequence(soup[None].astype(np.float32), soup_faces, view, width=SIZE,
                                        light_dir=view.view_4x4[:3, :3].T @ light_eye)
  welded = weld.weld(soup, soup_faces)
  for groups in (None, weld.normal_groups(soup_faces)):
    points = rigid.shading_points(welded.verts, welded.faces, camera, np.asarray(flat[0]),
                                  np.asarray(flat_coverage[0]) > 0.5, 400, normal_groups_Fx3=groups)
    np.testing.assert_allclose(points.light, [0.245, *(0.455 * light_eye)], atol=0.01)


def test_the_light_is_left_unknown_where_frame_0_s_normals_lie_on_a_plane():
  """A box seen from above a corner shows three face directions: an ambient and a directional light explain their
  grey levels alike, and the estimate is arbitrary. So its shading points say the light is unknown, and the
  articulation leaves the shading term out; a coarse icosphere's normals tell the render's light (0.245, 0, 0,
  0.455)."""
  import trimesh
  view = cam.orbit(30.0, 25.0, 2.5, fov_deg=FOV)
  camera = fit_camera.FitCamera(view.view_4x4, FOV, SIZE, SIZE)
  for mesh, known in ((trimesh.creation.box((0.6, 0.5, 0.8)).subdivide().subdivide(), False),
                      (trimesh.creation.icosphere(subdivisions=1, radius=0.4), True)):
    verts, faces = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces)
    frames, coverage = render_sequence(verts[None], faces, view, width=SIZE, shading="flat")
    frames, masks = np.asarray(frames), np.asarray(coverage) > 0.5
    points = rigid.shading_points(verts, faces, camera, frames[0], masks[0], 512)
    assert points.light_known == known
    if known:
      np.testing.assert_allclose(points.light, [0.245, 0.0, 0.0, 0.455], atol=0.01)
    obs = observe.observe(np.repeat(frames, 2, axis=0), np.repeat(masks, 2, axis=0))
    track = rigid.track_rigid(verts, faces, camera, obs)
    data, hyper = articulate.prepare(verts, faces, camera, obs, track, articulate.ArticulationSettings())
    assert ("shade_face" in data) == known and ("shading_weight" in hyper) == known


def test_an_untextured_object_turning_fast_is_tracked_by_its_silhouette():
  """Grey, smooth-shaded (as the benchmark renders): the flow follows the shading, which slides over the turning
  surface; tracks seeded on it drift (7 degrees after 6 frames here), the silhouette does not. The tracker's wider
  first round (`RigidSettings.scale_schedule`) costs precision here: 2.4 degrees at most, against 1.3 with three
  rounds of the plain scales (docs/FITTING.md)."""
  seq = synthetic.generate(2000007, num_frames=2).normalized()
  rest = seq.vertices[0].astype(np.float64)
  axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
  rots = Rotation.from_rotvec(np.radians(5.0) * np.arange(7)[:, None] * axis).as_matrix()
  view = cam.orbit(25.0, 15.0, 2.4, fov_deg=FOV)
  frames, coverage = render_sequence(np.einsum("tij,vj->tvi", rots, rest).astype(np.float32), seq.faces, view,
                                     width=TRACK_SIZE)
  camera = fit_camera.FitCamera(view.view_4x4, FOV, TRACK_SIZE, TRACK_SIZE)
  track = rigid.track_rigid(rest, seq.faces, camera, observe.observe(np.asarray(frames), np.asarray(coverage) > 0.5))
  errors = [_angle_deg(track.rotations[t], rots[t]) for t in range(len(rots))]
  assert max(errors) < 3.0, errors


def test_padding_the_mesh_and_the_tracks_leaves_the_articulation_s_objective_as_it_is(turning, monkeypatch):
  """The articulation pads its arrays to shared sizes (`fit.xla.bucket`), the padding weighted 0: away from the
  start, its objective's terms and their gradients are those without any padding (to float32 rounding)."""
  seq, rest, _, _, camera, frames, masks = turning
  welded = weld.weld(rest, seq.faces)
  num_v = len(welded.verts)
  obs = observe.observe(frames[:4], masks[:4])
  track = rigid.track_rigid(welded.verts, welded.faces, camera, obs)
  x = welded.verts[:, 0] - np.median(welded.verts[:, 0])
  logits0 = np.stack([-2.0 * x, 2.0 * x], axis=1).astype(np.float32)  # soft: every edge stretches
  start_rot = np.repeat(track.rotations[:, None], 2, axis=1).astype(np.float32)
  start_trans = np.repeat(track.translations[:, None], 2, axis=1).astype(np.float32)
  rng = np.random.default_rng(3)
  xi = rng.normal(0.0, 0.02, (4, 2, 6)).astype(np.float32)
  logits = logits0 + rng.normal(0.0, 0.5, logits0.shape).astype(np.float32)
  settings = articulate.ArticulationSettings()
  start = np.einsum("tkij,vj->tkvi", start_rot, welded.verts) + start_trans[:, :, None]
  start = np.einsum("vk,tkvi->tvi", jax.nn.softmax(logits0, axis=-1), start)

  def objective():
    data, hyper = articulate.prepare(welded.verts.astype(np.float32), welded.faces, camera, obs, track, settings)
    data = articulate.with_contours(data, start, settings, camera)
    size = data["vert_w"].shape[0]
    pad = lambda a: jnp.asarray(np.concatenate([a, rng.normal(0.0, 1.0, (size - num_v,) + a.shape[1:])]),
                                jnp.float32)
    verts, logits0_p = pad(welded.verts), pad(logits0)
    start_verts = articulate.blend(start_rot, start_trans, jax.nn.softmax(logits0_p, axis=-1), verts)

    def total(params):
      terms = articulate.objective_terms(params, start_verts, logits0_p, start_rot, start_trans, verts, data, hyper)
      return sum(terms.values()), terms
    (_, terms), grads = jax.jit(jax.value_and_grad(total, has_aux=True))({"xi": jnp.asarray(xi),
                                                                          "logits": pad(logits)})
    return data, {k: float(v) for k, v in terms.items()}, np.asarray(grads["xi"]), np.asarray(grads["logits"])

  padded_data, padded, padded_xi, padded_logits = objective()
  monkeypatch.setattr(xla, "bucket", lambda n, at_least=8, per_octave=4: n)
  plain_data, plain, plain_xi, plain_logits = objective()
  # (The shading term's points are padded only where fewer than `num_shading` are found; here they all are.)
  assert all(padded_data[k].shape[0] > plain_data[k].shape[0] for k in ("vert_w", "faces", "edges", "track_face"))
  assert plain_logits.shape[0] == num_v
  for term, value in plain.items():
    assert value > 0.0 and padded[term] == pytest.approx(value, rel=1e-4), term
  np.testing.assert_allclose(padded_xi, plain_xi, rtol=1e-3, atol=1e-4 * np.abs(plain_xi).max())
  np.testing.assert_allclose(padded_logits[:num_v], plain_logits, rtol=1e-3, atol=1e-4 * np.abs(plain_logits).max())
  np.testing.assert_array_equal(padded_logits[num_v:], 0.0)


def test_the_objective_prefers_the_truth(turning):
  """From the exact pose, a static clip's next frame stays within 0.5 degrees and 0.5% of the box."""
  seq, rest, rots, _, camera, frames, masks = turning
  still = np.stack([frames[3], frames[3]])
  obs = observe.observe(still, np.stack([masks[3], masks[3]]))
  initial = (rots[3], np.array([0.03, 0.0, 0.015]))
  track = rigid.track_rigid(rest, seq.faces, camera, obs, initial=initial)
  assert _angle_deg(track.rotations[1], rots[3]) < 0.5
  assert np.linalg.norm(track.translations[1] - initial[1]) < 0.005


def test_a_pose_lost_in_depth_is_placed_and_turned_back(turning):
  """The tracker's third start (`rigid.placed`, `rigid.turned`): from frame 3's pose moved away along the line of
  sight by 0.3 of the box, 0.05 sideways, and turned by 6 degrees about the camera's vertical axis, the silhouette's
  area and centroid bring the position back and the IoU's hill-climbing the rotation."""
  seq, rest, rots, shifts, camera, _, masks = turning
  view_rot = camera.view_4x4[:3, :3]
  off = view_rot.T @ np.array([0.05, 0.0, -0.3])
  centre = rest.mean(axis=0) @ rots[3].T + shifts[3]
  turn = view_rot.T @ Rotation.from_rotvec([0.0, np.radians(6.0), 0.0]).as_matrix() @ view_rot
  _, trans = rigid.placed(rots[3], shifts[3] + off, rest, seq.faces, camera, masks[3])
  assert np.linalg.norm(trans - shifts[3]) < 0.01, trans - shifts[3]
  start = rigid.placed(turn @ rots[3], turn @ (shifts[3] + off - centre) + centre, rest, seq.faces, camera,
                       masks[3])
  rot, trans = rigid.turned(*start, rest, seq.faces, camera, masks[3], (4.0, 2.0, 1.0))
  assert _angle_deg(start[0], rots[3]) > 5.0
  assert _angle_deg(rot, rots[3]) < 2.0
  assert np.linalg.norm(trans - shifts[3]) < 0.02, trans - shifts[3]


def test_the_camera_search_recovers_a_rendered_camera(turning):
  seq, rest, _, _, camera, _, masks = turning
  sdf = observe.signed_distance(masks[0])
  estimate, iou = fit_camera.estimate_camera(rest, seq.faces, masks[0], azimuth_band=(-45.0, 90.0),
                                             elevation_band=(0.0, 30.0))
  refined = rigid.refine_camera(rest, seq.faces, estimate, masks[0], sdf)
  assert _angle_deg(refined.view_4x4[:3, :3], camera.view_4x4[:3, :3]) < 5.0
  assert fit_camera.silhouette_iou(rest, seq.faces, refined, masks[0]) > 0.9


def _coloured_cube():
  """A cube of side 0.6, each face its own colour (its 4 corners split from the other faces')."""
  verts, faces, colours = [], [], []
  palette = [(220, 40, 40), (40, 180, 60), (40, 70, 220), (230, 210, 40), (240, 240, 240), (200, 40, 200)]
  for k, (axis, sign) in enumerate((a, s) for a in range(3) for s in (1.0, -1.0)):
    u, v = [(axis + 1) % 3, (axis + 2) % 3][::int(sign)]  # so that u x v points out of the face
    for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
      corner = np.zeros(3)
      corner[axis], corner[u], corner[v] = sign * 0.3, a * 0.3, b * 0.3
      verts.append(corner)
      colours.append(palette[k])
    faces += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
  return np.asarray(verts), np.asarray(faces, np.int32), np.asarray(colours, np.uint8)


def test_the_camera_search_tells_a_symmetric_silhouette_s_views_apart_by_the_mesh_s_colours():
  """A cube seen from azimuth 123 draws the silhouette it draws from 33, 213 and 303 (its four sides), so the
  IoU ties; its faces' colours, drawn by the renderer's light, tell the true view (within 5 degrees, closed form
  of the rendered camera). Without the colours, the first of the tied starts wins: a side off."""
  verts, faces, colours = _coloured_cube()
  view = cam.orbit(123.0, 18.0, 2.5, fov_deg=FOV)
  frames, coverage = render_sequence(verts[None].astype(np.float32), faces, view, width=96, vertex_colors=colours)
  frame, mask = np.asarray(frames[0]), np.asarray(coverage[0]) > 0.5
  appearance = fit_camera.Appearance.of(verts, faces, vertex_colors=colours)
  with_colours, iou = fit_camera.estimate_camera(verts, faces, mask, appearance=appearance, frame_HxWx3=frame)
  assert _angle_deg(with_colours.view_4x4[:3, :3], view.view_4x4[:3, :3]) < 5.0 and iou > 0.9
  assert fit_camera.colour_difference(appearance, with_colours, frame, mask) < 0.1
  alone, iou_alone = fit_camera.estimate_camera(verts, faces, mask)
  assert iou_alone > 0.9 and _angle_deg(alone.view_4x4[:3, :3], view.view_4x4[:3, :3]) > 60.0
  assert fit_camera.colour_difference(appearance, alone, frame, mask) > 0.3
  # The surface's colours, from the vertex colours and from a texture at uvs (the faces' colours as texels of a
  # 6 x 1 image, each face's uvs at its texel's centre): each face's own colour, at any barycentrics.
  texture = colours[::4][None]
  uv = np.stack([np.repeat((np.arange(6) + 0.5) / 6.0, 4), np.full(24, 0.5)], axis=-1)
  textured = fit_camera.Appearance.of(verts, faces, uv=uv, texture=texture)
  face_ids = np.arange(len(faces))
  bary = np.random.default_rng(0).dirichlet(np.ones(3), len(faces))
  own = colours[faces[:, 0]] / 255.0
  for surface in (appearance, textured):
    np.testing.assert_allclose(surface.colours(face_ids, bary), own, atol=1e-12)
  assert fit_camera.Appearance.of(verts, faces) is None and fit_camera.Appearance.of(verts, faces, texture=texture) \
      is None


def test_a_portrait_frame_is_searched_with_the_field_of_view_across_its_width(turning):
  """A camera of 40 degrees across the shorter side held upright: a square render of the turning object at the
  vertical field of view that gives, cropped to its middle two thirds of columns. The search assumes that field of
  view (closed form) and recovers the camera's turn."""
  seq, rest, _, _, _, _, _ = turning
  fov_y = float(np.degrees(2.0 * np.arctan(np.tan(np.radians(FOV / 2.0)) * 1.5)))
  view = cam.orbit(25.0, 15.0, 2.0, fov_deg=fov_y)
  _, coverage = render_sequence(rest[None].astype(np.float32), seq.faces, view, width=96)
  mask = np.asarray(coverage[0])[:, 16:80] > 0.5
  assert mask.shape == (96, 64) and mask.any() and not (mask[:, 0].any() or mask[:, -1].any())
  assert fit_camera.default_fov_y_deg(96, 64) == pytest.approx(fov_y)
  assert fit_camera.default_fov_y_deg(64, 96) == FOV
  estimate, iou = fit_camera.estimate_camera(rest, seq.faces, mask, azimuth_band=(-45.0, 90.0),
                                             elevation_band=(0.0, 30.0))
  assert estimate.fov_y_deg == pytest.approx(fov_y) and (estimate.width, estimate.height) == (64, 96)
  assert _angle_deg(estimate.view_4x4[:3, :3], view.view_4x4[:3, :3]) < 5.0 and iou > 0.85


def test_the_fit_estimates_its_camera_with_the_field_of_view_given(turning, monkeypatch):
  """`fit_animation(..., fov_deg=)` (`--fov`): the camera search gets the vertical field of view of that many
  degrees across the shorter side of the frames (closed form), 40 when none is given."""
  seq, rest, _, _, _, frames, masks = turning
  seen = []

  class Reached(Exception):
    pass

  def search(*args, fov_y_deg=None, **kwargs):
    seen.append(fov_y_deg)
    raise Reached

  monkeypatch.setattr(stage, "estimate_camera", search)
  tall, tall_masks = frames[:2, :, 64:192], masks[:2, :, 64:192]  # 256 rows, 128 columns
  identity = np.broadcast_to(np.eye(3), (2, 3, 3, 3))
  for fov in (None, 60.0):
    with pytest.raises(Reached):
      stage.fit_animation(rest, seq.faces, tall, tall_masks, identity, np.zeros((2, 3, 3)),
                          np.full((len(rest), 2), 0.5, np.float32), fov_deg=fov)
  half = np.radians(np.array([FOV, 60.0]) / 2)
  np.testing.assert_allclose(seen, np.degrees(2 * np.arctan(np.tan(half) * 2.0)))


def test_camera_file_round_trip_and_coordinates(tmp_path):
  view = cam.orbit(30.0, 10.0, 3.0, fov_deg=35.0).view_4x4
  path = tmp_path / "camera.json"
  path.write_text(json.dumps({"fy": 256 / (2 * np.tan(np.radians(35.0) / 2)), "width": 320, "height": 256,
                              "world_to_camera": view.tolist()}))
  camera = fit_camera.read_camera(str(path))
  assert camera.fov_y_deg == pytest.approx(35.0)
  # A camera given in mesh coordinates sees the unit-box copy of a point where it sees the point itself.
  center, scale = np.array([1.0, -2.0, 0.5]), 0.25
  boxed = camera.to_unit_box(center, scale)
  point = np.array([1.5, -1.0, 0.0])
  eye = camera.view_4x4[:3, :3] @ point + camera.view_4x4[:3, 3]
  eye_box = boxed.view_4x4[:3, :3] @ ((point - center) * scale) + boxed.view_4x4[:3, 3]
  np.testing.assert_allclose(eye_box[:2] / eye_box[2], eye[:2] / eye[2], atol=1e-12)
  np.testing.assert_allclose(boxed.to_mesh_coordinates(center, scale).view_4x4, camera.view_4x4, atol=1e-12)


def test_the_articulation_terms_prefer_the_true_motion():
  seq = synthetic.generate(2000000, num_frames=5).normalized()
  view = cam.orbit(10.0, 20.0, 2.6, fov_deg=FOV)
  frames, coverage = render_sequence(seq.vertices, seq.faces, view, width=SIZE, uv=seq.uv, texture=seq.texture)
  camera = fit_camera.FitCamera(view.view_4x4, FOV, SIZE, SIZE)
  welded = weld.weld(seq.vertices[0], seq.faces)
  first = np.unique(welded.inverse, return_index=True)[1]
  truth = seq.vertices[:, first]
  obs = observe.observe(np.asarray(frames), np.asarray(coverage) > 0.5)
  track = rigid.track_rigid(welded.verts, welded.faces, camera, obs)
  data, hyper = articulate.prepare(welded.verts, welded.faces, camera, obs, track, articulate.ArticulationSettings())
  terms = jax.jit(articulate.data_terms)

  def of(verts):
    with_contours = articulate.with_contours(data, verts, articulate.ArticulationSettings(), camera)
    return {k: float(v) for k, v in terms(jnp.asarray(verts, jnp.float32), with_contours, hyper).items()}

  def total(verts):
    return sum(of(verts).values())
  rng = np.random.default_rng(0)
  static = np.broadcast_to(truth[:1], truth.shape)
  perturbed = truth + rng.normal(0.0, 0.01, truth.shape) * (np.arange(len(truth)) > 0)[:, None, None]
  assert total(truth) < 0.5 * total(static)
  assert total(truth) < total(perturbed)
  # The true silhouette covers the observed outline: its coverage term is almost nothing.
  assert of(truth)["coverage"] < 0.04 * total(truth)
  # Each outline point's nearest candidates (`num_near`) hold its nearest contour: the coverage over every
  # candidate at once (`num_near` 0) is the same where they were picked, near the truth and far from it.
  for verts in (perturbed, static):
    every = articulate.with_contours(data, verts, articulate.ArticulationSettings(num_near=0), camera)
    assert "outline_near" not in every
    np.testing.assert_allclose(of(verts)["coverage"],
                               float(terms(jnp.asarray(verts, jnp.float32), every, hyper)["coverage"]), rtol=1e-5)

  # The shading term tells the truth from its mirror in depth about the tracked pose (each vertex moved along its
  # line of sight to the other side of the pose: the same pixels, so the silhouette and the tracks cannot).
  shaded = articulate.ArticulationSettings(shading_weight=1.0)
  data, hyper = articulate.prepare(welded.verts, welded.faces, camera, obs, track, shaded)
  pose = np.einsum("tij,vj->tvi", track.rotations, truth[0]) + track.translations[:, None]
  eye_truth = truth @ camera.view_4x4[:3, :3].T + camera.view_4x4[:3, 3]
  eye_pose = pose @ camera.view_4x4[:3, :3].T + camera.view_4x4[:3, 3]
  mirrored = (eye_truth * ((2.0 * eye_pose[..., 2] - eye_truth[..., 2]) / eye_truth[..., 2])[..., None]
              - camera.view_4x4[:3, 3]) @ camera.view_4x4[:3, :3]

  def shading(verts):
    return float(terms(jnp.asarray(verts, jnp.float32), articulate.with_contours(data, verts, shaded, camera),
                       hyper)["shading"])
  assert shading(truth) < 0.7 * shading(mirrored)
  assert shading(truth) < shading(perturbed)

  # The image-edge term: the true contours lie on the frames' edges, the static mesh's and the perturbed ones' do
  # not.
  edged = articulate.ArticulationSettings(image_edge_weight=1.0)
  data, hyper = articulate.prepare(welded.verts, welded.faces, camera, obs, track, edged)

  def image_edge(verts):
    return float(terms(jnp.asarray(verts, jnp.float32), articulate.with_contours(data, verts, edged, camera),
                       hyper)["image_edge"])
  assert image_edge(truth) < 0.2 * image_edge(static)
  assert image_edge(truth) < 0.5 * image_edge(perturbed)


def test_a_contour_behind_a_nearer_surface_is_not_seen():
  """`articulate.contour_visibility`: two squares facing the camera, the far one reaching out to the right from
  behind the near one; the near square's borders are seen, the far one's are where they stick out only (worked out
  by hand from the layout)."""
  near = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
  far = np.array([[-0.3, -0.3, -1.0], [1.0, -0.3, -1.0], [1.0, 0.3, -1.0], [-0.3, 0.3, -1.0]])
  verts = np.concatenate([near, far])
  faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
  view = np.eye(4)
  view[2, 3] = -4.0
  camera = fit_camera.FitCamera(view, 40.0, 96, 96)
  rendered = render_face_ids(verts[None].astype(np.float32), faces, camera.render_camera(), 96, 96)
  edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0],  # the near square: all seen
                    [4, 5],  # the far one's bottom, from x = -0.3 to 1.0: its midpoint (0.35) behind the near one
                    [5, 6],  # its right side at x = 1.0: out in the open
                    [7, 4]])  # its left side at x = -0.3: behind the near one
  seen = articulate.contour_visibility(verts[None], faces, edges[None], camera, rendered, 0.03)
  np.testing.assert_array_equal(seen[0], [1, 1, 1, 1, 0, 1, 0])


def test_a_window_s_frames_not_yet_reached_leave_its_objective_as_the_reached_frames_alone(turning):
  """The sequential articulation fits windows of one shape: frames not yet reached weigh 0 (`frame_w`) and stay at
  their start (`free_w` 0). Its objective's terms and gradients are those of the reached frames alone; the depth
  term and its gradient are their closed forms."""
  seq, rest, _, _, camera, frames, masks = turning
  welded = weld.weld(rest, seq.faces)
  obs = observe.observe(frames[:4], masks[:4])
  track = rigid.track_rigid(welded.verts, welded.faces, camera, obs)
  x = welded.verts[:, 0] - np.median(welded.verts[:, 0])
  logits0 = np.stack([-2.0 * x, 2.0 * x], axis=1)
  start_rot = jnp.asarray(np.repeat(track.rotations[:, None], 2, axis=1), jnp.float32)
  # The two components apart: every frame's start stretches the edges between them.
  start_trans = jnp.asarray(np.repeat(track.translations[:, None], 2, axis=1) + [[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]],
                            jnp.float32)
  rng = np.random.default_rng(4)
  xi = jnp.asarray(rng.normal(0.0, 0.02, (4, 2, 6)), jnp.float32)
  settings = articulate.ArticulationSettings()
  data, hyper = articulate.prepare(welded.verts.astype(np.float32), welded.faces, camera, obs, track, settings)
  verts = jnp.asarray(xla.pad_rows(welded.verts, data["vert_w"].shape[0]), jnp.float32)
  logits0 = jnp.asarray(xla.pad_rows(logits0, data["vert_w"].shape[0]), jnp.float32)
  start = np.asarray(articulate.blend(start_rot, start_trans, jax.nn.softmax(logits0, axis=-1), verts))
  data = articulate.with_contours(data, start[:, :len(welded.verts)], settings, camera)
  hyper = {**hyper, "depth_weight": jnp.float32(1e4)}
  target = jnp.asarray(rng.normal(-2.4, 0.05, 4), jnp.float32)
  logits = logits0 + jnp.asarray(rng.normal(0.0, 0.5, logits0.shape), jnp.float32)

  def objective(data, count):
    def total(params):
      terms = articulate.objective_terms(params, jnp.asarray(start[:count]), logits0, start_rot[:count],
                                         start_trans[:count], verts, data, hyper)
      return sum(terms.values()), terms
    (_, terms), grads = jax.jit(jax.value_and_grad(total, has_aux=True))({"xi": xi[:count], "logits": logits})
    return {k: float(v) for k, v in terms.items()}, np.asarray(grads["xi"]), np.asarray(grads["logits"])

  time_keys = articulate.TIME_KEYS + ("contour_edges", "contour_valid", "outline_near")
  reached = {**{k: v[:3] for k, v in data.items() if k in time_keys}, "target_depth": target[:3]}
  plain, plain_xi, plain_logits = objective({**data, **reached}, 3)
  window = {**data, "target_depth": target, "frame_w": jnp.asarray([1.0, 1.0, 1.0, 0.0]),
            "free_w": jnp.asarray([0.0, 1.0, 1.0, 0.0])}
  padded, padded_xi, padded_logits = objective(window, 4)
  for term, value in plain.items():
    assert value > 0.0 and padded[term] == pytest.approx(value, rel=1e-5), term
  np.testing.assert_allclose(padded_xi[:3], plain_xi, rtol=1e-4, atol=1e-5 * np.abs(plain_xi).max())
  np.testing.assert_array_equal(padded_xi[3], 0.0)
  np.testing.assert_allclose(padded_logits, plain_logits, rtol=1e-4, atol=1e-5 * np.abs(plain_logits).max())

  # Translations d_tk alone: frame t's mean depth is m_t + sum_k a_k (n . d_tk), a_k the mean weight of component k
  # and n the camera's depth axis, so the term is W sum_t (m_t + ... - target_t)^2 over the free frames.
  shifts = rng.normal(0.0, 0.05, (4, 2, 3))
  moved = jnp.asarray(np.concatenate([np.zeros((4, 2, 3)), shifts], axis=-1), jnp.float32)
  axis, offset = camera.view_4x4[2, :3], camera.view_4x4[2, 3]
  num_v = len(welded.verts)
  mean_w = np.asarray(jax.nn.softmax(logits0[:num_v], axis=-1), np.float64).mean(axis=0)
  residual = (start[:, :num_v] @ axis + offset).mean(axis=1) + shifts @ axis @ mean_w - np.asarray(target)
  free = np.array([0.0, 1.0, 1.0, 0.0])

  def depth(xi):
    return articulate.objective_terms({"xi": xi, "logits": logits0}, jnp.asarray(start), logits0, start_rot,
                                      start_trans, verts, window, hyper)["depth"]
  value, grad = jax.jit(jax.value_and_grad(depth))(moved)
  assert float(value) == pytest.approx(1e4 * np.sum(free * residual ** 2), rel=1e-4)
  expected = 2e4 * (free * residual)[:, None, None] * mean_w[None, :, None] * axis[None, None, :]
  np.testing.assert_allclose(np.asarray(grad)[..., 3:], expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max())


def test_carried_transforms_repeat_the_last_step():
  """`carried` applies each component's last step again: on a steady screw motion it gives the next frame."""
  rng = np.random.default_rng(5)
  axis = rng.normal(size=(3, 3))
  step = Rotation.from_rotvec(0.2 * axis / np.linalg.norm(axis, axis=1, keepdims=True))
  step_rot, step_trans = step.as_matrix(), rng.normal(0.0, 0.1, (3, 3))
  rot, trans = [Rotation.random(3, random_state=6).as_matrix()], [rng.normal(size=(3, 3))]
  for _ in range(2):  # x_(t+1) = S x_t + s, per component
    rot.append(np.einsum("kij,kjl->kil", step_rot, rot[-1]))
    trans.append(np.einsum("kij,kj->ki", step_rot, trans[-1]) + step_trans)
  next_rot, next_trans = articulate.carried(rot[0], trans[0], rot[1], trans[1])
  np.testing.assert_allclose(next_rot, rot[2], atol=1e-12)
  np.testing.assert_allclose(next_trans, trans[2], atol=1e-12)


def test_the_choice_keeps_the_turned_start_only_where_it_earns_its_turns():
  """`stage.choose`: the lowest image terms, except that the articulation from the turns must beat the one from no
  motion by more than the margin (costs and expected choices worked out by hand)."""
  costs = {"static": 50.0, "model": 40.0, "rigid": 30.0, "fitted": 10.0, "fitted_from_static": 11.0}
  assert stage.choose(costs, 0.0) == "fitted"
  assert stage.choose(costs, 0.05) == "fitted"  # 11 > 1.05 * 10
  assert stage.choose(costs, 0.1) == "fitted_from_static"  # 11 <= 1.1 * 10: a tie within the margin
  assert stage.choose(costs, 0.2) == "fitted_from_static"
  assert stage.choose({**costs, "rigid": 9.0}, 0.2) == "rigid"  # the margin is only between the two starts
  assert stage.choose({**costs, "fitted_from_static": 8.0}, 0.0) == "fitted_from_static"
  assert stage.choose({k: v for k, v in costs.items() if k != "fitted_from_static"}, 0.2) == "fitted"


def test_a_restart_kept_by_the_choice_is_what_the_result_blends(turning, monkeypatch):
  """With `FitSettings.restarts`, a restart is a candidate of its own (another seed: another result), and where
  the choice keeps it, the returned transforms (root = the tracked pose) and weights blend to the returned
  vertices by the closed-form skinning sum, as every export reads them."""
  seq, rest, _, _, camera, frames, masks = turning
  num_t, num_j = len(frames), 4
  monkeypatch.setattr(stage, "choose", lambda costs, margin=0.0: "fitted_restart1")
  weights = np.full((len(rest), num_j - 1), 1.0 / (num_j - 1), np.float32)
  settings = stage.FitSettings(articulation=articulate.ArticulationSettings(steps=12), search=None, restarts=1)
  result = stage.fit_animation(rest.astype(np.float32), seq.faces, frames, masks,
                               np.broadcast_to(np.eye(3), (num_t, num_j, 3, 3)), np.zeros((num_t, num_j, 3)),
                               weights, camera=camera, settings=settings, keep_candidates=True)
  assert result.choice == "fitted_restart1"
  assert np.abs(result.candidate_vertices("fitted_restart1") - result.candidate_vertices("fitted")).max() > 1e-5
  _, (world_rot, world_trans) = geometry.world_from_relative(result.rotations.astype(np.float64),
                                                             result.translations.astype(np.float64))
  blended = geometry.blend_world(world_rot, world_trans, result.weights, rest)
  np.testing.assert_allclose(result.vertices, blended, atol=1e-4)
  np.testing.assert_allclose(result.vertices, result.candidate_vertices("fitted_restart1"), atol=1e-5)
  # The root is the tracked pose (the object has turned 15 degrees by the last frame), not no motion.
  assert _angle_deg(result.rotations[-1, 0], np.eye(3)) > 10.0


def _fit_turning(turning, rest, faces, settings):
  seq, _, _, _, camera, frames, masks = turning
  num_t, num_j = len(frames), 4
  weights = np.full((len(rest), num_j - 1), 1.0 / (num_j - 1), np.float32)
  return stage.fit_animation(rest.astype(np.float32), faces, frames, masks,
                             np.broadcast_to(np.eye(3), (num_t, num_j, 3, 3)), np.zeros((num_t, num_j, 3)),
                             weights, camera=camera, settings=settings)


def test_a_face_of_no_area_leaves_the_fit_finite(turning):
  """A collapsed face (two of its corners at one position: welded into one vertex) has a zero-length edge and no
  normal, whose gradients are NaN: the stage leaves it out, and both articulations stay finite."""
  seq, rest = turning[0], turning[1]
  a, b = seq.faces[0][:2]
  rest = np.concatenate([rest, rest[a:a + 1]])  # a copy of vertex a, and a face on it
  faces = np.concatenate([seq.faces, [[a, b, len(rest) - 1]]])
  settings = stage.FitSettings(articulation=articulate.ArticulationSettings(steps=12), search=None)
  result = _fit_turning(turning, rest, faces, settings)
  assert all(np.isfinite(result.costs[name]["total"]) for name in ("fitted", "fitted_from_static"))
  assert np.all(np.isfinite(result.vertices)) and np.all(np.isfinite(result.weights))


def test_a_finely_cut_mesh_is_fitted_through_its_proxy_and_answers_for_every_vertex(turning):
  """Through a proxy of a third of the mesh's vertices: the whole object's turn is still tracked, and the result's
  transforms and weights (every input vertex's own, a convex blend) blend to its vertices by the closed-form
  skinning sum, as every export reads them."""
  seq, rest, rots = turning[0], turning[1], turning[2]
  settings = stage.FitSettings(articulation=articulate.ArticulationSettings(steps=12), search=None,
                               max_vertices=len(rest) // 3)
  result = _fit_turning(turning, rest, seq.faces, settings)
  assert 0 < result.report()["proxy_vertices"] <= len(rest) // 3
  assert result.weights.shape == (len(rest), 3)
  np.testing.assert_allclose(result.weights.sum(axis=1), 1.0, atol=1e-5)
  _, (world_rot, world_trans) = geometry.world_from_relative(result.rotations.astype(np.float64),
                                                             result.translations.astype(np.float64))
  np.testing.assert_allclose(result.vertices, geometry.blend_world(world_rot, world_trans, result.weights, rest),
                             atol=1e-4)
  if result.choice in ("rigid", "fitted"):  # the root is the tracked pose
    assert _angle_deg(result.rotations[-1, 0], rots[-1]) < 2.0
  truth = np.einsum("tij,vj->tvi", rots, rest) + turning[3][:, None]
  assert np.linalg.norm(result.vertices - truth, axis=-1).mean() < 0.02
