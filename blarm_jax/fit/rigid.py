"""Global tracking: the whole object's rigid pose in every frame, frame after frame from frame 0.

Frame 0's pose is known (the mesh is the object as frame 0 shows it: the identity). Each later frame starts
from the previous frame's pose and minimizes, by robust Gauss-Newton (Levenberg-Marquardt with Geman-McClure
IRLS weights) over 6 numbers, the sum of:
- tracks: surface points seen in an earlier frame (face id + barycentrics of a face-id render, so the point
  is exact) followed in 2D by the video's dense flow with a forward-backward check; their projections must
  land on their tracks. Tracks start in frame 0, where the pose is exact, so their 3D points do not drift;
  new ones are seeded from the current pose when fewer than half are left.
- silhouette: points of the rendered outline at the current pose must lie on the observed mask's outline
  (its signed distance, sampled at sub-pixel positions), and every point of the mask's outline must have a
  rendered one near it (coverage: each measured against the `coverage_near` rendered ones nearest it where the
  solve starts).
- colour: each tracked point's colour in this frame must match its colour where it was first seen.
- shading (off unless `shading_weight` > 0): surface points seen in frame 0 on a pixel grid, textured or not,
  must show their frame-0 colour times the ratio of their Lambert shading now and then, under one light plus
  ambient estimated from frame 0 (`shading_points`; the articulation's shading term, for the whole object): on a
  smooth grey object, whose tracks are few, this is what sees an outline-preserving turn.
Contours and visibility depend on the pose: they are recomputed from a face-id render `outer_rounds` times, the
first rounds with wider robust scales (`scale_schedule`: graduated robustness, a wider basin for fast turns).
An update is kept only where it lowers the objective against staying put (the previous pose).
Each frame is solved from the previous pose; where its silhouette IoU falls, also from the previous motion
repeated (and optionally, where both fall far, from the better of them placed by the mask's area and centroid
and turned while its IoU gains: `placed_gate`, `placed`, `turned`). The IoU picks among them, the objective
among near ties.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.fit import xla
from blarm_jax.fit.camera import FitCamera, silhouette_iou
from blarm_jax.geometry import nearest_rotation
from blarm_jax.fit.observe import Observations, eroded, outline_points
from blarm_jax.ops import fitting
from blarm_jax.ops import projection as proj
from blarm_jax.render.face_ids import render_face_ids


@dataclasses.dataclass(frozen=True)
class RigidSettings:
  track_stride_px: float = 2.0  # grid spacing of seeded tracks, per 256 px of image height
  max_tracks: int = 2048
  max_contour: int = 1024
  track_scale_px: float = 2.0  # Geman-McClure scales, per 256 px of image height
  contour_scale_px: float = 2.0
  colour_scale: float = 0.1  # RGB in [0, 1]
  track_weight: float = 1.0
  contour_weight: float = 1.0
  colour_weight: float = 100.0  # (pixels / colour unit)^2: a colour error of 0.1 counts as 1 px
  # Coverage: every point of the observed outline near a point of the rendered one (the other side of the
  # silhouette chamfer: without it, nothing stops the mesh from shrinking inside the mask by moving away).
  coverage_weight: float = 1.0
  # Each solve measures every observed outline point against only the rendered outline points nearest it at the
  # solve's start, this many (0: against all of them at every step, which made a solve about twice as slow).
  coverage_near: int = 16
  velocity_start: bool = True  # also start each frame from the previous frame's motion repeated
  iou_tie: float = 0.02  # starts whose silhouette IoUs are this close are compared by the objective
  # The second start is solved only where the first one's silhouette IoU is below this fraction of the previous
  # frame's (None: always).
  velocity_gate: float | None = 0.99
  # A third start where the better of the two solves' IoUs is below this fraction of the previous frame's (None:
  # never): that pose moved in depth and sideways until its silhouette's area and centroid are the mask's, then
  # turned about the camera's axes by `placed_turns_deg` (degrees, coarse to fine) while its IoU gains. A fast turn
  # can leave both starts outside the solver's basin, and the solve then runs away along the line of sight. Off:
  # at 0.9 it steadied the tracking alone but the benchmark got worse where it fired (docs/FITTING.md).
  placed_gate: float | None = None
  placed_turns_deg: tuple = (8.0, 4.0, 2.0)
  # Depth along the viewing axis is the least observed motion: a frame's move in depth costs as much as this many
  # tracks each off by the lateral pixels that the same move would make sideways.
  depth_weight: float = 0.0
  iterations: int = 10
  outer_rounds: int = 2
  # Graduated robustness: round r of a frame's solve uses the robust scales times `scale_schedule[r]` (rounds past
  # its end: 1). A wider basin first: on a fast turn the previous pose's outline lies pixels from the frame's, out
  # where the Geman-McClure weights have already fallen off.
  scale_schedule: tuple = (2.0, 1.0)
  reseed_fraction: float = 0.5
  lk_tolerance_px: float = 0.5  # Lucas-Kanade forward-backward tolerance, per 256 px of image height
  # Tracks are seeded only where the image has texture to follow: the smaller eigenvalue of the grey image's
  # structure tensor (5 x 5 window, grey levels 0-255 squared) at least this. On smooth shading the flow follows
  # the shading, which slides over a turning surface, not the surface.
  min_texture: float = 4.0
  shading_weight: float = 0.0  # (pixels / colour unit)^2, as `colour_weight`
  shading_from_round: int = 0  # the shading term is on in a frame's solves from this round on (a narrow basin)
  num_shading: int = 1024


@dataclasses.dataclass
class Tracks:
  face: np.ndarray  # (N,) int
  bary: np.ndarray  # (N, 3)
  pixels: np.ndarray  # (N, 2) where each point is in the current frame
  template: np.ndarray  # (N, 3) colour in [0, 1] where it was seeded
  alive: np.ndarray  # (N,) bool

  @property
  def count(self) -> int:
    return int(self.alive.sum())


def surface_points(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, face_N: np.ndarray, bary_Nx3: np.ndarray):
  return np.einsum("nk,nkd->nd", bary_Nx3, verts_Vx3[faces_Fx3[face_N]])


def posed(rot_3x3: np.ndarray, trans_3: np.ndarray, verts_Vx3: np.ndarray) -> np.ndarray:
  return (verts_Vx3 @ np.asarray(rot_3x3).T + trans_3).astype(np.float32)


def _sample(image_HxWxC: np.ndarray, pixels_Nx2: np.ndarray) -> np.ndarray:
  # Padded to `xla.bucket` points: the track count changes from frame to frame, and every new count compiled anew.
  padded = xla.pad_rows(np.asarray(pixels_Nx2, np.float32), xla.bucket(len(pixels_Nx2)), fill=0.0)
  return np.asarray(proj.bilinear(jnp.asarray(image_HxWxC, jnp.float32), jnp.asarray(padded)))[:len(pixels_Nx2)]


def seed_tracks(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, frame_HxWx3: np.ndarray,
                mask_HxW: np.ndarray, stride_px: float, limit: int, rng: np.random.Generator,
                grey_HxW: np.ndarray | None = None, min_texture: float = 0.0, crease_deg: float = 0.0) -> Tracks:
  """Tracks at the visible surface points on a pixel grid where the render and the observed mask agree and the
  frame (its grey image, `Observations.grey`) has texture (`RigidSettings.min_texture`); with `crease_deg`, only
  where the render's 3x3 pixels about the point show faces within that angle of its own (`smooth_pixels`)."""
  face, bary = render_face_ids(verts_Vx3[None], faces_Fx3, camera.render_camera(), camera.width, camera.height)
  face, bary = face[0], bary[0]
  step = max(1, int(round(stride_px)))
  grid = np.zeros_like(mask_HxW)
  grid[step // 2::step, step // 2::step] = True
  interior = eroded(face >= 0) & eroded(mask_HxW)
  if crease_deg > 0:
    interior &= smooth_pixels(face, verts_Vx3, faces_Fx3, crease_deg)
  if min_texture > 0:
    interior &= cv2.cornerMinEigenVal(grey_HxW.astype(np.float32), 5, ksize=3) >= min_texture
  rows, cols = np.nonzero(grid & interior)
  if len(rows) > limit:
    keep = np.sort(rng.choice(len(rows), limit, replace=False))
    rows, cols = rows[keep], cols[keep]
  pixels = np.stack([cols + 0.5, rows + 0.5], axis=-1).astype(np.float32)
  template = frame_HxWx3[rows, cols].astype(np.float32) / 255.0
  return Tracks(face=face[rows, cols], bary=bary[rows, cols], pixels=pixels, template=template,
                alive=np.ones(len(rows), bool))


def smooth_pixels(face_HxW: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, crease_deg: float
                  ) -> np.ndarray:
  """(H, W) bool: the pixels of a face-id render (-1: nothing) whose 3x3 neighbourhood, all in the image, shows
  only faces whose planes lie within `crease_deg` of the pixel's own face's: away from the outline and from the
  mesh's creases, where a pixel's colour mixes faces that shade differently (a coarse mesh's facets, or the
  object and the background)."""
  corners = np.asarray(verts_Vx3, np.float64)[np.asarray(faces_Fx3)]
  normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
  normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
  seen = face_HxW >= 0
  n_HxWx3 = np.where(seen[..., None], normals[np.maximum(face_HxW, 0)], 0.0)
  height, width = face_HxW.shape
  padded_seen = np.pad(seen, 1)
  padded_n = np.pad(n_HxWx3, ((1, 1), (1, 1), (0, 0)))
  out = seen.copy()
  out[0], out[-1], out[:, 0], out[:, -1] = False, False, False, False
  least = np.cos(np.deg2rad(crease_deg))
  for dy in (0, 1, 2):
    for dx in (0, 1, 2):
      if (dy, dx) != (1, 1):
        other_n = padded_n[dy:dy + height, dx:dx + width]
        # Unsigned: a flipped winding is no crease.
        out &= padded_seen[dy:dy + height, dx:dx + width] & (np.abs(np.sum(other_n * n_HxWx3, -1)) >= least)
  return out


def advect(tracks: Tracks, flow_HxWx2: np.ndarray, valid_HxW: np.ndarray, grey_from: np.ndarray | None = None,
           grey_to: np.ndarray | None = None, fb_tolerance_px: float = 1.0) -> Tracks:
  """Moves every live track to the next frame: by the dense flow at its position, refined by pyramidal
  Lucas-Kanade where the two grey frames are given (forward and backward: a track whose backward track misses
  its start by more than `fb_tolerance_px` dies). Tracks leaving the image or failing a check die."""
  height, width = valid_HxW.shape
  moved = tracks.pixels + _sample(flow_HxWx2, tracks.pixels)
  rows = np.clip(np.floor(tracks.pixels[:, 1]).astype(int), 0, height - 1)
  cols = np.clip(np.floor(tracks.pixels[:, 0]).astype(int), 0, width - 1)
  alive = tracks.alive & valid_HxW[rows, cols]
  if grey_from is not None and alive.any():
    live = np.nonzero(alive)[0]
    # OpenCV's points are pixel coordinates of pixel centres at integers: ours are at +0.5.
    start = (tracks.pixels[live] - 0.5).astype(np.float32).reshape(-1, 1, 2)
    guess = (moved[live] - 0.5).astype(np.float32).reshape(-1, 1, 2)
    lk = dict(winSize=(11, 11), maxLevel=2, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(grey_from, grey_to, start, guess.copy(),
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    backward, ok_b, _ = cv2.calcOpticalFlowPyrLK(grey_to, grey_from, forward, start.copy(),
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    good = (ok_f[:, 0] > 0) & (ok_b[:, 0] > 0) & (np.linalg.norm((backward - start)[:, 0], axis=-1)
                                                  <= fb_tolerance_px)
    moved[live] = np.where(good[:, None], forward[:, 0] + 0.5, moved[live])
    alive[live] &= good
  inside = (moved[:, 0] >= 0) & (moved[:, 0] < width) & (moved[:, 1] >= 0) & (moved[:, 1] < height)
  return dataclasses.replace(tracks, pixels=moved.astype(np.float32), alive=alive & inside)


def visible(face_N: np.ndarray, bary_Nx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
            camera: FitCamera, face_HxW: np.ndarray, bary_HxWx3: np.ndarray, tolerance: float = 0.02) -> np.ndarray:
  """Whether each surface point (face, barycentrics: a track's, a shading point's) is what the render sees at its
  projection (depth within tolerance)."""
  depth, seen_face, seen_depth = seen_at(surface_points(verts_Vx3, faces_Fx3, face_N, bary_Nx3), verts_Vx3,
                                         faces_Fx3, camera, face_HxW, bary_HxWx3)
  return (seen_face >= 0) & (np.abs(seen_depth - depth) < tolerance)


def seen_at(points_Nx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera,
            face_HxW: np.ndarray, bary_HxWx3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Each point's depth, and what a face-id render of the mesh (`face`, `bary` per pixel) draws at its pixel: the
  face (-1: nothing) and that surface point's depth."""
  eye = points_Nx3 @ camera.view_4x4[:3, :3].T + camera.view_4x4[:3, 3]
  # `ops.projection.project` in numpy: the number of tracks changes from call to call, and each new shape would
  # cost jax a dispatch of its own.
  fx, fy, cx, cy = camera.intrinsics
  depth = -eye[:, 2]
  safe = np.maximum(depth, proj.MIN_DEPTH)
  pix = np.stack([cx + fx * eye[:, 0] / safe, cy - fy * eye[:, 1] / safe], axis=-1)
  height, width = face_HxW.shape
  rows = np.clip(np.floor(pix[:, 1]).astype(int), 0, height - 1)
  cols = np.clip(np.floor(pix[:, 0]).astype(int), 0, width - 1)
  seen_face = face_HxW[rows, cols]
  seen = surface_points(verts_Vx3, faces_Fx3, np.maximum(seen_face, 0), bary_HxWx3[rows, cols])
  seen_depth = -(seen @ camera.view_4x4[:3, :3].T + camera.view_4x4[:3, 3])[:, 2]
  return depth, seen_face, seen_depth


def outline(face_HxW: np.ndarray, bary_HxWx3: np.ndarray, limit: int, rng: np.random.Generator):
  """(face, bary) of the rendered silhouette's outline pixels (drawn pixels with a 4-neighbour not drawn)."""
  drawn = face_HxW >= 0
  rows, cols = np.nonzero(drawn & ~eroded(drawn))
  if len(rows) > limit:
    keep = np.sort(rng.choice(len(rows), limit, replace=False))
    rows, cols = rows[keep], cols[keep]
  return face_HxW[rows, cols], bary_HxWx3[rows, cols]


def _pad(array: np.ndarray, size: int) -> np.ndarray:
  out = np.zeros((size,) + array.shape[1:], np.float32)
  out[:len(array)] = array[:size]
  return out


@dataclasses.dataclass
class ShadingPoints:
  """Surface points seen in frame 0 and what the shading terms need of them (`shading_points`)."""
  face: np.ndarray  # (N,)
  bary: np.ndarray  # (N, 3)
  template: np.ndarray  # (N, 3) colour in [0, 1] in frame 0
  light: np.ndarray  # (4,) the `ops.fitting.lambert` light estimated from frame 0
  shade0: np.ndarray  # (N,) each point's shading in frame 0 (floored at 5% of the light's strength)
  # Whether frame 0's normals tell the light at all (`MIN_NORMAL_SPREAD`): where they lie on one plane (a box
  # shows at most three face directions) an ambient and a directional light explain the grey levels alike, and
  # the estimate is arbitrary (on a box seen from above a corner: an ambient of -178).
  light_known: bool = True


# The least variance of frame 0's normals (the smallest eigenvalue of their covariance) for the light to be told:
# 0 where they lie on a plane; 0.007-0.05 on the benchmark's 20 windows, 0.03 on a coarse icosphere.
MIN_NORMAL_SPREAD = 1e-3


def shading_points(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, frame_HxWx3: np.ndarray,
                   mask_HxW: np.ndarray, limit: int, seed: int = 0, crease_deg: float = 0.0,
                   normal_groups_Fx3: np.ndarray | None = None) -> ShadingPoints:
  """About `limit` surface points on a pixel grid of the mask where frame 0 (posed as `verts`) sees the mesh,
  their colours, and the light that best explains their grey levels from their normals: their faces' or, with
  `normal_groups` (each face corner's vertex in the mesh as the input gives it), the smooth ones a renderer
  draws (`ops.fitting.smooth_normals`). Whether the light is told (`light_known`) is judged on the faces'
  normals either way."""
  verts = np.asarray(verts_Vx3, np.float32)
  faces = np.asarray(faces_Fx3, np.int64)
  stride = max(1.0, float(np.floor(np.sqrt(max(1, int(mask_HxW.sum())) / max(1, limit)))))
  points = seed_tracks(verts, faces, camera, frame_HxWx3, mask_HxW, stride, limit, np.random.default_rng(seed + 1),
                       crease_deg=crease_deg)
  view = jnp.asarray(camera.view_4x4, jnp.float32)
  face_normals = np.asarray(fitting.facing_normals(view, jnp.asarray(verts[faces[points.face]])))
  normals = face_normals if normal_groups_Fx3 is None else np.asarray(fitting.smooth_normals(
      view, jnp.asarray(verts)[None], jnp.asarray(faces, jnp.int32), jnp.asarray(normal_groups_Fx3, jnp.int32),
      jnp.asarray(points.face, jnp.int32), jnp.asarray(points.bary, jnp.float32)))[0]
  light = fitting.estimate_light(normals, points.template.mean(axis=-1))
  shade0 = np.asarray(fitting.lambert(jnp.asarray(normals), jnp.asarray(light, jnp.float32)))
  floor = 0.05 * (abs(light[0]) + np.linalg.norm(light[1:]))
  spread = float(np.linalg.eigvalsh(np.cov(face_normals.T))[0]) if len(normals) > 3 else 0.0
  return ShadingPoints(face=points.face, bary=points.bary, template=points.template, light=light,
                       shade0=np.maximum(shade0, floor).astype(np.float32),
                       light_known=bool(spread >= MIN_NORMAL_SPREAD and np.all(np.isfinite(light))))


def shading_residuals(eye_rot, eye_trans, corners_Nx3x3, points_Nx3, image_HxWx3, intrinsics, template_Nx3,
                      shade0_N, light_4, weights_N):
  """`ops.fitting.shading_residuals` of canonical points and their faces' corners posed by the eye transform,
  weighted and flattened: (3N,)."""
  eye_corners = proj.apply_rigid(eye_rot, eye_trans, corners_Nx3x3.reshape(-1, 3), unrolled=True)
  normals = fitting.facing_normals(jnp.eye(4), eye_corners.reshape(corners_Nx3x3.shape))
  pixels = proj.project(proj.apply_rigid(eye_rot, eye_trans, points_Nx3, unrolled=True), intrinsics)[0]
  residual = fitting.shading_residuals(proj.bilinear(image_HxWx3, pixels), normals, template_Nx3, shade0_N, light_4)
  return (residual * jnp.sqrt(weights_N)[:, None]).reshape(-1)


@xla.jit(static_argnames=("iterations", "near"))
def solve_pose(rot0, trans0, center, track_points, track_targets, track_w, track_templates, contour_points,
               contour_w, sdf, image, view, intrinsics, scales, term_weights, depth_weight, observed_outline,
               observed_outline_w, iterations: int, shade=None, near: int = 0):
  """Robust Levenberg-Marquardt over a rigid update about `center`: returns (rotation, translation, cost0, cost).

  The pose is x -> R(w) (R0 x + t0 - c) + c + tau for canonical points x; the update (w, tau) starts at zero.
  `shade`: the shading term's `(points, corners, templates, shade0, weights, light, weight, scale)`, or None.
  `near` > 0: each observed outline point is measured against only the `near` rendered outline points nearest it
  at the start (`RigidSettings.coverage_near`), so `cost0` is the cost over all of them.
  """
  track_scale, contour_scale, colour_scale = scales[0], scales[1], scales[2]
  w_track, w_contour, w_colour, w_coverage = term_weights[0], term_weights[1], term_weights[2], term_weights[3]

  def posed(xi):
    rot_d, tau = proj.pose_from_vector(xi)
    rot = rot_d @ rot0
    trans = rot_d @ (trans0 - center) + center + tau
    # The pose and the camera as one transform, unrolled (`proj.apply_rigid`: faster in forward mode).
    to_eye_rot, to_eye_trans = view[:3, :3] @ rot, view[:3, :3] @ trans + view[:3, 3]

    def pixels(points):
      return proj.project(proj.apply_rigid(to_eye_rot, to_eye_trans, points, unrolled=True), intrinsics)[0]
    return tau, to_eye_rot, to_eye_trans, pixels

  near_set = None
  if near:
    near_set = fitting.nearest_points(observed_outline, posed(jnp.zeros(6))[3](contour_points), contour_w > 0,
                                      min(near, contour_points.shape[0]))

  def blocks(xi):
    tau, to_eye_rot, to_eye_trans, pixels = posed(xi)
    tp = pixels(track_points)
    cp = pixels(contour_points)
    r_track = fitting.track_residuals(tp, track_targets, track_w * w_track)
    r_contour = fitting.contour_residuals(cp, sdf, contour_w * w_contour)
    r_colour = fitting.colour_residuals(tp, image, track_templates, track_w * w_colour)
    r_coverage = fitting.coverage_residuals(cp, contour_w, observed_outline, observed_outline_w * w_coverage,
                                            near_set)
    depth = -(view[:3, :3] @ center + view[:3, 3])[2]
    r_depth = jnp.sqrt(depth_weight) * intrinsics[1] / depth * (view[2, :3] @ tau)[None]
    if shade is None:
      return r_track, r_contour, r_colour, r_coverage, r_depth
    s_points, s_corners, s_template, s_shade0, s_w, s_light, s_weight, _ = shade
    r_shade = shading_residuals(to_eye_rot, to_eye_trans, s_corners, s_points, image, intrinsics, s_template,
                                s_shade0, s_light, s_w * s_weight)
    return r_track, r_contour, r_colour, r_coverage, r_depth, r_shade

  # A term of weight 0 has residuals 0: its scale is floored so that 0 / 0 never appears.
  block_scales = tuple(jnp.maximum(s * jnp.sqrt(w), 1e-6) for s, w in (
      (track_scale, w_track), (contour_scale, w_contour), (colour_scale, w_colour),
      (contour_scale, w_coverage))) + (jnp.asarray(1e6),)
  if shade is not None:
    block_scales = block_scales + (jnp.maximum(shade[7] * jnp.sqrt(shade[6]), 1e-6),)

  def cost(xi):
    return sum(jnp.sum(proj.geman_mcclure(jnp.square(r), s)) for r, s in zip(blocks(xi), block_scales))

  def step(_, carry):
    xi, lam, current = carry
    jacs, rs = jax.jacfwd(lambda x: (lambda r: (r, r))(blocks(x)), has_aux=True)(xi)
    hess = jnp.zeros((6, 6))
    grad = jnp.zeros(6)
    for r, jac, s in zip(rs, jacs, block_scales):
      w = fitting.robust_weights(r, s)
      hess = hess + jac.T @ (w[:, None] * jac)
      grad = grad + jac.T @ (w * r)
    damped = hess + lam * (jnp.diag(jnp.diag(hess)) + 1e-6 * jnp.eye(6))
    candidate = xi - jnp.linalg.solve(damped, grad)
    new = cost(candidate)
    better = new < current
    return (jnp.where(better, candidate, xi), jnp.where(better, lam / 3.0, lam * 4.0),
            jnp.where(better, new, current))

  xi0 = jnp.zeros(6)
  cost0 = cost(xi0)
  xi, _, final = jax.lax.fori_loop(0, iterations, step, (xi0, jnp.asarray(1e-3), cost0))
  rot_d, tau = proj.pose_from_vector(xi)
  return rot_d @ rot0, rot_d @ (trans0 - center) + center + tau, cost0, final


@dataclasses.dataclass
class RigidTrack:
  rotations: np.ndarray  # (T, 3, 3) pose of the whole mesh per frame (unit box coordinates)
  translations: np.ndarray  # (T, 3)
  costs: np.ndarray  # (T,) final objective per frame
  track_counts: np.ndarray  # (T,) live tracks per frame
  tracks: Tracks  # every track ever seeded (`alive` is meaningless here)
  track_pixels: np.ndarray  # (T, N, 2) where each track is in each frame
  track_alive: np.ndarray  # (T, N) bool: the track exists and is trusted in that frame
  track_born: np.ndarray  # (N,) the frame each track was seeded in


def _cost_at(shade, args):
  return solve_pose(*args, iterations=0, shade=shade)[2]


def track_rigid(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, obs: Observations,
                settings: RigidSettings = RigidSettings(), seed: int = 0,
                initial: tuple[np.ndarray, np.ndarray] | None = None,
                progress: Callable[[int, int], None] | None = None) -> RigidTrack:
  """The rigid pose of the mesh in every frame (module docstring); frame 0 is `initial` (default identity)."""
  rng = np.random.default_rng(seed)
  num_t = obs.frames.shape[0]
  height = camera.height
  px = height / 256.0
  verts = np.asarray(verts_Vx3, np.float32)
  faces = np.asarray(faces_Fx3, np.int64)
  view = jnp.asarray(camera.view_4x4, jnp.float32)
  intrinsics = jnp.asarray(camera.intrinsics, jnp.float32)
  scales = jnp.asarray([settings.track_scale_px * px, settings.contour_scale_px * px, settings.colour_scale])
  term_weights = jnp.asarray([settings.track_weight, settings.contour_weight, settings.colour_weight,
                              settings.coverage_weight])
  rot = np.eye(3) if initial is None else np.asarray(initial[0], np.float64)
  trans = np.zeros(3) if initial is None else np.asarray(initial[1], np.float64)
  rotations, translations = [rot], [trans]
  costs, counts = [0.0], []
  shading = None
  if settings.shading_weight > 0:
    shading = shading_points(posed(rot, trans, verts), faces, camera, obs.frames[0], obs.masks[0],
                             settings.num_shading, seed)
    if not shading.light_known:  # frame 0 does not tell the light: no shading term
      shading = None
  if shading is not None:
    shade_corners = jnp.asarray(verts[faces[shading.face]])
    shade_points = surface_points(verts, faces, shading.face, shading.bary)
    shade_fixed = (jnp.asarray(shading.template), jnp.asarray(shading.shade0))
    shade_light = jnp.asarray(shading.light, jnp.float32)
  tracks = seed_tracks(posed(rot, trans, verts), faces, camera, obs.frames[0], obs.masks[0],
                       settings.track_stride_px * px, settings.max_tracks, rng, obs.grey[0], settings.min_texture)
  initial_count = max(tracks.count, 1)
  counts.append(tracks.count)
  # The bank: every track seeded, and per frame the positions of the live ones (`slot` maps live -> bank).
  bank = [tracks]
  born = [np.zeros(tracks.face.shape[0], int)]
  slot = np.arange(tracks.face.shape[0])
  history = [(slot.copy(), tracks.pixels.copy())]
  prev_iou = 1.0
  for t in range(1, num_t):
    tracks = advect(tracks, obs.flow_forward[t - 1], obs.flow_valid[t - 1], obs.grey[t - 1], obs.grey[t],
                    settings.lk_tolerance_px * px)
    image = jnp.asarray(obs.frames[t], jnp.float32) / 255.0
    sdf = jnp.asarray(obs.signed_distance[t])
    observed_outline, observed_outline_w = outline_points(obs.masks[t], settings.max_contour, rng)
    def _iou(cur_rot, cur_trans):
      return silhouette_iou(posed(cur_rot, cur_trans, verts), faces, camera, obs.masks[t])

    def frame_args(cur_rot, cur_trans, all_tracks=False, factor=1.0, round_index=settings.outer_rounds):
      posed_verts = posed(cur_rot, cur_trans, verts)
      face, bary = render_face_ids(posed_verts[None], faces, camera.render_camera(), camera.width, height)
      seen = tracks.alive if all_tracks else tracks.alive & visible(tracks.face, tracks.bary, posed_verts, faces,
                                                                    camera, face[0], bary[0])
      idx = np.nonzero(seen)[0][:settings.max_tracks]
      canon_track = surface_points(verts, faces, tracks.face[idx], tracks.bary[idx])
      c_face, c_bary = outline(face[0], bary[0], settings.max_contour, rng)
      canon_contour = surface_points(verts, faces, c_face, c_bary)
      center = posed_verts.mean(axis=0)
      shade = None
      if shading is not None and round_index >= settings.shading_from_round:
        seen_shading = visible(shading.face, shading.bary, posed_verts, faces, camera, face[0], bary[0])
        shade = (jnp.asarray(shade_points), shade_corners, *shade_fixed, jnp.asarray(seen_shading, jnp.float32),
                 shade_light, jnp.float32(settings.shading_weight), jnp.float32(settings.colour_scale * factor))
      return shade, (jnp.asarray(cur_rot, jnp.float32), jnp.asarray(cur_trans, jnp.float32),
              jnp.asarray(center, jnp.float32),
              jnp.asarray(_pad(canon_track, settings.max_tracks)),
              jnp.asarray(_pad(tracks.pixels[idx], settings.max_tracks)),
              jnp.asarray(_pad(np.ones(len(idx)), settings.max_tracks)),
              jnp.asarray(_pad(tracks.template[idx], settings.max_tracks)),
              jnp.asarray(_pad(canon_contour, settings.max_contour)),
              jnp.asarray(_pad(np.ones(len(c_face)), settings.max_contour)),
              sdf, image, view, intrinsics, scales * factor, term_weights, jnp.float32(settings.depth_weight),
              jnp.asarray(observed_outline), jnp.asarray(observed_outline_w))

    def solve_from(cur_rot, cur_trans):
      for r in range(settings.outer_rounds):
        factor = settings.scale_schedule[r] if r < len(settings.scale_schedule) else 1.0
        shade, args = frame_args(cur_rot, cur_trans, factor=factor, round_index=r)
        new_rot, new_trans, _, cost = solve_pose(*args, iterations=settings.iterations, shade=shade,
                                                 near=settings.coverage_near)
        cur_rot, cur_trans = np.asarray(new_rot, np.float64), np.asarray(new_trans, np.float64)
      return cur_rot, cur_trans, cost

    starts = [(rot, trans)]
    if settings.velocity_start and t >= 2:
      # The previous frame's motion once more: fast turns leave the previous pose outside the solver's basin.
      step_rot = rot @ rotations[-2].T
      starts.append((nearest_rotation(step_rot @ rot), step_rot @ (trans - translations[-2]) + trans))
    solved = [solve_from(*starts[0])]
    ious = [_iou(*solved[0][:2])]
    if len(starts) > 1 and (settings.velocity_gate is None or ious[0] < settings.velocity_gate * prev_iou):
      solved.append(solve_from(*starts[1]))
      ious.append(_iou(*solved[1][:2]))
    if settings.placed_gate is not None and max(ious) < settings.placed_gate * prev_iou:
      best = int(np.argmax(ious))
      start = placed(solved[best][0], solved[best][1], verts, faces, camera, obs.masks[t])
      if settings.placed_turns_deg:
        start = turned(*start, verts, faces, camera, obs.masks[t], settings.placed_turns_deg)
      solved.append(solve_from(*start))
      ious.append(_iou(*solved[-1][:2]))
    ious = np.array(ious)
    if len(solved) > 1:
      # The silhouette's IoU decides (a robust cost saturates once a pose is far off, so it cannot tell a runaway
      # from a near miss); within `iou_tie` of the best, the objective on the same tracks (every live one, whatever
      # each pose hides) and each pose's own outline.
      scores = [float(_cost_at(*frame_args(r, tr, all_tracks=True))) if iou >= ious.max()
                - settings.iou_tie else np.inf for (r, tr, _), iou in zip(solved, ious)]
      pick = int(np.argmin(scores))
    else:
      pick = 0
    rot, trans, cost = solved[pick]
    prev_iou = ious[pick]
    rotations.append(rot)
    translations.append(trans)
    costs.append(float(cost))
    # Tracks hidden at the new pose die; new ones are seeded when too few are left.
    posed_verts = posed(rot, trans, verts)
    face, bary = render_face_ids(posed_verts[None], faces, camera.render_camera(), camera.width, height)
    tracks.alive &= visible(tracks.face, tracks.bary, posed_verts, faces, camera, face[0], bary[0])
    history.append((slot[tracks.alive], tracks.pixels[tracks.alive]))
    if progress is not None:
      progress(t, num_t - 1)
    if tracks.count < settings.reseed_fraction * initial_count:
      fresh = seed_tracks(posed_verts, faces, camera, obs.frames[t], obs.masks[t], settings.track_stride_px * px,
                          settings.max_tracks, rng, obs.grey[t], settings.min_texture)
      keep = np.nonzero(tracks.alive)[0]
      first = sum(b.face.shape[0] for b in bank)
      bank.append(fresh)
      born.append(np.full(fresh.face.shape[0], t))
      slot = np.concatenate([slot[keep], first + np.arange(fresh.face.shape[0])])
      history[-1] = (slot.copy(), np.concatenate([tracks.pixels[keep], fresh.pixels]))
      tracks = Tracks(face=np.concatenate([tracks.face[keep], fresh.face]),
                      bary=np.concatenate([tracks.bary[keep], fresh.bary]),
                      pixels=np.concatenate([tracks.pixels[keep], fresh.pixels]),
                      template=np.concatenate([tracks.template[keep], fresh.template]),
                      alive=np.ones(len(keep) + fresh.count, bool))
      initial_count = max(tracks.count, 1)
    counts.append(tracks.count)
  total = sum(b.face.shape[0] for b in bank)
  pixels_TxNx2 = np.zeros((num_t, total, 2), np.float32)
  alive_TxN = np.zeros((num_t, total), bool)
  for t, (ids, pix) in enumerate(history):
    pixels_TxNx2[t, ids] = pix
    alive_TxN[t, ids] = True
  everything = Tracks(face=np.concatenate([b.face for b in bank]), bary=np.concatenate([b.bary for b in bank]),
                      pixels=pixels_TxNx2[0], template=np.concatenate([b.template for b in bank]),
                      alive=alive_TxN[0])
  return RigidTrack(rotations=np.stack(rotations), translations=np.stack(translations), costs=np.asarray(costs),
                    track_counts=np.asarray(counts), tracks=everything, track_pixels=pixels_TxNx2,
                    track_alive=alive_TxN, track_born=np.concatenate(born))


def placed(rot_3x3: np.ndarray, trans_3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
           camera: FitCamera, mask_HxW: np.ndarray, rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
  """The pose `(rot, trans)` moved (not turned) until its silhouette has the mask's area and centroid: in depth
  by the square root of the area ratio, then sideways by the centroid's offset at the new depth."""
  rows, cols = np.nonzero(mask_HxW)
  if rows.size == 0:
    return rot_3x3, trans_3
  target = np.array([cols.mean(), rows.mean()]) + 0.5
  view_rot, view_trans = camera.view_4x4[:3, :3], camera.view_4x4[:3, 3]
  f = float(camera.intrinsics[1])
  trans = np.array(trans_3, np.float64)
  for _ in range(rounds):
    posed_verts = posed(rot_3x3, trans, verts_Vx3)
    face, _ = render_face_ids(posed_verts[None], faces_Fx3, camera.render_camera(), camera.width, camera.height)
    d_rows, d_cols = np.nonzero(face[0] >= 0)
    if d_rows.size == 0:
      break
    centre = np.array([d_cols.mean(), d_rows.mean()]) + 0.5
    eye = posed_verts.mean(axis=0) @ view_rot.T + view_trans
    depth = max(-eye[2], 1e-6)
    new_depth = depth * math.sqrt(d_rows.size / rows.size)
    offset = target - centre
    new_eye = np.array([eye[0] * new_depth / depth + offset[0] * new_depth / f,
                        eye[1] * new_depth / depth - offset[1] * new_depth / f, -new_depth])
    trans = trans + view_rot.T @ (new_eye - eye)
  return rot_3x3, trans


def turned(rot_3x3: np.ndarray, trans_3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
           camera: FitCamera, mask_HxW: np.ndarray, steps_deg) -> tuple[np.ndarray, np.ndarray]:
  """Hill-climbing on the silhouette's IoU: the pose turned about its centre by each step (degrees, in order)
  about each of the camera's axes, either way, while a turn gains; then placed again (`placed`)."""
  view_rot = camera.view_4x4[:3, :3]
  best = (np.asarray(rot_3x3, np.float64), np.asarray(trans_3, np.float64))
  best_iou = silhouette_iou(posed(*best, verts_Vx3), faces_Fx3, camera, mask_HxW)
  for step in steps_deg:
    improved = True
    while improved:
      improved = False
      centre = posed(*best, verts_Vx3).mean(axis=0)
      for axis in range(3):
        for sign in (-1.0, 1.0):
          rotvec = np.zeros(3)
          rotvec[axis] = sign * math.radians(step)
          turn = view_rot.T @ cv2.Rodrigues(rotvec)[0] @ view_rot
          cand = (nearest_rotation(turn @ best[0]), turn @ (best[1] - centre) + centre)
          iou = silhouette_iou(posed(*cand, verts_Vx3), faces_Fx3, camera, mask_HxW)
          if iou > best_iou + 1e-4:
            best, best_iou, improved = cand, iou, True
            break
        if improved:
          break
  return placed(*best, verts_Vx3, faces_Fx3, camera, mask_HxW)


def refine_camera(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, mask_HxW: np.ndarray,
                  sdf_HxW: np.ndarray, rounds: int = 6, iterations: int = 10, seed: int = 0) -> FitCamera:
  """The camera moved so that the mesh's outline lies on the mask's (silhouette term only, Gauss-Newton)."""
  rng = np.random.default_rng(seed)
  settings = RigidSettings()
  verts = np.asarray(verts_Vx3, np.float32)
  faces = np.asarray(faces_Fx3, np.int64)
  px = camera.height / 256.0
  rot, trans = np.eye(3), np.zeros(3)
  view = jnp.asarray(camera.view_4x4, jnp.float32)
  zeros_n = jnp.zeros((1, 3), jnp.float32)
  for _ in range(rounds):
    posed_verts = posed(rot, trans, verts)
    face, bary = render_face_ids(posed_verts[None], faces, camera.render_camera(), camera.width, camera.height)
    c_face, c_bary = outline(face[0], bary[0], settings.max_contour, rng)
    if len(c_face) == 0:
      break
    canon = surface_points(verts, faces, c_face, c_bary)
    new_rot, new_trans, _, _ = solve_pose(
        jnp.asarray(rot, jnp.float32), jnp.asarray(trans, jnp.float32), jnp.asarray(posed_verts.mean(axis=0)),
        zeros_n, jnp.zeros((1, 2)), jnp.zeros(1), zeros_n, jnp.asarray(_pad(canon, settings.max_contour)),
        jnp.asarray(_pad(np.ones(len(c_face)), settings.max_contour)), jnp.asarray(sdf_HxW),
        jnp.zeros((camera.height, camera.width, 3)), view, jnp.asarray(camera.intrinsics, jnp.float32),
        jnp.asarray([settings.track_scale_px * px, settings.contour_scale_px * px, settings.colour_scale]),
        jnp.asarray([0.0, 1.0, 0.0, 0.0]), jnp.float32(0.0), jnp.zeros((1, 2)), jnp.zeros(1),
        iterations=iterations)
    rot, trans = np.asarray(new_rot, np.float64), np.asarray(new_trans, np.float64)
  pose = np.eye(4)
  pose[:3, :3], pose[:3, 3] = rot, trans
  refined = camera.view_4x4 @ pose
  refined[:3, :3] = nearest_rotation(refined[:3, :3])
  return dataclasses.replace(camera, view_4x4=refined)
