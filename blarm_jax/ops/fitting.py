"""The fitting objective's terms as jitted JAX functions of posed surface points.

Each term takes surface points already posed in the camera's world (unit box of the mesh) and returns a
residual vector, so that Gauss-Newton (rigid stage) and gradient descent (articulation) share them:

- `track_residuals`: the projection of each tracked surface point minus where its 2D track is in the frame
  (pixels), weighted; a track is a surface point of known face and barycentrics whose image position was
  followed by optical flow from the frame where it was seen.
- `contour_residuals`: the observed mask's signed distance (pixels) at the projection of points of the
  rendered silhouette's outline, minus the half pixel that an outline pixel's centre lies inside the outline.
- `colour_residuals`: the frame's colour at the projection of each tracked point minus the colour it had where
  it was first seen (direct alignment to the template frame).
- `coverage_residuals`: for points of the observed outline, the distance (pixels) to the nearest projected
  outline point of the mesh (the other side of the silhouette chamfer), over all of them or each query's own few
  (`nearest_points`: those nearest it at a pose, for the steps near it).
- `nearest_segment_distance`: the same to the nearest of a set of projected segments (the articulation's
  coverage: the mesh's occluding contour edges, whose projections make the outline of its silhouette), over all
  of them or each query's own few (`nearest_segments`: those nearest it at a pose, for the steps near it).
- `edge_length_cost`: how far the mesh's edges change length from the rest pose (the articulation's guard
  against webs and tears), with a tolerance.
- `constant_velocity_cost`: how far each component's motion departs from a constant screw motion, measured on the
  vertices it moves (the articulation's temporal smoothness).
- `facing_normals`, `smooth_normals`, `lambert`, `estimate_light`: the shading of a surface point under one
  directional light plus ambient, as the renderer draws it (`render.renderer`: two-sided, so a normal is turned
  towards the camera; its face's normal, or the smooth normal that the mesh's own vertices give), and that light
  estimated from one frame whose pose is known.
- `shading_residuals`: a point's colour in a later frame minus its frame-0 colour times the ratio of its shading
  then and there (the shading terms of the global tracking and of the articulation).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from blarm_jax.ops import projection as proj


def to_eye(view_4x4: jax.Array, points_Nx3: jax.Array) -> jax.Array:
  return proj.apply_rigid(view_4x4[:3, :3], view_4x4[:3, 3], points_Nx3)


def pixels_of(view_4x4: jax.Array, intrinsics_4: jax.Array, points_Nx3: jax.Array) -> jax.Array:
  pixels, _ = proj.project(to_eye(view_4x4, points_Nx3), intrinsics_4)
  return pixels


def distance_map_cost(distance_HxW: jax.Array, pixels_Nx2: jax.Array, weights_N: jax.Array,
                      scale: float | jax.Array) -> jax.Array:
  """sum_n w_n GM(d(p_n)^2, s): the Geman-McClure cost of a distance map (pixels to the nearest feature, sampled
  bilinearly at each point's pixel, `projection.bilinear`'s convention) at scale `s` pixels."""
  values = proj.bilinear(distance_HxW[..., None], pixels_Nx2)[:, 0]
  return jnp.sum(weights_N * proj.geman_mcclure(jnp.square(values), scale))


def track_residuals(pixels_Nx2: jax.Array, targets_Nx2: jax.Array, weights_N: jax.Array) -> jax.Array:
  return ((pixels_Nx2 - targets_Nx2) * jnp.sqrt(weights_N)[:, None]).reshape(-1)


def contour_residuals(pixels_Cx2: jax.Array, sdf_HxW: jax.Array, weights_C: jax.Array) -> jax.Array:
  values = proj.bilinear(sdf_HxW[..., None], pixels_Cx2)[:, 0]
  return (values + 0.5) * jnp.sqrt(weights_C)


def colour_residuals(pixels_Nx2: jax.Array, image_HxWxC: jax.Array, template_NxC: jax.Array,
                     weights_N: jax.Array) -> jax.Array:
  values = proj.bilinear(image_HxWxC, pixels_Nx2)
  return ((values - template_NxC) * jnp.sqrt(weights_N)[:, None]).reshape(-1)


def coverage_residuals(pixels_Cx2: jax.Array, weights_C: jax.Array, outline_Bx2: jax.Array,
                       outline_weights_B: jax.Array, near_BxN: jax.Array | None = None) -> jax.Array:
  """Distance from each observed outline point to the nearest weighted projected outline point (among its own
  `near` ones, `nearest_points`, where given)."""
  return nearest_distance(outline_Bx2, pixels_Cx2, weights_C > 0, near_BxN) * jnp.sqrt(outline_weights_B)


def first_argmin(values_xN: jax.Array, group: int = 8) -> jax.Array:
  """`jnp.argmin` over the last axis (the first index of the minimum, ties included), in two levels: the minimum of
  each group of `group` values (a plain reduction, vectorized), the first group holding the least, and the first
  index of it within that group. XLA's CPU backend runs an argmin (a reduction over value-index pairs) several
  times slower than a plain minimum, so this takes a fraction of the time on the all-pairs matrices below."""
  *lead, n = values_xN.shape
  pad = -n % group
  if pad:
    values_xN = jnp.concatenate([values_xN, jnp.full((*lead, pad), jnp.inf, values_xN.dtype)], axis=-1)
  grouped = values_xN.reshape(*lead, -1, group)
  best_group = jnp.argmin(jnp.min(grouped, axis=-1), axis=-1)
  within = jnp.take_along_axis(grouped, best_group[..., None, None], axis=-2)[..., 0, :]
  return best_group * group + jnp.argmin(within, axis=-1)


def _point_d2(queries_Qx2, points_xPx2, valid_xP) -> jax.Array:
  """(Q, P) squared distances from each query to each point, without a gradient (inf for invalid points; `valid`
  None: all valid). The points are (P, 2) and (P,), the same for every query, or (Q, P, 2) and (Q, P), each
  query's own. As differences per axis: XLA's CPU backend runs a matrix product over 2 coordinates up to 3 times
  slower."""
  q, p = jax.lax.stop_gradient(queries_Qx2), jax.lax.stop_gradient(points_xPx2)
  if p.ndim == 2:
    p = p[None]
    valid_xP = None if valid_xP is None else valid_xP[None]
  d2 = jnp.square(q[:, None, 0] - p[..., 0]) + jnp.square(q[:, None, 1] - p[..., 1])
  return d2 if valid_xP is None else jnp.where(valid_xP, d2, jnp.inf)


def _smallest(d2_QxP: jax.Array, count: int) -> jax.Array:
  """(Q, count) int32: each row's `count` smallest entries' columns, smallest first."""
  return jax.lax.top_k(-d2_QxP, count)[1].astype(jnp.int32)


def _first_nearest(d2_QxN: jax.Array, near_QxN: jax.Array | None) -> jax.Array:
  """(Q,) each row's nearest: the column of its least entry, or with `near` (the columns `d2` was measured at),
  that column of `near`."""
  index = first_argmin(d2_QxN)
  return index if near_QxN is None else jnp.take_along_axis(near_QxN, index[:, None], axis=1)[:, 0]


def nearest_points(queries_Qx2: jax.Array, points_Px2: jax.Array, valid_P: jax.Array, count: int) -> jax.Array:
  """(Q, count) int32: the indices of the `count` valid points nearest each query, nearest first (then invalid
  ones, where fewer are valid): `nearest_distance`'s `near`."""
  return _smallest(_point_d2(queries_Qx2, points_Px2, valid_P), count)


