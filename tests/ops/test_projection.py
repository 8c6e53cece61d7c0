"""Projection, sampling and the fitting terms: against render.camera, OpenCV's remap and finite differences."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation
from jax.test_util import check_grads

from blarm_jax.ops import fitting
from blarm_jax.ops import projection as proj
from blarm_jax.render import camera as cam


def test_project_matches_render_camera():
  camera = cam.orbit(30.0, 20.0, 3.0, fov_deg=45.0)
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.5, 0.5, (50, 3))
  want, want_depth = camera.project(points, 320, 240)
  f = 240 / (2 * np.tan(np.radians(45.0) / 2))
  eye = points @ camera.view_4x4[:3, :3].T + camera.view_4x4[:3, 3]
  got, depth = proj.project(jnp.asarray(eye), jnp.asarray([f, f, 160.0, 120.0]))
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth), want_depth, rtol=1e-5)


def test_bilinear_matches_opencv_remap():
  rng = np.random.default_rng(1)
  image = rng.uniform(0, 1, (20, 30, 3)).astype(np.float32)
  pixels = rng.uniform(1.0, 19.0, (100, 2)).astype(np.float32) * np.array([1.4, 1.0], np.float32)
  got = np.asarray(proj.bilinear(jnp.asarray(image), jnp.asarray(pixels)))
  # OpenCV's remap samples at pixel-centre coordinates (x - 0.5, y - 0.5).
  want = cv2.remap(image, pixels[:, 0:1] - 0.5, pixels[:, 1:2] - 0.5, cv2.INTER_LINEAR)[:, 0]
  np.testing.assert_allclose(got, want, atol=1e-4)


def test_bilinear_reads_a_uint8_image_as_the_image_converted_first():
  rng = np.random.default_rng(2)
  image = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
  pixels = jnp.asarray(rng.uniform(0.0, 31.0, (200, 2)).astype(np.float32))
  # numpy's k / 255 (correctly rounded) and XLA's can differ in the last bit (on these CPUs, half of them do).
  for unit, converted in ((proj.UNIT_NUMPY, image.astype(np.float32) / np.float32(255.0)),
                          (proj.unit_jax(), jnp.asarray(image, jnp.float32) / 255.0)):
    want = np.asarray(proj.bilinear(jnp.asarray(converted), pixels))
    np.testing.assert_array_equal(np.asarray(proj.bilinear(jnp.asarray(image), pixels, unit)), want)


def test_pose_from_vector_is_a_rotation_about_the_axis():
  xi = jnp.asarray([0.0, 0.0, np.pi / 2, 1.0, 2.0, 3.0])
  rot, trans = proj.pose_from_vector(xi)
  np.testing.assert_allclose(np.asarray(rot) @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-6)
  np.testing.assert_allclose(np.asarray(trans), [1, 2, 3])


def test_robust_penalties_closed_forms():
  r2 = jnp.asarray([0.0, 1.0, 4.0, 1e6])
  np.testing.assert_allclose(np.asarray(proj.geman_mcclure(r2, 2.0)), [0.0, 0.8, 2.0, 4.0 * 1e6 / (1e6 + 4)],
                             rtol=1e-6)
  np.testing.assert_allclose(np.asarray(proj.huber(jnp.asarray([0.5, 3.0]), 1.0)), [0.125, 2.5])


def test_gradients_of_every_term_match_finite_differences():
  with jax.enable_x64(True):
    rng = np.random.default_rng(2)
    image = jnp.asarray(cv2.GaussianBlur(rng.uniform(0, 1, (24, 24, 3)), (5, 5), 2.0))
    sdf = jnp.asarray(cv2.GaussianBlur(rng.uniform(-3, 3, (24, 24)), (5, 5), 2.0))
    view = jnp.asarray(cam.orbit(10.0, 10.0, 3.0).view_4x4)
    intr = jnp.asarray([30.0, 30.0, 12.0, 12.0])
    points = jnp.asarray(rng.uniform(-0.3, 0.3, (6, 3)))
    targets = jnp.asarray(rng.uniform(5, 19, (6, 2)))
    template = jnp.asarray(rng.uniform(0, 1, (6, 3)))
    w = jnp.asarray(rng.uniform(0.5, 1.0, 6))
    outline = jnp.asarray(rng.uniform(5, 19, (5, 2)))

    def pix(xi):
      rot, trans = proj.pose_from_vector(xi)
      # Pixels off the lattice of the bilinear kinks: a finite difference must not straddle one.
      return fitting.pixels_of(view, intr, proj.apply_rigid(rot, trans, points)) + 0.123

    xi = jnp.asarray([0.05, -0.02, 0.03, 0.01, 0.02, -0.01])
    for term in (lambda x: fitting.track_residuals(pix(x), targets, w),
                 lambda x: fitting.contour_residuals(pix(x), sdf, w),
                 lambda x: fitting.colour_residuals(pix(x), image, template, w),
                 lambda x: fitting.coverage_residuals(pix(x), w, outline, jnp.ones(5)),
                 lambda x: fitting.nearest_segment_distance(outline, pix(x)[:3], pix(x)[3:], w[:3] > 0),
                 lambda x: proj.geman_mcclure(jnp.square(fitting.track_residuals(pix(x), targets, w)), 2.0),
                 lambda x: fitting.distance_map_cost(jnp.abs(sdf), pix(x), w, 2.0)):
      check_grads(term, (xi,), order=1, modes=("fwd", "rev"), atol=1e-4, rtol=1e-4, eps=1e-6)


def test_robust_weights_are_the_irls_weights_of_geman_mcclure():
  # IRLS: the weight w(r) with d rho / d r = w(r) r for rho = GM(r^2); rho'(r) = 2 r s^4 / (r^2 + s^2)^2.
  r = jnp.asarray([0.3, 1.0, 5.0])
  s = 2.0
  drho = jax.vmap(jax.grad(lambda x: proj.geman_mcclure(x * x, s)))(r)
  np.testing.assert_allclose(np.asarray(fitting.robust_weights(r, s)) * 2 * np.asarray(r), np.asarray(drho),
                             rtol=1e-5)


def test_first_argmin_and_unrolled_rigid_transforms_match_numpy():
  rng = np.random.default_rng(5)
  values = rng.integers(0, 6, (3, 4, 37)).astype(np.float32)  # many ties; 37 is not a multiple of the group
  values[0, 0] = np.inf
  values[1, 2, 5:] = np.inf
  for group in (1, 4, 8, 64):
    np.testing.assert_array_equal(np.asarray(fitting.first_argmin(jnp.asarray(values), group)),
                                  np.argmin(values, axis=-1))
  rot = Rotation.random(2, random_state=1).as_matrix()
  trans, points = rng.normal(size=(2, 3)), rng.normal(size=(2, 5, 3))
  expected = np.einsum("bij,bnj->bni", rot, points) + trans[:, None]
  args = [jnp.asarray(x, jnp.float32) for x in (rot, trans, points)]
  for unrolled in (False, True):
    np.testing.assert_allclose(np.asarray(proj.apply_rigid(*args, unrolled=unrolled)), expected, atol=1e-5)
    # Transforms batched over points shared by all of them (the pose search's candidates).
    shared = np.einsum("bij,nj->bni", rot, points[0]) + trans[:, None]
    np.testing.assert_allclose(np.asarray(proj.apply_rigid(args[0], args[1], args[2][0], unrolled=unrolled)),
                               shared, atol=1e-5)


def test_nearest_distance_is_the_minimum_over_all_pairs_with_its_gradient():
  rng = np.random.default_rng(3)
  queries = jnp.asarray(rng.uniform(0, 50, (40, 2)), jnp.float32)
  points = jnp.asarray(rng.uniform(0, 50, (70, 2)), jnp.float32)
  valid = jnp.asarray(rng.uniform(size=70) > 0.3)

  def brute(q, p):  # every pair, invalid points pushed far away
    d2 = np.sum((np.asarray(q, np.float64)[:, None] - np.asarray(p, np.float64)[None]) ** 2, axis=-1)
    return np.sqrt(np.where(np.asarray(valid)[None], d2, np.inf).min(axis=1) + 1e-6)

  np.testing.assert_allclose(np.asarray(fitting.nearest_distance(queries, points, valid)), brute(queries, points),
                             rtol=1e-5)
  # The gradient of the summed distances by central differences of the brute-force minimum.
  grad = np.asarray(jax.grad(lambda p: jnp.sum(fitting.nearest_distance(queries, p, valid)))(points))
  eps = 1e-3
  p64 = np.asarray(points, np.float64)
  d2 = np.sum((np.asarray(queries, np.float64)[:, None] - p64[None]) ** 2, axis=-1)
  nearest = np.unique(np.argmin(np.where(np.asarray(valid)[None], d2, np.inf), axis=1))
  assert len(nearest) >= 3  # points that are some query's nearest: their gradient is not zero
  for i, j in [(nearest[0], 0), (nearest[1], 1), (nearest[2], 0), (int(np.argmin(np.asarray(valid))), 1)]:
    hi, lo = p64.copy(), p64.copy()
    hi[i, j] += eps
    lo[i, j] -= eps
    want = (brute(queries, hi).sum() - brute(queries, lo).sum()) / (2 * eps)
    np.testing.assert_allclose(grad[i, j], want, atol=1e-3)


def test_nearest_points_hold_each_querys_nearest_and_the_distance_over_them():
  rng = np.random.default_rng(5)
  queries = rng.uniform(0, 50, (30, 2))
  points = rng.uniform(0, 50, (60, 2))
  valid = rng.uniform(size=60) > 0.3
  d2 = np.where(valid[None], np.sum((queries[:, None] - points[None]) ** 2, axis=-1), np.inf)
  near = np.asarray(fitting.nearest_points(jnp.asarray(queries), jnp.asarray(points), jnp.asarray(valid), 5))
  assert near.shape == (30, 5) and valid[near].all()
  np.testing.assert_allclose(np.take_along_axis(d2, near, axis=1), np.sort(d2, axis=1)[:, :5], rtol=1e-5)
  # Over a query's own few, the distance and its gradient are those over every point (whose gradient the test
  # above checks by finite differences), also with the points moved a little since they were picked.
  moved = jnp.asarray(points + rng.normal(0, 0.05, points.shape))

  def total(p, near_set):
    return jnp.sum(fitting.nearest_distance(jnp.asarray(queries), p, jnp.asarray(valid), near_set))
  np.testing.assert_allclose(float(total(moved, jnp.asarray(near))), np.sqrt(np.sort(np.where(
      valid[None], np.sum((queries[:, None] - np.asarray(moved, np.float64)[None]) ** 2, axis=-1), np.inf),
      axis=1)[:, 0] + 1e-6).sum(), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(jax.grad(total)(moved, jnp.asarray(near))),
                             np.asarray(jax.grad(total)(moved, None)), atol=1e-6)
  # With fewer valid points than asked for, the invalid ones come last and are never the nearest.
  few = np.zeros(60, bool)
  few[[3, 17, 40]] = True
  near = np.asarray(fitting.nearest_points(jnp.asarray(queries), jnp.asarray(points), jnp.asarray(few), 5))
  assert few[near[:, :3]].all() and not few[near[:, 3:]].any()
  np.testing.assert_allclose(np.asarray(fitting.nearest_distance(jnp.asarray(queries), jnp.asarray(points),
                                                                 jnp.asarray(few), jnp.asarray(near))),
                             np.sqrt(np.sum((queries[:, None] - points[few][None]) ** 2, axis=-1).min(axis=1) + 1e-6),
                             rtol=1e-5)


def random_segments(seed: int, num_q: int, num_p: int):
  """Queries, segments and their validity, in a 50-pixel square."""
  rng = np.random.default_rng(seed)
  queries = rng.uniform(0, 50, (num_q, 2))
  start = rng.uniform(0, 50, (num_p, 2))
  return queries, start, start + rng.normal(0, 6, (num_p, 2)), rng.uniform(size=num_p) > 0.3


def sampled_d2(queries, a, b, valid):
  """(Q, P) each query's squared distance to each valid segment by dense sampling along it (inf if invalid)."""
  t = np.linspace(0.0, 1.0, 2001)
  along = a[None, :, None] + t[None, None, :, None] * (b - a)[None, :, None]  # (1, P, S, 2)
  return np.where(valid[None], np.sum((queries[:, None, None] - along) ** 2, axis=-1).min(axis=2), np.inf)


