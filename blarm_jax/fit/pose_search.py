"""A start for the articulation: each component turned about its joint, frame by frame, where the silhouette gains.

Gradient descent from the tracked pose leaves a limb that swings far (an arm raised by 40 degrees) where the
nearest silhouette edge holds it: the coverage term pulls the body's side out into the arm's gap instead, and
the blend stretches a web between them. This search takes discrete steps instead. The components form a tree
(`joint_tree`, from the rest pose and the weights alone), and a component's turn about its joint carries its
subtree with it (`forward`), so a thigh takes its shin along. In each frame, starting from the previous frame's
turns, every component in turn tries rotations about the camera's three axes by a few angles (`angles_deg`,
then the same scaled by each of `scales`) and keeps the one whose silhouette overlaps the mask best, if it gains
more than `margin` of IoU plus `turn_cost` per radian of turn away from the previous frame: where the silhouette
does not tell, the previous frame's pose stays, so a still object stays still. The silhouette is drawn by
splatting surface samples into a grid of `grid_div`-pixel cells (a cell is drawn where a sample lands, the
mask's where any of its pixels is), both grown by one cell; it is the projection of the whole surface, so no
visibility is needed. With `track_weight` (off: it moved the articulation both ways, docs/FITTING.md), each
candidate also pays for the global tracking's frame-0 tracks that its blend puts far from where the flow followed
them; with `shading_weight` (off: under the benchmark's headlight a part turned towards the camera and one turned
away shade alike, and it made the articulation worse, docs/FITTING.md), for the shading of the surface points seen
in frame 0. It all runs in one jitted scan over the frames, whose shapes depend only on the number of
components and the frame size, so it compiles once for every mesh.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.fit import rigid, xla
from blarm_jax.fit.camera import FitCamera
from blarm_jax.io import mesh as mesh_io
from blarm_jax.ops import fitting
from blarm_jax.ops import projection as proj
from blarm_jax.ops.rotations import axis_angle_to_matrix


@dataclasses.dataclass(frozen=True)
class SearchSettings:
  num_samples: int = 6000
  angles_deg: tuple[float, ...] = (10.0, 20.0, 35.0, 50.0)
  scales: tuple[float, ...] = (1.0, 0.5, 0.25)  # the angles' multipliers, one sweep over the components each
  margin: float = 0.002  # IoU a turn must gain to be taken
  turn_cost: float = 0.03  # IoU per radian of a component's turn from the previous frame
  min_mass: float = 0.0  # components dominating no more than this fraction of the vertices are not turned
  grid_div: int = 2  # the grid's cells are this many pixels wide
  # IoU per unit of the tracks' mean Geman-McClure cost (each track's in [0, 1): r^2 / (r^2 + s^2), s this many
  # pixels per 256 of image height) charged to a candidate: 0, the silhouette alone decides.
  track_weight: float = 0.0
  track_scale_px: float = 2.0
  max_tracks: int = 2048  # tracks seeded in frame 0 the score reads (padded to this, so one compilation serves all)
  # IoU per unit of the shading's mean Geman-McClure cost charged to a candidate (0: off): surface points seen in
  # frame 0 (`rigid.shading_points`) must show in frame t their frame-0 colour times the ratio of their Lambert
  # shading then and there (`ops.fitting.lambert`, the light estimated from frame 0), where they face the camera.
  # A turn in depth leaves the silhouette as it was and turns the part's faces to or from the light.
  shading_weight: float = 0.0
  shading_scale: float = 0.1  # of the RGB residual's norm, colours in [0, 1]
  num_shading: int = 1024  # padded to this


@dataclasses.dataclass(frozen=True)
class JointTree:
  parents: np.ndarray  # (K,) int, -1 at the root
  order: tuple[int, ...]  # parents before children
  pivots: np.ndarray  # (K, 3) each component's joint with its parent (rest pose)
  movable: np.ndarray  # (M,) the components the search turns, in `order`


def joint_tree(rest_Vx3: np.ndarray, faces_Fx3: np.ndarray, weights_VxK: np.ndarray, min_mass: float = 0.0
               ) -> JointTree:
  """The components' tree (module docstring) from the rest pose and the weights alone.

  Each vertex belongs to its heaviest component; two components touch where a mesh edge joins their vertices,
  the more such edges the stronger. The root dominates the most vertices; breadth first from it, a component
  hangs on the first-reached component it touches, strongest first, its joint the mean midpoint of the edges
  between the two. Components that touch none (separate pieces, or no vertex of their own) hang on the root,
  about their own centre; those dominating fewer than `min_mass` of the vertices (or none) are not turned."""
  rest = np.asarray(rest_Vx3, np.float64)
  faces = np.asarray(faces_Fx3)
  labels = np.argmax(np.asarray(weights_VxK), axis=1)
  num_v, num_k = np.asarray(weights_VxK).shape
  counts = np.bincount(labels, minlength=num_k)
  edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
  la, lb = labels[edges[:, 0]], labels[edges[:, 1]]
  cut = la != lb
  strength = np.zeros((num_k, num_k))
  np.add.at(strength, (la[cut], lb[cut]), 1.0)
  strength += strength.T
  mids = (rest[edges[cut, 0]] + rest[edges[cut, 1]]) / 2.0
  root = int(np.argmax(counts))
  parents = np.full(num_k, -2, np.int64)
  parents[root] = -1
  order, frontier = [root], [root]
  while frontier:
    reached = []
    for p in frontier:
      for c in np.argsort(-strength[p], kind="stable"):
        if strength[p, c] > 0 and parents[c] == -2:
          parents[c] = p
          reached.append(int(c))
    order += reached
    frontier = reached
  centre = rest.mean(axis=0)
  pivots = np.zeros((num_k, 3))
  for k in range(num_k):
    own = rest[labels == k]
    if parents[k] == -2:
      parents[k] = root
      order.append(k)
      pivots[k] = own.mean(axis=0) if len(own) else centre
    elif parents[k] >= 0:
      between = ((la[cut] == k) & (lb[cut] == parents[k])) | ((lb[cut] == k) & (la[cut] == parents[k]))
      pivots[k] = mids[between].mean(axis=0)
    else:
      pivots[k] = own.mean(axis=0)
  movable = np.array([k for k in order if parents[k] >= 0 and counts[k] > max(0.0, min_mass * num_v)], np.int32)
  return JointTree(parents=parents, order=tuple(order), pivots=pivots, movable=movable)


def subtrees(parents_K: np.ndarray) -> np.ndarray:
  """(K, K) bool: [k, j] where j is k or hangs below it."""
  num_k = len(parents_K)
  below = np.eye(num_k, dtype=bool)
  for j in range(num_k):
    p = parents_K[j]
    while p >= 0:
      below[p, j] = True
      p = parents_K[p]
  return below


def forward(local_Kx3x3: jax.Array, parents_K, order_K, pivots_Kx3) -> tuple[jax.Array, jax.Array]:
  """Rest-pose transforms (K, 3, 3), (K, 3) of local turns about the joints, each composed with its parent's
  (a `JointTree`'s parents, order and pivots; they may be traced: one compilation serves every tree with K
  components)."""
  local = jnp.asarray(local_Kx3x3)
  pivots = jnp.asarray(pivots_Kx3, local.dtype)
  parents = jnp.asarray(parents_K, jnp.int32)
  order = jnp.asarray(order_K, jnp.int32)

  def body(i, carry):
    rot, trans = carry
    k = order[i]
    p = parents[k]
    turn = local[k]
    shift = pivots[k] - turn @ pivots[k]
    up_rot = jnp.where(p < 0, jnp.eye(3, dtype=local.dtype), rot[jnp.maximum(p, 0)])
    up_trans = jnp.where(p < 0, jnp.zeros(3, local.dtype), trans[jnp.maximum(p, 0)])
    return rot.at[k].set(up_rot @ turn), trans.at[k].set(up_rot @ shift + up_trans)

  zeros = (jnp.zeros_like(local), jnp.zeros(local.shape[:1] + (3,), local.dtype))
  return jax.lax.fori_loop(0, local.shape[0], body, zeros)


def _grown(grid_xHxW: jax.Array) -> jax.Array:
  """Each cell the maximum over its 3 x 3 neighbourhood (outside the grid: 0), over the last two axes. As shifted
  maxima, which XLA's CPU backend runs several times faster than the equivalent `reduce_window`."""
  pad = jnp.pad(grid_xHxW, [(0, 0)] * (grid_xHxW.ndim - 2) + [(1, 1), (1, 1)])
  rows = jnp.maximum(jnp.maximum(pad[..., :-2], pad[..., 1:-1]), pad[..., 2:])
  return jnp.maximum(jnp.maximum(rows[..., :-2, :], rows[..., 1:-1, :]), rows[..., 2:, :])