def nearest_distance(queries_Qx2: jax.Array, points_Px2: jax.Array, valid_P: jax.Array | None = None,
                     near_QxN: jax.Array | None = None) -> jax.Array:
  """Distance from each query to the nearest (valid) point, `sqrt(min_p |q - p|^2 + 1e-6)`: over all points, or
  with `near`, over each query's own N of them (`nearest_points`).

  The nearest point is chosen without a gradient (`_point_d2`) and the distance to it is then computed exactly:
  the same value and gradient as the minimum over all pairs (away from ties), without differentiating through
  the Q x P matrix."""
  if near_QxN is None:
    d2 = _point_d2(queries_Qx2, points_Px2, valid_P)
  else:
    d2 = _point_d2(queries_Qx2, points_Px2[near_QxN], None if valid_P is None else valid_P[near_QxN])
  nearest = jnp.take(points_Px2, _first_nearest(d2, near_QxN), axis=0)
  return jnp.sqrt(jnp.sum(jnp.square(queries_Qx2 - nearest), axis=-1) + 1e-6)


def _segment_d2(queries_Qx2, start_xPx2, end_xPx2, valid_xP) -> jax.Array:
  """(Q, P) squared distances from each query to each segment, without a gradient; inf for invalid segments. The
  segments are (P, 2) and (P,), the same for every query, or (Q, P, 2) and (Q, P), each query's own."""
  q, a, b = (jax.lax.stop_gradient(x) for x in (queries_Qx2, start_xPx2, end_xPx2))
  if a.ndim == 2:
    a, b, valid_xP = a[None], b[None], valid_xP[None]
  # Every pair, per axis (as in `nearest_distance`): with d = b - a and s = (q - a).d, the closest point is
  # a + u d, u = clip(s / |d|^2, 0, 1), at squared distance |q - a|^2 - 2 u s + u^2 |d|^2.
  d_x = b[..., 0] - a[..., 0]
  d_y = b[..., 1] - a[..., 1]
  dd = jnp.maximum(jnp.square(d_x) + jnp.square(d_y), 1e-12)
  qa_x = q[:, None, 0] - a[..., 0]
  qa_y = q[:, None, 1] - a[..., 1]
  s_QxP = qa_x * d_x + qa_y * d_y
  u_QxP = jnp.clip(s_QxP / dd, 0.0, 1.0)
  d2 = jnp.square(qa_x) + jnp.square(qa_y) - u_QxP * (2.0 * s_QxP - u_QxP * dd)
  return jnp.where(valid_xP, d2, jnp.inf)