def test_nearest_segment_distance_is_the_minimum_over_all_segments_with_its_gradient():
  queries, start, end, valid = random_segments(4, 30, 25)

  def brute(a, b):
    return np.sqrt(sampled_d2(queries, a, b, valid).min(axis=1) + 1e-6)

  got = np.asarray(fitting.nearest_segment_distance(jnp.asarray(queries), jnp.asarray(start), jnp.asarray(end),
                                                    jnp.asarray(valid)))
  np.testing.assert_allclose(got, brute(start, end), atol=2e-2)  # the sampling's step: 6 px / 2000 at most
  grad = np.asarray(jax.grad(lambda a: jnp.sum(fitting.nearest_segment_distance(
      jnp.asarray(queries), a, jnp.asarray(end), jnp.asarray(valid))))(jnp.asarray(start)))
  with jax.enable_x64(True):
    exact = lambda a: float(jnp.sum(fitting.nearest_segment_distance(  # noqa: E731
        jnp.asarray(queries), jnp.asarray(a), jnp.asarray(end), jnp.asarray(valid))))
    eps = 1e-4
    used = np.flatnonzero(np.abs(grad).sum(axis=1) > 0)
    assert len(used) >= 3 and not np.any(np.abs(grad[~valid]) > 0)
    for i in used[:4]:
      for j in (0, 1):
        hi, lo = start.copy(), start.copy()
        hi[i, j] += eps
        lo[i, j] -= eps
        np.testing.assert_allclose(grad[i, j], (exact(hi) - exact(lo)) / (2 * eps), atol=1e-3)
  assert float(fitting.nearest_segment_distance(jnp.asarray(queries), jnp.asarray(start), jnp.asarray(end),
                                                jnp.zeros(25, bool)).max()) == 0.0