def search_turns(rest_Vx3: np.ndarray, faces_Fx3: np.ndarray, weights_VxK: np.ndarray, camera: FitCamera,
                 masks_TxHxW: np.ndarray, track_rot_Tx3x3: np.ndarray, track_trans_Tx3: np.ndarray,
                 settings: SearchSettings = SearchSettings(), seed: int = 0, tracks=None,
                 frames_TxHxWx3: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, JointTree]:
  """World transforms (T, K, 3, 3), (T, K, 3) of every component (module docstring), and the tree.

  `tracks`: the global tracking's `rigid.RigidTrack`, whose tracks seeded in frame 0 then also score each
  candidate (`SearchSettings.track_weight`). `frames`: the video (uint8), for `SearchSettings.shading_weight`."""
  rest = np.asarray(rest_Vx3, np.float64)
  weights = np.asarray(weights_VxK, np.float64)
  tree = joint_tree(rest, faces_Fx3, weights, settings.min_mass)
  num_t, height, width = masks_TxHxW.shape
  _, _, face_n, bary_nx3 = mesh_io.sample_surface(rest, faces_Fx3, settings.num_samples, seed=seed)
  samples = np.einsum("nj,njc->nc", bary_nx3, rest[faces_Fx3[face_n]])
  sample_w = np.einsum("nj,njk->nk", bary_nx3, weights[faces_Fx3[face_n]])
  div = settings.grid_div
  gh, gw = -(-height // div), -(-width // div)
  cells = np.zeros((num_t, gh * div, gw * div), np.float32)
  cells[:, :height, :width] = masks_TxHxW
  # A cell is the mask's where any of its pixels is, as it is the drawing's where any sample lands.
  grids = cells.reshape(num_t, gh, div, gw, div).max(axis=(2, 4)).astype(np.float32)
  # The tracks seeded in frame 0 (surface points followed by the flow), padded to `max_tracks` dead ones.
  use_tracks = settings.track_weight > 0 and tracks is not None
  limit = settings.max_tracks if use_tracks else 1
  track_pts, track_w = np.zeros((limit, 3)), np.zeros((limit, weights.shape[1]))
  track_px, track_alive = np.zeros((num_t, limit, 2), np.float32), np.zeros((num_t, limit), np.float32)
  if use_tracks:
    keep = np.nonzero(tracks.track_born == 0)[0][:limit]
    tri = np.asarray(faces_Fx3)[tracks.tracks.face[keep]]
    bary = np.asarray(tracks.tracks.bary[keep], np.float64)
    n = len(keep)
    track_pts[:n] = np.einsum("nj,njc->nc", bary, rest[tri])
    track_w[:n] = np.einsum("nj,njk->nk", bary, weights[tri])
    track_px[:, :n] = tracks.track_pixels[:, keep]
    track_alive[:, :n] = tracks.track_alive[:, keep]
  scale_px = settings.track_scale_px * height / 256.0
  points, point_w = [samples, track_pts], [sample_w, track_w]
  shading = None
  if settings.shading_weight > 0:
    if frames_TxHxWx3 is None:
      raise ValueError("the shading score needs the frames")
    points_sh, weights_sh, shading = _shading_inputs(rest, faces_Fx3, weights, camera, frames_TxHxWx3,
                                                     masks_TxHxW[0], settings, seed)
    points.append(points_sh)
    point_w.append(weights_sh)
  rot_t, trans_t = _search(jnp.asarray(np.concatenate(points), jnp.float32),
                           jnp.asarray(np.concatenate(point_w), jnp.float32),
                           jnp.asarray(camera.view_4x4, jnp.float32), jnp.asarray(camera.intrinsics, jnp.float32),
                           jnp.asarray(grids), jnp.asarray(track_rot_Tx3x3, jnp.float32),
                           jnp.asarray(track_trans_Tx3, jnp.float32), jnp.asarray(track_px),
                           jnp.asarray(track_alive), jnp.float32(scale_px), tree, settings, shading)
  rot_t, trans_t = np.asarray(rot_t, np.float64), np.asarray(trans_t, np.float64)
  world_rot = np.einsum("tij,tkjl->tkil", np.asarray(track_rot_Tx3x3, np.float64), rot_t)
  world_trans = (np.einsum("tij,tkj->tki", np.asarray(track_rot_Tx3x3, np.float64), trans_t)
                 + np.asarray(track_trans_Tx3, np.float64)[:, None])
  return world_rot, world_trans, tree


def _shading_inputs(rest_Vx3, faces_Fx3, weights_VxK, camera: FitCamera, frames_TxHxWx3, mask_HxW,
                    settings: SearchSettings, seed: int):
  """The shading score's points (rest positions, blend weights; padded to `num_shading`) and a dict of the rest:
  each point's rest normal turned towards the camera in frame 0 (where it was seen), frame-0 colour and shading,
  whether it is a point or padding, the light, and the frames in [0, 1]."""
  found = rigid.shading_points(rest_Vx3, faces_Fx3, camera, frames_TxHxWx3[0], mask_HxW, settings.num_shading,
                               seed)
  n, limit = len(found.face), settings.num_shading
  tri = np.asarray(faces_Fx3)[found.face]
  corners = np.asarray(rest_Vx3, np.float64)[tri]
  points = np.einsum("nj,njc->nc", found.bary, corners)
  # Eye-space normals turned towards the camera, taken back to the mesh's coordinates (n R for R^T n).
  view = np.asarray(camera.view_4x4, np.float32)
  normals = np.asarray(fitting.facing_normals(jnp.asarray(view), jnp.asarray(corners, jnp.float32))) @ view[:3, :3]

  def padded(array, fill=0.0):
    out = np.full((limit,) + array.shape[1:], fill, np.float32)
    out[:n] = array[:limit]
    return out
  weights = np.einsum("nj,njk->nk", found.bary, np.asarray(weights_VxK, np.float64)[tri])
  extra = {"normals": padded(normals), "template": padded(found.template), "shade0": padded(found.shade0, 1.0),
           # (no point counts where frame 0 does not tell the light: `rigid.ShadingPoints.light_known`)
           "on": padded(np.full(n, float(found.light_known))), "light": np.asarray(found.light, np.float32),
           "images": np.asarray(frames_TxHxWx3, np.uint8), "image_unit": proj.UNIT_NUMPY}
  return padded(points), padded(weights), {k: jnp.asarray(v) for k, v in extra.items()}


def _search(samples, sample_w, view, intrinsics, grids, track_rot, track_trans, track_px, track_alive, scale_px,
            tree: JointTree, settings: SearchSettings, shading: dict | None = None):
  # Every component is visited in every sweep (in the tree's order, so a parent before its children); the ones
  # the search does not turn are skipped.
  turned = np.isin(np.asarray(tree.order), tree.movable)
  schedule_k = np.tile(np.asarray(tree.order, np.int32), len(settings.scales))
  schedule_on = np.tile(turned, len(settings.scales))
  schedule_s = np.repeat(np.asarray(settings.scales, np.float32), len(tree.order))
  arrays = (jnp.asarray(tree.parents, jnp.int32), jnp.asarray(tree.order, jnp.int32),
            jnp.asarray(tree.pivots, jnp.float32), jnp.asarray(subtrees(tree.parents), jnp.float32),
            jnp.asarray(schedule_k), jnp.asarray(schedule_on), jnp.asarray(schedule_s))
  return _compiled(settings)(samples, sample_w, view, intrinsics, grids, track_rot, track_trans, track_px,
                             track_alive, scale_px, *arrays, shading=shading)


@functools.cache
def _compiled(settings: SearchSettings):
  angles = np.deg2rad(np.asarray(settings.angles_deg, np.float32))
  signed = np.concatenate([angles, -angles])  # (2A,)
  div = settings.grid_div

  use_shading = settings.shading_weight > 0

  def run(points_in, points_w, view, intrinsics, grids, track_rot, track_trans, track_px, track_alive, scale_px,
          parents, order, pivots, subtree, schedule_k, schedule_on, schedule_s, shading=None):
    gh, gw = grids.shape[1:]
    num_sh = shading["normals"].shape[0] if use_shading else 0
    num_tr = track_px.shape[1]
    num_s = points_in.shape[0] - num_tr - num_sh  # the surface samples, then the tracks, then the shading's

    def fk(local):
      return forward(local, parents, order, pivots)

    def shading_cost(eye_Nx3, px_N, py_N, normals_Nx3, to_eye, image):
      # Each point's normal in the eye's frame; it faces the camera where it points towards the eye (at the origin).
      normal = normals_Nx3 @ to_eye.T
      normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
      facing = (jnp.sum(normal * eye_Nx3, axis=-1) < 0).astype(jnp.float32)
      seen = proj.bilinear(image, jnp.stack([px_N, py_N], axis=-1), shading["image_unit"])
      r_sq = jnp.sum(jnp.square(fitting.shading_residuals(seen, normal, shading["template"], shading["shade0"],
                                                          shading["light"])), axis=-1)
      s_sq = settings.shading_scale * settings.shading_scale
      w = shading["on"] * facing
      return jnp.sum(w * r_sq / (r_sq + s_sq)) / jnp.maximum(jnp.sum(w), 1.0)

    def score(points, normals, g_rot, g_trans, grid, px_track, alive, image):
      # The tracked pose and the camera as one transform, unrolled (`proj.apply_rigid`).
      to_eye = view[:3, :3] @ g_rot
      eye = proj.apply_rigid(to_eye, view[:3, :3] @ g_trans + view[:3, 3], points, unrolled=True)
      depth = jnp.maximum(-eye[:, 2], 1e-4)
      px_all = intrinsics[2] + intrinsics[0] * eye[:, 0] / depth
      py_all = intrinsics[3] - intrinsics[1] * eye[:, 1] / depth
      tr = slice(num_s, num_s + num_tr)
      r_sq = jnp.square(px_all[tr] - px_track[:, 0]) + jnp.square(py_all[tr] - px_track[:, 1])
      track_cost = jnp.sum(alive * r_sq / (r_sq + scale_px * scale_px)) / jnp.maximum(jnp.sum(alive), 1.0)
      shade_cost = 0.0
      if use_shading:
        sh = slice(num_s + num_tr, None)
        shade_cost = shading_cost(eye[sh], px_all[sh], py_all[sh], normals, to_eye, image)
      px, py = px_all[:num_s], py_all[:num_s]
      ix = jnp.clip(jnp.floor(px / div), -1, gw).astype(jnp.int32)
      iy = jnp.clip(jnp.floor(py / div), -1, gh).astype(jnp.int32)
      inside = (ix >= 0) & (ix < gw) & (iy >= 0) & (iy < gh)
      cells = (iy + 1) * (gw + 2) + ix + 1
      occ = jnp.zeros((gh + 2) * (gw + 2), jnp.float32).at[cells].set(1.0).reshape(gh + 2, gw + 2)[1:-1, 1:-1]
      outside = jnp.sum(~inside)  # samples off the grid count as drawn outside the mask
      occ = _grown(occ)
      inter = jnp.sum(occ * grid)
      return (inter / (jnp.sum(jnp.maximum(occ, grid)) + outside) - settings.track_weight * track_cost
              - settings.shading_weight * shade_cost)

    scores = jax.vmap(score, in_axes=(0, 0, None, None, None, None, None, None))
    grids = _grown(grids)

    def frame(carry, inputs):
      prev = carry
      g_rot, g_trans, grid, px_track, alive, image = inputs

      def turn_one(i, local):
        k, scale = schedule_k[i], schedule_s[i]
        rot, trans = fk(local)
        rot_p, trans_p = rot[jnp.maximum(parents[k], 0)], trans[jnp.maximum(parents[k], 0)]
        axes = ((g_rot @ rot_p).T @ view[:3, :3].T).T  # the camera's axes in the parent's frame, (3, 3) rows
        rotvecs = (axes[:, None, :] * (signed * scale)[None, :, None]).reshape(-1, 3)
        turns = axis_angle_to_matrix(rotvecs)  # (C-1, 3, 3) in the parent's frame
        cands = jnp.concatenate([local[k][None], turns @ local[k]])
        # A turn moves the subtree's transforms by y -> A (y - q) + q (A = rot_p turn rot_p^T, q the joint), so a
        # sample blended from them moves to p + (A - I)(p_sub - m q): p its position, p_sub and m the part of its
        # blend and of its weight on the subtree. Two blends per step instead of one per candidate.
        mats = jnp.concatenate([rot.reshape(-1, 9), trans], axis=1)  # (K, 12)
        sub_w = points_w * subtree[k][None]
        blended = jnp.stack([points_w, sub_w]) @ mats  # (2, N, 12)
        per_sample = blended[..., :9].reshape(2, -1, 3, 3)
        moved = jnp.sum(per_sample * points_in[None, :, None, :], axis=-1) + blended[..., 9:]
        joint = rot_p @ pivots[k] + trans_p
        about = moved[1] - jnp.sum(sub_w, axis=1)[:, None] * joint[None]
        delta = jnp.einsum("ij,cjk,lk->cil", rot_p, turns, rot_p) - jnp.eye(3, dtype=rot.dtype)[None]
        shifts = proj.apply_rigid(delta, jnp.zeros(delta.shape[:1] + (3,)), about, unrolled=True)  # (C-1, N, 3)
        points = moved[0][None] + jnp.concatenate([jnp.zeros((1,) + about.shape, about.dtype), shifts])
        normals = jnp.zeros((cands.shape[0], 0, 3))
        if use_shading:
          # A normal turns with the linear part of the blend: L n + (A - I) L_sub n, L_sub the subtree's share.
          lin = per_sample[:, -num_sh:] @ shading["normals"][None, :, :, None]  # (2, S, 3, 1)
          own, sub = lin[0, ..., 0], lin[1, ..., 0]
          normals = own[None] + jnp.concatenate([jnp.zeros((1,) + sub.shape, sub.dtype),
                                                 jnp.einsum("cij,sj->csi", delta, sub)])
        gain = scores(points, normals, g_rot, g_trans, grid, px_track, alive, image)
        cos = (jnp.einsum("cij,ij->c", cands, prev[k]) - 1.0) / 2.0
        turn = jnp.arccos(jnp.clip(cos, -1.0, 1.0))
        objective = gain - settings.turn_cost * turn - settings.margin * (jnp.arange(cands.shape[0]) > 0)
        return local.at[k].set(cands[jnp.argmax(objective)])

      def step(i, local):
        return jax.lax.cond(schedule_on[i], turn_one, lambda _, x: x, i, local)

      local = jax.lax.fori_loop(0, len(schedule_k), step, prev)
      rot, trans = fk(local)
      return local, (rot, trans)

    eye3 = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (len(parents), 3, 3))
    images = shading["images"][1:] if use_shading else jnp.zeros((grids.shape[0] - 1, 0))
    _, (rot, trans) = jax.lax.scan(frame, eye3, (track_rot[1:], track_trans[1:], grids[1:], track_px[1:],
                                                 track_alive[1:], images))
    rest_rot, rest_trans = fk(eye3)
    return (jnp.concatenate([rest_rot[None], rot]), jnp.concatenate([rest_trans[None], trans]))

  return xla.jit(run)