def nearest_segments(queries_Qx2: jax.Array, start_Px2: jax.Array, end_Px2: jax.Array, valid_P: jax.Array,
                     count: int) -> jax.Array:
  """(Q, count) int32: the indices of the `count` valid segments nearest each query, nearest first (then invalid
  ones, where fewer are valid): `nearest_segment_distance`'s `near`."""
  return _smallest(_segment_d2(queries_Qx2, start_Px2, end_Px2, valid_P), count)


def nearest_segment_distance(queries_Qx2: jax.Array, start_Px2: jax.Array, end_Px2: jax.Array,
                             valid_P: jax.Array, near_QxN: jax.Array | None = None) -> jax.Array:
  """Distance from each query to the nearest valid segment [start_p, end_p], `sqrt(d^2 + 1e-6)`.

  As `nearest_distance`: the nearest segment is chosen without a gradient (all Q x P point-segment distances, or
  with `near`, each query's own N segments of them), then the distance to its closest point is computed exactly
  (gradient to the query and both ends). With no valid segment (among a query's `near`) the distance is 0."""
  if near_QxN is None:
    d2 = _segment_d2(queries_Qx2, start_Px2, end_Px2, valid_P)
    any_valid = jnp.any(valid_P)
  else:
    valid_QxN = valid_P[near_QxN]
    d2 = _segment_d2(queries_Qx2, start_Px2[near_QxN], end_Px2[near_QxN], valid_QxN)
    any_valid = jnp.any(valid_QxN, axis=1)
  index = _first_nearest(d2, near_QxN)

  def closest(q_x2, a_x2, b_x2):
    ab = b_x2 - a_x2
    u = jnp.clip(jnp.sum((q_x2 - a_x2) * ab, axis=-1) / jnp.maximum(jnp.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return q_x2 - (a_x2 + u[..., None] * ab)

  offset = closest(queries_Qx2, jnp.take(start_Px2, index, axis=0), jnp.take(end_Px2, index, axis=0))
  return jnp.where(any_valid, jnp.sqrt(jnp.sum(jnp.square(offset), axis=-1) + 1e-6), 0.0)


def robust_weights(residuals_x2: jax.Array, scale: float) -> jax.Array:
  """IRLS weights of the Geman-McClure penalty for residual pairs/scalars: `(s^2 / (r^2 + s^2))^2`."""
  sq = jnp.square(residuals_x2)
  return jnp.square(scale * scale / (sq + scale * scale))


def second_moments(weights_VxK: jax.Array, verts_Vx3: jax.Array) -> jax.Array:
  """(K, 4, 4): sum over vertices of w_vk [x_v; 1][x_v; 1]^T, so that sum_v w_vk |A x_v + a|^2 = tr(M S_k M^T)
  for M = [A | a]."""
  homo = jnp.concatenate([verts_Vx3, jnp.ones_like(verts_Vx3[:, :1])], axis=1)
  return jnp.einsum("vk,vi,vj->kij", weights_VxK, homo, homo)


def constant_velocity_cost(rot_TxKx3x3: jax.Array, trans_TxKx3: jax.Array, moments_Kx4x4: jax.Array) -> jax.Array:
  """sum over t, k, v of w_vk |G_{t+1,k} x_v - P_{t+1,k} x_v|^2, where P_{t+1} = G_t G_{t-1}^-1 G_t continues the
  motion from t-1 to t for one more frame (`moments`: `second_moments` of the weights and rest vertices).

  Zero for every motion of constant velocity (a rigid object turning steadily about a fixed axis, a screw), where
  the vertices' second differences are not (each vertex accelerates towards the axis); for small motions it is
  close to the weighted sum of the squared second differences of each component's own motion of the vertices."""
  r0, r1, r2 = rot_TxKx3x3[:-2], rot_TxKx3x3[1:-1], rot_TxKx3x3[2:]
  t0, t1, t2 = trans_TxKx3[:-2], trans_TxKx3[1:-1], trans_TxKx3[2:]
  step = r1 @ jnp.swapaxes(r0, -1, -2)  # G_t G_{t-1}^-1 = (step, t1 - step t0)
  pred_rot = step @ r1
  pred_trans = jnp.einsum("tkij,tkj->tki", step, t1 - t0) + t1
  residual = jnp.concatenate([r2 - pred_rot, (t2 - pred_trans)[..., None]], axis=-1)  # (T-2, K, 3, 4)
  return jnp.einsum("tkij,kjl,tkil->", residual, moments_Kx4x4, residual)


def edge_length_cost(verts_TxVx3: jax.Array, rest_Vx3: jax.Array, edges_Ex2: jax.Array,
                     tolerance: float = 0.0, weights_E: jax.Array | None = None) -> jax.Array:
  """sum over frames and edges of the squared change of each edge's length from its rest length, less `tolerance`
  (a Python number) times the rest length: a change within it is free; with `tolerance` 0, the plain squared
  change. `weights_E`: each edge's weight (0 for padding; its edge must not be degenerate); None: all 1."""
  lengths = jnp.linalg.norm(verts_TxVx3[:, edges_Ex2[:, 0]] - verts_TxVx3[:, edges_Ex2[:, 1]], axis=-1)
  rest_lengths = jnp.linalg.norm(rest_Vx3[edges_Ex2[:, 0]] - rest_Vx3[edges_Ex2[:, 1]], axis=-1)
  change = lengths - rest_lengths[None]
  if tolerance:
    change = jax.nn.relu(jnp.abs(change) - tolerance * rest_lengths[None])
  if weights_E is not None:
    return jnp.sum(weights_E[None] * jnp.square(change))
  return jnp.sum(jnp.square(change))


def _towards_camera(face_normal_x3: jax.Array, eye_centroid_x3: jax.Array) -> jax.Array:
  """(...,): +1 where a face (its eye-space normal and centroid) faces the camera at the eye's origin, -1 where it
  is turned away, +1 edge-on; without gradient."""
  towards = jax.lax.stop_gradient(jnp.sign(jnp.sum(face_normal_x3 * -eye_centroid_x3, axis=-1)))
  return jnp.where(towards == 0, 1.0, towards)


def facing_normals(view_4x4: jax.Array, corners_Nx3x3: jax.Array) -> jax.Array:
  """Unit normals in eye space of triangles given by their world corners, each turned towards the camera (the
  renderer lights a back face as seen from the camera); the sign is taken without gradient."""
  eye = jax.vmap(lambda c: to_eye(view_4x4, c))(corners_Nx3x3.reshape(-1, 3, 3))
  normal = jnp.cross(eye[:, 1] - eye[:, 0], eye[:, 2] - eye[:, 0])
  normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
  towards = _towards_camera(normal, eye.mean(axis=1))
  return (normal * towards[:, None]).reshape(corners_Nx3x3.shape[:-2] + (3,))


def smooth_normals(view_4x4: jax.Array, verts_TxVx3: jax.Array, faces_Fx3: jax.Array, groups_Fx3: jax.Array,
                   face_N: jax.Array, bary_Nx3: jax.Array) -> jax.Array:
  """(T, N, 3): the normals a smooth-shading renderer draws at surface points (`face`, `bary`), in eye space, each
  turned towards the camera as its face is (`facing_normals`; the sign without gradient).

  As `render.renderer` shades (and three.js's `computeVertexNormals`, Blender's smooth shading): each corner's
  normal is the sum of the cross products (area-weighted normals) of the faces that share its vertex, summed over
  the mesh as the input gives it: `groups` names each face corner's vertex there (`faces` index the welded mesh
  the fit moves; one position split in the input, as along a hard edge or a triangle soup's every corner, keeps
  one normal per copy, so a soup shades flat), and the point's normal is its corners' interpolated by `bary`,
  normalized. Faces of no area (padding) add nothing."""
  corners = verts_TxVx3[:, faces_Fx3]  # (T, F, 3, 3)
  cross = jnp.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])  # (T, F, 3)
  per_corner = jnp.broadcast_to(cross[:, :, None], corners.shape).reshape(cross.shape[0], -1, 3)
  sums = jax.ops.segment_sum(jnp.moveaxis(per_corner, 1, 0), groups_Fx3.reshape(-1),
                             num_segments=groups_Fx3.size)  # (3F, T, 3): at most one group per corner
  at_points = jnp.moveaxis(sums[groups_Fx3[face_N]], 2, 0)  # (T, N, 3 corners, 3)
  normal = jnp.einsum("ij,tnj->tni", view_4x4[:3, :3], jnp.einsum("nc,tncd->tnd", bary_Nx3, at_points))
  normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
  face_normal = jnp.einsum("ij,tnj->tni", view_4x4[:3, :3], cross[:, face_N])
  centroid = jnp.einsum("ij,tnj->tni", view_4x4[:3, :3], corners[:, face_N].mean(axis=2)) + view_4x4[None, None, :3, 3]
  return normal * _towards_camera(face_normal, centroid)[..., None]