def test_nearest_segments_hold_each_querys_nearest_and_the_distance_over_them():
  queries, start, end, valid = random_segments(6, 20, 40)
  d2 = sampled_d2(queries, start, end, valid)
  near = np.asarray(fitting.nearest_segments(jnp.asarray(queries), jnp.asarray(start), jnp.asarray(end),
                                             jnp.asarray(valid), 6))
  assert near.shape == (20, 6) and valid[near].all()
  order = np.argsort(d2, axis=1)[:, :6]
  np.testing.assert_allclose(np.take_along_axis(d2, near, axis=1), np.take_along_axis(d2, order, axis=1), atol=0.1)
  # Over a query's own few, the distance is the one over every segment; its gradient is the exact one's.
  with jax.enable_x64(True):
    def total(a, picked):
      return jnp.sum(fitting.nearest_segment_distance(jnp.asarray(queries), a, jnp.asarray(end), jnp.asarray(valid),
                                                      picked))
    got = np.asarray(fitting.nearest_segment_distance(jnp.asarray(queries), jnp.asarray(start), jnp.asarray(end),
                                                      jnp.asarray(valid), jnp.asarray(near)))
    np.testing.assert_allclose(got, np.sqrt(d2.min(axis=1) + 1e-6), atol=2e-2)
    grad = np.asarray(jax.grad(total)(jnp.asarray(start), jnp.asarray(near)))
    eps = 1e-4
    for i in np.flatnonzero(np.abs(grad).sum(axis=1) > 0)[:3]:
      hi, lo = start.copy(), start.copy()
      hi[i, 0] += eps
      lo[i, 0] -= eps
      want = (float(total(jnp.asarray(hi), None)) - float(total(jnp.asarray(lo), None))) / (2 * eps)
      np.testing.assert_allclose(grad[i, 0], want, atol=1e-3)
    # A query none of whose own segments is valid pays nothing.
    none = jnp.asarray(np.broadcast_to(np.flatnonzero(~valid)[:6], (20, 6)))
    assert float(jnp.max(fitting.nearest_segment_distance(jnp.asarray(queries), jnp.asarray(start),
                                                          jnp.asarray(end), jnp.asarray(valid), none))) == 0.0


def test_constant_velocity_cost_is_zero_for_a_screw_and_matches_the_vertex_sum():
  with jax.enable_x64(True):
    rng = np.random.default_rng(5)
    verts = rng.uniform(-0.5, 0.5, (40, 3))
    weights = rng.dirichlet(np.ones(3), 40)
    moments = fitting.second_moments(jnp.asarray(weights), jnp.asarray(verts))
    # A steady screw per component (its own axis, 20 degrees and a shift a frame) after its own start G_0.
    axes = Rotation.random(3, random_state=1).as_rotvec()
    screw = [(Rotation.from_rotvec(np.deg2rad(20.0) * a / np.linalg.norm(a)).as_matrix(), rng.normal(0, 0.1, 3))
             for a in axes]
    start = [(Rotation.random(random_state=k + 2).as_matrix(), rng.normal(0, 0.2, 3)) for k in range(3)]
    rot, trans = np.zeros((6, 3, 3, 3)), np.zeros((6, 3, 3))
    for k, ((sr, st), (r0, t0)) in enumerate(zip(screw, start)):
      r, t = r0, t0
      for f in range(6):
        rot[f, k], trans[f, k] = r, t
        r, t = sr @ r, sr @ t + st
    assert float(fitting.constant_velocity_cost(jnp.asarray(rot), jnp.asarray(trans), moments)) < 1e-20
    # The vertices of a steady turn accelerate (towards the axis): the vertex-space smoothness is not zero.
    moved = np.einsum("tkij,vj->tkvi", rot, verts) + trans[:, :, None]
    assert np.abs(moved[2:] - 2 * moved[1:-1] + moved[:-2]).max() > 0.01
    # Any motion: the sum over vertices, each moved by G_{t+1} and by G_t G_{t-1}^-1 G_t as 4 x 4 matrices.
    rot = Rotation.random(6 * 3, random_state=3).as_matrix().reshape(6, 3, 3, 3)
    trans = rng.normal(0, 0.3, (6, 3, 3))
    mats = np.tile(np.eye(4), (6, 3, 1, 1))
    mats[..., :3, :3], mats[..., :3, 3] = rot, trans
    homo = np.concatenate([verts, np.ones((40, 1))], axis=1)
    expected = 0.0
    for f in range(1, 5):
      for k in range(3):
        predicted = mats[f, k] @ np.linalg.inv(mats[f - 1, k]) @ mats[f, k]
        expected += np.sum(weights[:, k] * np.sum(np.square((homo @ (mats[f + 1, k] - predicted).T)[:, :3]), 1))
    got = float(fitting.constant_velocity_cost(jnp.asarray(rot), jnp.asarray(trans), moments))
    np.testing.assert_allclose(got, expected, rtol=1e-10)

    def cost(xi):
      r, t = proj.pose_from_vector(xi.reshape(6, 3, 6))
      return fitting.constant_velocity_cost(r, t, moments)
    check_grads(jax.jit(cost), (jnp.asarray(rng.normal(0, 0.3, 6 * 3 * 6)),), order=1, modes=("fwd", "rev"),
                atol=1e-5, rtol=1e-5, eps=1e-6)