def lambert(normals_xNx3: jax.Array, light_4: jax.Array) -> jax.Array:
  """`a + max(n . b, 0)` for `light_4 = (a, b)`: ambient a, and b the light's eye-space direction (towards the
  light) times its diffuse strength."""
  return light_4[0] + jax.nn.relu(jnp.einsum("...i,i->...", normals_xNx3, light_4[1:]))


def shading_residuals(colours_xNxC: jax.Array, normals_xNx3: jax.Array, template_NxC: jax.Array,
                      shade0_N: jax.Array, light_4: jax.Array) -> jax.Array:
  """(..., N, C): the colour a frame shows at each surface point minus the point's frame-0 colour times the ratio
  of its `lambert` shading now (`normals`: its face's, `facing_normals`, or the smooth ones, `smooth_normals`) to
  its shading in frame 0."""
  ratio = lambert(normals_xNx3, light_4) / shade0_N
  return colours_xNxC - template_NxC * ratio[..., None]


def estimate_light(normals_Nx3, intensity_N, iterations: int = 10):
  """The `lambert` light (numpy, (4,)) that best explains `intensity` at points of those eye-space normals: linear
  least squares with the points the last estimate does not light (n . b <= 0) explained by the ambient alone
  (first pass: all lit), each pass reweighted by Geman-McClure weights of its residuals (scale: 1.4826 times their
  median absolute value). Albedo is taken as constant: on a textured object its variation is noise to this fit."""
  import numpy as np  # (a host-side fit of 4 numbers)
  normals = np.asarray(normals_Nx3, np.float64)
  intensity = np.asarray(intensity_N, np.float64)
  design = np.concatenate([np.ones((len(normals), 1)), normals], axis=1)
  lit = np.ones(len(normals), bool)
  weights = np.ones(len(normals))
  light = np.zeros(4)
  for _ in range(iterations):
    rows = np.where(lit[:, None], design, np.eye(4)[:1]) * np.sqrt(weights)[:, None]
    light = np.linalg.lstsq(rows, intensity * np.sqrt(weights), rcond=None)[0]
    lit = normals @ light[1:] > 0
    residual = np.where(lit, design @ light, light[0]) - intensity
    scale = max(float(np.median(np.abs(residual))) * 1.4826, 1e-3)
    weights = 1.0 / np.square(1.0 + np.square(residual / scale))
  return light