def test_edge_length_cost_closed_form_and_gradient():
  with jax.enable_x64(True):
    rng = np.random.default_rng(6)
    rest = rng.uniform(-1, 1, (6, 3))
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 0], [0, 3]])
    verts = rest[None] * np.array([1.0, 1.1, 0.7])[:, None, None] + rng.normal(0, 0.05, (3, 6, 3))
    rest_len = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1)
    for tolerance in (0.0, 0.15):
      expected = 0.0
      for frame in verts:
        change = np.abs(np.linalg.norm(frame[edges[:, 0]] - frame[edges[:, 1]], axis=1) - rest_len)
        expected += np.sum(np.maximum(change - tolerance * rest_len, 0.0) ** 2)
      got = fitting.edge_length_cost(jnp.asarray(verts), jnp.asarray(rest), jnp.asarray(edges), tolerance)
      np.testing.assert_allclose(float(got), expected, rtol=1e-12)
      assert tolerance == 0.0 or expected < 0.5 * float(fitting.edge_length_cost(
          jnp.asarray(verts), jnp.asarray(rest), jnp.asarray(edges)))
      check_grads(jax.jit(lambda v, t=tolerance: fitting.edge_length_cost(v, jnp.asarray(rest), jnp.asarray(edges), t)),
                  (jnp.asarray(verts),), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)
    # Weighted per edge (0 for padding): the closed form's sum with each edge's term times its weight.
    weights = np.array([1.0, 0.0, 0.5, 1.0, 0.0, 2.0, 1.0])
    expected = sum(np.sum(weights * (np.linalg.norm(f[edges[:, 0]] - f[edges[:, 1]], axis=1) - rest_len) ** 2)
                   for f in verts)
    got = fitting.edge_length_cost(jnp.asarray(verts), jnp.asarray(rest), jnp.asarray(edges), 0.0, jnp.asarray(weights))
    np.testing.assert_allclose(float(got), expected, rtol=1e-12)
    check_grads(jax.jit(lambda v: fitting.edge_length_cost(v, jnp.asarray(rest), jnp.asarray(edges), 0.0,
                                                           jnp.asarray(weights))),
                (jnp.asarray(verts),), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)


def test_shading_normals_light_and_its_estimate():
  with jax.enable_x64(True):
    rng = np.random.default_rng(7)
    view = np.eye(4)
    view[:3, 3] = [0.1, -0.2, -3.0]  # the camera at (-0.1, 0.2, 3) looking down -z
    corners = rng.uniform(-1, 1, (400, 3, 3)) * 0.3 + rng.uniform(-1, 1, (400, 1, 3))
    got = np.asarray(fitting.facing_normals(jnp.asarray(view), jnp.asarray(corners)))
    eye = corners + view[:3, 3]
    normal = np.cross(eye[:, 1] - eye[:, 0], eye[:, 2] - eye[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal *= np.where(np.sum(normal * -eye.mean(axis=1), axis=1) < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(got, normal, atol=1e-12)
    light = np.array([0.3, *(0.6 * np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81]))])
    shade = light[0] + np.maximum(normal @ light[1:], 0.0)
    np.testing.assert_allclose(np.asarray(fitting.lambert(jnp.asarray(normal), jnp.asarray(light))), shade,
                               atol=1e-12)
    np.testing.assert_allclose(fitting.estimate_light(normal, shade), light, atol=1e-9)
    # A tenth of the points wrong (texture, a highlight): the robust passes still find the light.
    spoiled = shade + np.where(rng.uniform(size=len(shade)) < 0.1, rng.uniform(-0.5, 0.5, len(shade)), 0.0)
    np.testing.assert_allclose(fitting.estimate_light(normal, spoiled), light, atol=0.02)
    assert np.abs(np.linalg.lstsq(np.c_[np.ones(len(normal)), normal], spoiled, rcond=None)[0] - light).max() > 0.02
    check_grads(jax.jit(lambda c: fitting.lambert(fitting.facing_normals(jnp.asarray(view), c), jnp.asarray(light))),
                (jnp.asarray(corners[:50]),), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)


def test_smooth_normals_are_the_renderer_s_and_a_soup_s_are_its_faces():
  """`smooth_normals` at surface points: on a mesh whose corners share their vertices, the renderer's normals
  (`geometry.vertex_normal_sums`, the area-weighted sums it draws, interpolated and normalized), turned towards
  the camera as the face is; on the same faces as a triangle soup (every corner its own vertex), each face's
  normal (`facing_normals`); with their gradients."""
  import trimesh
  from blarm_jax import geometry
  with jax.enable_x64(True):
    rng = np.random.default_rng(2)
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    verts = np.asarray(sphere.vertices) * [1.0, 0.7, 1.2] + rng.normal(0.0, 0.02, sphere.vertices.shape)
    faces = np.asarray(sphere.faces)
    view = np.eye(4)
    view[:3, 3] = [0.1, -0.2, -3.0]
    face = rng.integers(0, len(faces), 200)
    bary = rng.dirichlet(np.ones(3), 200)
    args = (jnp.asarray(view), jnp.asarray(verts)[None], jnp.asarray(faces))
    got = np.asarray(fitting.smooth_normals(*args, jnp.asarray(faces), jnp.asarray(face), jnp.asarray(bary)))[0]
    sums = geometry.vertex_normal_sums(verts, faces)
    want = np.einsum("nc,ncd->nd", bary, sums[faces[face]]) @ view[:3, :3].T
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    facing = np.asarray(fitting.facing_normals(jnp.asarray(view), jnp.asarray(verts[faces[face]])))
    raw = np.cross(verts[faces[face, 1]] - verts[faces[face, 0]], verts[faces[face, 2]] - verts[faces[face, 0]])
    want *= np.sign(np.sum(raw * facing, axis=1))[:, None]  # as the face is turned
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.mean(np.sum(got * facing, axis=1) < 0.9999) > 0.5  # not the faces' own normals
    soup = np.arange(3 * len(faces)).reshape(-1, 3)
    flat = np.asarray(fitting.smooth_normals(*args, jnp.asarray(soup), jnp.asarray(face), jnp.asarray(bary)))[0]
    np.testing.assert_allclose(flat, facing, atol=1e-12)
    check_grads(jax.jit(lambda v: fitting.smooth_normals(args[0], v, args[2], jnp.asarray(faces), jnp.asarray(face),
                                                         jnp.asarray(bary))),
                (args[1],), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)


def test_distance_map_cost_closed_form():
  """On a distance map of column j |j - 7.5| (its value at the pixel's centre, x = j + 0.5), a point at x away from
  the kink between columns 7 and 8 reads d = |x - 8| and pays w s^2 d^2 / (d^2 + s^2)."""
  dist = jnp.asarray(np.broadcast_to(np.abs(np.arange(16) - 7.5), (12, 16)), jnp.float32)
  pixels = np.array([[2.0, 3.0], [7.0, 5.0], [11.5, 8.0], [9.25, 1.0]])  # bilinear: exact between integer columns
  w = np.array([1.0, 0.5, 2.0, 1.5])
  d = np.abs(pixels[:, 0] - 8.0)
  want = np.sum(w * 4.0 * d ** 2 / (d ** 2 + 4.0))
  got = float(fitting.distance_map_cost(dist, jnp.asarray(pixels, jnp.float32), jnp.asarray(w, jnp.float32), 2.0))
  np.testing.assert_allclose(got, want, rtol=1e-5)
