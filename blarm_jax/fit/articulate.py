"""Articulation: every component's motion in every frame and the skinning weights, fitted to the video.

The unknowns are, per frame t and component k, a world rigid transform G_tk (root-relative transforms are
read off at the end: the root is the global track, each component root^-1 G_tk), and one set of skinning logits
per welded vertex (softmax over components), starting from the network's. Vertices are x_tv = sum_k w_vk G_tk X_v.
All frames are optimized together with Adam, the objective the sum of:
- tracks: surface points followed by optical flow must project onto their tracks (robust);
- inside: every surface sample (visible or not) must project inside the observed mask (a hinge on the mask's
  signed distance): the silhouette is the projection of the whole object, so this needs no visibility;
- coverage: every point of the observed outline must lie within a pixel of the mesh's projected outline. That
  outline is made of the mesh's occluding contour edges (an edge between a face turned towards the camera and one
  turned away, or a border edge); the distance is to the nearest projected contour segment, exact to the pixel,
  so the true pose pays nothing but the half pixel between an outline pixel's centre and the outline (distances
  to surface samples pay the gaps between samples: with 1024 of them, the true pose paid most of the objective).
  The candidate edges of each frame are the contour edges of the current animation and those near it (both
  faces within `contour_band` of edge-on), up to `num_contour`, chosen again every `contour_every` steps, and
  with them each outline point's nearest few of those (`num_near` contours and `num_near_other` edges near
  being one); which of them are contours is decided again at every step;
- colour: tracked points keep the colour they had where they were seeded;
- shading (`shading_weight`; 0 turns it off): surface points seen in frame 0 (on a pixel grid, textured or not)
  must show, where they are seen in frame t, their frame-0 colour times the ratio of their Lambert shading at t
  and at 0 (`ops.fitting.lambert`, one directional light plus ambient estimated from frame 0, whose pose is
  exact; the normals a renderer draws there from the input's own vertices, `ops.fitting.smooth_normals`, given
  `prepare`'s `normal_groups`, else their faces', turned towards the camera). Silhouettes and tracks cannot tell a
  part turned towards the camera from its mirror turned away; the shading can. Which points frame t sees is decided
  from a face-id render of the current animation whenever the contour candidates are chosen;
- image edges (`image_edge_weight`; 0, the default: measured and not kept): the visible points of the mesh's occluding
  contours, the outline's and those inside it where a part passes in front of another, must lie on edges of the
  frame (Canny), a robust cost of the distance to the nearest one (the silhouette terms see the outline only; a
  limb drawn across the body leaves the silhouette as it is). Each candidate contour edge's midpoint is visible
  where the face-id render of the current animation shows nothing nearer the camera at its pixel, decided when
  the candidates are chosen;
- in vertex space: closeness to the starting animation and temporal smoothness (second differences), and the
  logits' closeness to the network's. Regularizing vertices, not parameters: two components (or root and
  component) can trade a motion without moving any vertex.
Frame 0 is held at the identity (the mesh is frame 0).

`articulate_sequential` grows the articulation a frame at a time instead (windows of the last frames, the earlier
ones held, frames not yet reached weighted 0 so that every window has one shape), with two more terms: the whole
object's mean depth near the tracked rigid pose's (the image does not see a frame scaled about the camera's
centre, and the rounds would drift along the line of sight), and every component's motion of the whole mesh near
the blend ("follow": a component that moves few vertices is otherwise left to Adam's steps, which do not shrink
with its gradient).

The arrays that grow with the mesh (vertices, faces, edges, tracks, shading points) are padded to a few sizes
(`xla.bucket`), their padding weighted 0, so that meshes of similar sizes share the compiled programs (within one
process, and across runs through the command line's compilation cache, `blarm_jax.compile_cache`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from blarm_jax.fit.camera import FitCamera
from blarm_jax.fit.observe import Observations, outline_points
from blarm_jax.fit import observe, rigid, xla
from blarm_jax.fit.rigid import RigidTrack
from blarm_jax.geometry import blend_world
from blarm_jax.io import mesh as mesh_io
from blarm_jax.ops import fitting
from blarm_jax.ops import projection as proj
from blarm_jax.render.face_ids import face_id_chunks


@dataclasses.dataclass(frozen=True)
class ArticulationSettings:
  steps: int = 150
  learning_rate: float = 0.01
  logit_learning_rate: float = 0.05
  num_samples: int = 1024  # surface samples of the inside term
  num_contour: int = 512  # candidate contour edges per frame of the coverage term
  contour_every: int = 50  # steps between choices of the candidates
  contour_band: float = 0.5  # |cos| of the angle between a face's normal and its line of sight
  num_outline: int = 256  # observed outline points per frame of the coverage term
  # Each outline point measures against its nearest this many candidate edges that are contours of the animation
  # they were chosen at, and `num_near_other` more of those that are not (yet), picked with the candidates (so at
  # that animation the coverage is the one over them all; 0: against every candidate at every step).
  num_near: int = 16
  num_near_other: int = 8
  track_scale_px: float = 2.0  # per 256 px of image height
  track_weight: float = 1.0
  inside_weight: float = 1.0
  coverage_weight: float = 1.0
  coverage_tolerance_px: float = 0.75
  colour_weight: float = 20.0
  colour_scale: float = 0.1
  prior_weight: float = 1e3  # per unit-box unit^2 of vertex displacement from the start, per vertex and frame
  smooth_weight: float = 1e4
  # "vertices": second differences of the blended vertices; "screw": of each component's motion, measured on its
  # vertices (`ops.fitting.constant_velocity_cost`: zero for a steady turn, whose vertices accelerate).
  smoothness: str = "vertices"
  logit_weight: float = 0.1
  edge_weight: float = 1e5  # per unit-box unit^2 of edge length change, per edge and frame
  # A change of an edge's length up to this fraction of its rest length is free (a skinned character's own blend
  # stretches its edges near the joints: in the Fox's walk a tenth of them by more than 18%); 0: every change pays.
  edge_tolerance: float = 0.0
  max_tracks: int = 2048
  # Per frame and point of the robust squared RGB residual (the Geman-McClure cost saturates at the weight); 0: off.
  shading_weight: float = 2000.0
  shading_scale: float = 0.1  # Geman-McClure scale of the squared RGB residual in [0, 1] units
  num_shading: int = 1024  # surface points of the shading term
  # They lie where frame 0's 3x3 pixels about them show only faces within this angle of theirs
  # (`rigid.smooth_pixels`: away from the outline and the mesh's creases); 0: anywhere.
  shading_crease_deg: float = 0.0
  # The weights of `scheduled_terms` in each round of `contour_every` steps are their settings times this (rounds
  # past its end: the last factor; empty: 1): strong first, then weaker (started at the truth, the full smoothness
  # and edge terms pull a fast object or a skinned character away from it). Off: (1, 0.3, 0.1) moved the
  # benchmark both ways and failed the 5% rule on two more windows (docs/FITTING.md).
  regularizer_schedule: tuple = ()
  scheduled_terms: tuple = ("smooth_weight", "edge_weight")
  # Per frame and visible contour edge of the Geman-McClure cost of its midpoint's distance to the nearest edge of
  # the frame (module docstring), in pixels^2 per 256 of image height; 0: off. Measured and not kept
  # (docs/FITTING.md, "Image edges in the articulation"): at 200 every real clip of the benchmark ended farther
  # from the truth; at 20 it moved them by under 0.001 and the synthetic objects by less than the seed does.
  image_edge_weight: float = 0.0
  image_edge_scale_px: float = 2.0  # the Geman-McClure scale, per 256 px of image height
  image_edge_depth_tol: float = 0.03  # unit-box units nearer the camera than a midpoint that hide it
  # The vertex-space terms (closeness to the start, smoothness, the logits' closeness) weigh each vertex by this
  # count over the mesh's, as if it had this many vertices; 0: each vertex 1, so a finer mesh of the same shape
  # holds its start harder. Measured and not kept: at 290, the demo's fox split finer did worse, not better
  # (docs/FITTING.md, "Mesh resolution").
  vertex_reference: int = 0


@dataclasses.dataclass
class Articulation:
  rotations: np.ndarray  # (T, K, 3, 3) world transform of each component
  translations: np.ndarray  # (T, K, 3)
  weights: np.ndarray  # (V, K) softmax of the fitted logits
  vertices: np.ndarray  # (T, V, 3)
  losses: dict


def padded_columns(array_TxN, size: int, fill=0) -> np.ndarray:
  """(T, size, ...): `array` padded along its second axis (`xla.pad_rows`: with `fill`, or copies of its first
  column where `fill` is None)."""
  return np.swapaxes(xla.pad_rows(np.swapaxes(np.asarray(array_TxN), 0, 1), size, fill=fill), 0, 1)


def padded_vertices(verts_TxVx3, data: dict) -> np.ndarray:
  """(T, V', 3) float32: an animation of the mesh's vertices padded to the vertex count `prepare` chose (copies of
  vertex 0, weighted 0 wherever vertices are summed)."""
  return padded_columns(np.asarray(verts_TxVx3, np.float32), data["vert_w"].shape[0], fill=None)


def blend(rot_TxKx3x3, trans_TxKx3, weights_VxK, verts_Vx3):
  """World LBS of every frame, moving the vertices by each component and then blending the positions (the
  order the fit's figures were measured with; `ops.skinning.blend_world` blends the transforms first, which
  differs in the last float32 bits and, through the optimization, in the third decimal of its result)."""
  moved = jnp.einsum("tkij,vj->tkvi", rot_TxKx3x3, verts_Vx3) + trans_TxKx3[:, :, None, :]
  return jnp.einsum("vk,tkvi->tvi", weights_VxK, moved)


def data_terms(verts_TxVx3, data: dict, hyper: dict) -> dict:
  """The image terms of a vertex animation (module docstring): a dict of scalars. Frame 0 counts for tracks only."""
  faces = data["faces"]
  frame_mask = (jnp.arange(verts_TxVx3.shape[0]) > 0).astype(jnp.float32)
  track_w = data["track_w"]
  if "frame_w" in data:  # a window of the sequential articulation: frames not yet reached count 0
    frame_mask = frame_mask * data["frame_w"]
    track_w = track_w * data["frame_w"][:, None]

  def surface(face, bary):
    return jnp.einsum("nc,tncd->tnd", bary, verts_TxVx3[:, faces[face]])
  pix = jax.vmap(lambda p: fitting.pixels_of(data["view"], data["intrinsics"], p))
  tracked = pix(surface(data["track_face"], data["track_bary"]))
  samples = pix(surface(data["sample_face"], data["sample_bary"]))
  r_track = jnp.sum(jnp.square(tracked - data["track_pixels"]), axis=-1)
  track = jnp.sum(track_w * proj.geman_mcclure(r_track, hyper["track_scale"])) * hyper["track_weight"]
  colours = jax.vmap(proj.bilinear, (0, 0, None))(data["images"], tracked, data["image_unit"])
  r_colour = jnp.sum(jnp.square(colours - data["track_template"][None]), axis=-1)
  colour = jnp.sum(track_w * proj.geman_mcclure(r_colour, hyper["colour_scale"])) * hyper["colour_weight"]
  inside_d = jax.vmap(lambda f, p: proj.bilinear(f[..., None], p)[:, 0])(data["sdf"], samples)
  inside = jnp.sum(frame_mask[:, None] * jnp.square(jax.nn.relu(inside_d + 0.5))) * hyper["inside_weight"]
  segments = contour_segments(verts_TxVx3, data)
  # Each outline point against its own nearest candidates where `with_contours` picked them, else against all.
  nearest = jax.vmap(fitting.nearest_segment_distance)(data["outline"], *segments, data.get("outline_near"))
  coverage = jnp.sum(data["outline_w"] * frame_mask[:, None]
                     * jnp.square(jax.nn.relu(nearest - hyper["coverage_tol"]))) * hyper["coverage_weight"]
  terms = {"track": track, "colour": colour, "inside": inside, "coverage": coverage}
  if "contour_visible" in data:
    terms["image_edge"] = image_edge_cost(segments, data, hyper, frame_mask)
  if "shade_face" in data:
    terms["shading"] = shading_cost(verts_TxVx3, data, hyper, frame_mask)
  return terms


def shading_cost(verts_TxVx3, data: dict, hyper: dict, frame_mask=None):
  """The shading term (module docstring): robust squared RGB residuals of the points each frame t > 0 sees
  (`frame_mask`: each frame's weight; None: 0 for frame 0, 1 for the others)."""
  faces = data["faces"][data["shade_face"]]
  points = jnp.einsum("nc,tncd->tnd", data["shade_bary"], verts_TxVx3[:, faces])
  if "normal_groups" in data:
    normals = fitting.smooth_normals(data["view"], verts_TxVx3, data["faces"], data["normal_groups"],
                                     data["shade_face"], data["shade_bary"])
  else:
    normals = fitting.facing_normals(data["view"], verts_TxVx3[:, faces])
  pixels = jax.vmap(lambda p: fitting.pixels_of(data["view"], data["intrinsics"], p))(points)
  colours = jax.vmap(proj.bilinear, (0, 0, None))(data["images"], pixels, data["image_unit"])
  residual = jnp.sum(jnp.square(fitting.shading_residuals(colours, normals, data["shade_template"][None],
                                                          data["shade_s0"][None], data["light"])), axis=-1)
  if frame_mask is None:
    frame_mask = (jnp.arange(verts_TxVx3.shape[0]) > 0).astype(jnp.float32)
  return jnp.sum(frame_mask[:, None] * data["shade_visible"] * proj.geman_mcclure(residual, hyper["shading_scale"])
                 ) * hyper["shading_weight"]


def facing(verts_TxVx3, faces_Fx3, eye_3):
  """(T, F): the cosine between each face's normal and the line of sight from the eye to its centroid."""
  corners = verts_TxVx3[:, faces_Fx3]
  normal = jnp.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])
  sight = corners.mean(axis=2) - eye_3[None, None, :]
  return jnp.sum(normal * sight, axis=-1) / jnp.maximum(
      jnp.linalg.norm(normal, axis=-1) * jnp.linalg.norm(sight, axis=-1), 1e-12)


_facing = xla.jit(facing)


@xla.jit(static_argnames=("count", "other"))
def _near_outline(verts_TxVx3, data: dict, count: int, other: int):
  """(T, Q, count + other) the candidate edges (`contour_edges`' columns) nearest each observed outline point: the
  `count` nearest of those that are contours of `verts`, then the `other` nearest of the other valid ones."""
  start, end, contour = contour_segments(verts_TxVx3, data)

  def nearest(valid_TxP, n):
    return jax.vmap(functools.partial(fitting.nearest_segments, count=n))(data["outline"], start, end, valid_TxP)
  picked = [nearest(contour, count)] + ([nearest(data["contour_valid"] & ~contour, other)] if other > 0 else [])
  return jnp.concatenate(picked, axis=-1)


def is_contour(cos_x2, border):
  """Whether an edge is an occluding contour: a border edge, or its two faces' `facing` cosines of opposite signs
  (numpy or jnp arrays, (..., 2) and (...))."""
  return border | (cos_x2[..., 0] * cos_x2[..., 1] <= 0)


def contour_segments(verts_TxVx3, data):
  """The frame's candidate edges (module docstring, coverage) projected: their ends' pixels (T, P, 2) twice, and
  whether each is an occluding contour of the current vertices (T, P) bool, read off them without gradient."""
  cos_TxF = jax.lax.stop_gradient(facing(verts_TxVx3, data["faces"], data["eye"]))
  cand_TxP = data["contour_edges"]
  faces_TxPx2 = data["edge_faces"][cand_TxP]
  cos_TxPx2 = jnp.take_along_axis(cos_TxF[:, None, :], jnp.maximum(faces_TxPx2, 0).reshape(len(cand_TxP), 1, -1),
                                  axis=2).reshape(faces_TxPx2.shape)
  contour = data["contour_valid"] & is_contour(cos_TxPx2, faces_TxPx2[..., 1] < 0)
  ends_TxPx2 = data["edges"][cand_TxP]
  pix = jax.vmap(lambda p: fitting.pixels_of(data["view"], data["intrinsics"], p))
  start = pix(jnp.take_along_axis(verts_TxVx3, ends_TxPx2[..., 0:1], axis=1))
  end = pix(jnp.take_along_axis(verts_TxVx3, ends_TxPx2[..., 1:2], axis=1))
  return start, end, contour


def image_edge_cost(segments: tuple, data: dict, hyper: dict, frame_mask):
  """The image-edge term (module docstring) of the projected candidate edges (`contour_segments`): over the frames
  (`frame_mask`: each one's weight) and the candidates that are contours now and were seen when chosen
  (`contour_visible`), the robust cost of their midpoints' distance to the frame's nearest edge
  (`fitting.distance_map_cost`)."""
  start, end, contour = segments
  weights = frame_mask[:, None] * data["contour_visible"] * contour.astype(jnp.float32)
  return jnp.sum(jax.vmap(fitting.distance_map_cost, in_axes=(0, 0, 0, None))(
      data["edge_distance"], 0.5 * (start + end), weights, hyper["image_edge_scale"])) * hyper["image_edge_weight"]


def edge_faces(faces_Fx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The mesh's edges (E, 2), sorted, and the two faces on each (E, 2): -1 for the second of a border edge (an
  edge on more than two faces keeps the first two)."""
  faces = np.asarray(faces_Fx3, np.int64)
  pairs = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
  owner = np.tile(np.arange(len(faces)), 3)
  edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
  inverse = inverse.reshape(-1)
  order = np.argsort(inverse, kind="stable")
  first = np.searchsorted(inverse[order], np.arange(len(edges)))
  count = np.bincount(inverse, minlength=len(edges))
  out = np.full((len(edges), 2), -1, np.int64)
  out[:, 0] = owner[order[first]]
  two = count >= 2
  out[two, 1] = owner[order[first[two] + 1]]
  return edges, out


def with_contours(data: dict, verts_TxVx3: np.ndarray, settings: ArticulationSettings,
                  camera: FitCamera | None = None) -> dict:
  """`data` with the coverage term's candidate edges for an animation near `verts` (module docstring): per frame
  its contour edges, then the edges whose faces are nearest edge-on (within `contour_band`), up to `num_contour`;
  and, with the shading term on and `camera` given, which of its points each frame of `verts` sees."""
  padded = jnp.asarray(padded_vertices(verts_TxVx3, data))
  cos_TxF = np.asarray(_facing(padded, data["faces"], data["eye"]))
  ef = np.asarray(data["edge_faces"])
  cos_TxEx2 = cos_TxF[:, np.maximum(ef, 0)]
  contour = is_contour(cos_TxEx2, (ef[:, 1] < 0)[None])
  score = np.where(contour, -1.0, np.abs(cos_TxEx2).min(axis=-1))
  score = np.where(np.asarray(data["edge_w"])[None] > 0, score, np.inf)  # padding is never a candidate
  limit = settings.num_contour
  order = np.argsort(score, axis=1, kind="stable")[:, :limit]
  valid = np.take_along_axis(score, order, axis=1) <= settings.contour_band
  if order.shape[1] < limit:  # fewer edges than candidates: padded, invalid
    pad = limit - order.shape[1]
    order = np.pad(order, ((0, 0), (0, pad)))
    valid = np.pad(valid, ((0, 0), (0, pad)))
  out = {**data, "contour_edges": jnp.asarray(order, jnp.int32), "contour_valid": jnp.asarray(valid)}
  if 0 < settings.num_near and settings.num_near + settings.num_near_other < limit:
    keys = ("faces", "eye", "edge_faces", "edges", "view", "intrinsics", "outline", "contour_edges", "contour_valid")
    out["outline_near"] = _near_outline(padded, {k: out[k] for k in keys}, settings.num_near,
                                        settings.num_near_other)
  # What each frame's face-id render sees, a few frames at a time (`face_id_chunks`: a long video's renders at
  # once would take gigabytes).
  shade = "shade_face" in data and camera is not None
  edge = "edge_distance" in data
  shade_seen, edge_seen = [], []
  if camera is not None and (shade or edge):
    verts = np.asarray(verts_TxVx3, np.float32)
    ends = np.asarray(data["edges"])[order]
    for frames, *rendered in face_id_chunks(verts, np.asarray(data["faces"]), camera.render_camera(), camera.width,
                                            camera.height):
      if shade:
        shade_seen.append(shading_visibility(verts[frames], data, camera, tuple(rendered)))
      if edge:
        edge_seen.append(contour_visibility(verts_TxVx3[frames], np.asarray(data["faces"]), ends[frames], camera,
                                            tuple(rendered), settings.image_edge_depth_tol))
  if shade:
    out["shade_visible"] = jnp.concatenate(shade_seen) * data["shade_w"][None]
  if edge:
    seen = np.concatenate(edge_seen) if edge_seen else np.ones(order.shape, np.float32)
    out["contour_visible"] = jnp.asarray(seen * valid)
  return out


def contour_visibility(verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, ends_TxPx2: np.ndarray, camera: FitCamera,
                       rendered: tuple, depth_tol: float) -> np.ndarray:
  """(T, P) float: whether each edge's midpoint is seen in its frame's face-id render (`rendered`: faces and
  barycentrics per pixel): nothing drawn at its pixel nearer the camera than it by more than `depth_tol` (a
  contour edge's own faces, or the surface behind it, or nothing at all, as on the outline)."""
  verts = np.asarray(verts_TxVx3, np.float64)
  faces = np.asarray(faces_Fx3)
  face_ids, barys = rendered
  out = np.zeros(ends_TxPx2.shape[:2], np.float32)
  for t in range(len(verts)):
    mid = 0.5 * (verts[t][ends_TxPx2[t, :, 0]] + verts[t][ends_TxPx2[t, :, 1]])
    depth, seen_face, seen_depth = rigid.seen_at(mid, verts[t], faces, camera, face_ids[t], barys[t])
    out[t] = (seen_face < 0) | (seen_depth > depth - depth_tol)
  return out


def shading_visibility(verts_TxVx3: np.ndarray, data: dict, camera: FitCamera, rendered: tuple | None = None
                       ) -> jnp.ndarray:
  """(T, N) float: whether each frame's face-id render of `verts` (`rendered`, or made here) sees each point of the
  shading term."""
  verts = np.asarray(verts_TxVx3, np.float32)
  faces = np.asarray(data["faces"])
  if rendered is None:  # a few frames at a time
    return jnp.concatenate([shading_visibility(verts[frames], data, camera, tuple(chunk))
                            for frames, *chunk in face_id_chunks(verts, faces, camera.render_camera(), camera.width,
                                                                 camera.height)])
  face_ids, barys = rendered
  face, bary = np.asarray(data["shade_face"]), np.asarray(data["shade_bary"])
  return jnp.asarray(np.stack([rigid.visible(face, bary, verts[t], faces, camera, face_ids[t], barys[t])
                               for t in range(len(verts))]), jnp.float32)


def _optimizer(hyper) -> optax.GradientTransformation:
  return optax.multi_transform({"xi": optax.adam(hyper["lr"]), "logits": optax.adam(hyper["logit_lr"])},
                               {"xi": "xi", "logits": "logits"})


@xla.jit
def _init(params, hyper):
  return _optimizer(hyper).init(params)


def transforms(xi_TxKx6, start_rot, start_trans, verts, vert_w, free_T=None):
  """World transforms (T, K, 3, 3), (T, K, 3) of the motion `xi` from the start (each turn about the mesh's
  centre; frame 0 stays at the start, and so does every frame whose `free_T` is 0)."""
  frame_mask = (jnp.arange(start_rot.shape[0]) > 0).astype(jnp.float32) if free_T is None else free_T
  rot_d, tau = proj.pose_from_vector(xi_TxKx6 * frame_mask[:, None, None])
  center = (jnp.sum(vert_w[:, None] * verts, axis=0) / jnp.sum(vert_w))[None, None]
  rot = rot_d @ start_rot
  trans = jnp.einsum("tkij,tkj->tki", rot_d, start_trans - center) + center + tau * frame_mask[:, None, None]
  return rot, trans


def objective_terms(params, start_verts, logits0_VxK, start_rot, start_trans, verts, data, hyper,
                    smoothness: str = "vertices", edge_tolerance: float = 0.0) -> dict:
  """The articulation's objective (module docstring) at `params` (xi: (T, K, 6) motion from the start, logits:
  (V, K)), term by term; `start_verts` is the start's blend. Padded vertices and edges (`prepare`) count 0."""
  vert_w = data["vert_w"]  # 1 for a vertex of the mesh, 0 for padding
  rot, trans = transforms(params["xi"], start_rot, start_trans, verts, vert_w, data.get("free_w"))
  weights = jax.nn.softmax(params["logits"], axis=-1)
  verts_t = blend(rot, trans, weights, verts)
  terms = data_terms(verts_t, data, hyper)
  # (In this order: the order of the traced operations moves the result in its last bits.)
  accel = verts_t[2:] - 2.0 * verts_t[1:-1] + verts_t[:-2]
  reached = data.get("frame_w")  # a window of the sequential articulation: frames not yet reached count 0
  if reached is None:
    terms["prior"] = hyper["prior_weight"] * jnp.sum(vert_w[None, :, None] * jnp.square(verts_t - start_verts))
  else:
    terms["prior"] = hyper["prior_weight"] * jnp.sum(reached[:, None, None] * vert_w[None, :, None]
                                                     * jnp.square(verts_t - start_verts))
  if smoothness == "screw":
    smooth = fitting.constant_velocity_cost(rot, trans, fitting.second_moments(weights * vert_w[:, None], verts))
  elif reached is not None:  # second differences of frames all reached
    smooth = jnp.sum((reached[2:] * reached[1:-1] * reached[:-2])[:, None, None] * vert_w[None, :, None]
                     * jnp.square(accel))
  else:
    smooth = jnp.sum(vert_w[None, :, None] * jnp.square(accel))
  terms["smooth"] = hyper["smooth_weight"] * smooth
  if reached is None:
    terms["edge"] = hyper["edge_weight"] * fitting.edge_length_cost(verts_t, verts, data["edges"], edge_tolerance,
                                                                    data["edge_w"])
  else:
    per_frame = jax.vmap(lambda v: fitting.edge_length_cost(v[None], verts, data["edges"], edge_tolerance,
                                                            data["edge_w"]))(verts_t)
    terms["edge"] = hyper["edge_weight"] * jnp.sum(reached * per_frame)
  terms["logit"] = hyper["logit_weight"] * jnp.sum(vert_w[:, None] * jnp.square(params["logits"] - logits0_VxK))
  if "follow_weight" in hyper:  # each component's motion of the whole mesh near the blend (module docstring)
    moved = jnp.einsum("tkij,vj->tkvi", rot, verts) + trans[:, :, None, :]
    apart = jnp.sum(vert_w[None, None, :, None] * jnp.square(moved - verts_t[:, None]), axis=(1, 2, 3))
    terms["follow"] = hyper["follow_weight"] * jnp.sum(apart if reached is None else reached * apart)
  if "target_depth" in data:  # each free frame's mean vertex depth held to a target (the tracked rigid pose's)
    free = data.get("free_w", (jnp.arange(verts_t.shape[0]) > 0).astype(jnp.float32))
    depth = jnp.einsum("tvi,i->tv", verts_t, data["view"][2, :3]) + data["view"][2, 3]
    mean_depth = jnp.sum(vert_w[None] * depth, axis=1) / jnp.sum(vert_w)
    terms["depth"] = hyper["depth_weight"] * jnp.sum(free * jnp.square(mean_depth - data["target_depth"]))
  return terms


@xla.jit(static_argnames=("steps", "smoothness", "edge_tolerance"))
def _optimize(params, state, logits0_VxK, start_rot, start_trans, verts, data, hyper, steps: int,
              smoothness: str = "vertices", edge_tolerance: float = 0.0):
  """`steps` Adam steps from `params` (xi: (T, K, 6) motion from the start, logits: (V, K)) and the optimizer's
  state; returns the new params and state, the motion, weights and vertices, the terms before and after, and the
  objective at every step."""
  start_verts = blend(start_rot, start_trans, jax.nn.softmax(logits0_VxK, axis=-1), verts)

  def loss_terms(params):
    return objective_terms(params, start_verts, logits0_VxK, start_rot, start_trans, verts, data, hyper,
                           smoothness, edge_tolerance)

  def total(params):
    terms = loss_terms(params)
    return sum(terms.values()), terms

  optimizer = _optimizer(hyper)

  def step(carry, _):
    params, state = carry
    (value, _), grads = jax.value_and_grad(total, has_aux=True)(params)
    updates, state = optimizer.update(grads, state, params)
    return (optax.apply_updates(params, updates), state), value

  _, first_terms = total(params)
  (params, state), values = jax.lax.scan(step, (params, state), None, length=steps)
  _, final_terms = total(params)
  rot, trans = transforms(params["xi"], start_rot, start_trans, verts, data["vert_w"], data.get("free_w"))
  weights = jax.nn.softmax(params["logits"], axis=-1)
  return params, state, rot, trans, weights, blend(rot, trans, weights, verts), first_terms, final_terms, values


def prepare(verts_Vx3, faces_Fx3, camera: FitCamera, obs: Observations, track: RigidTrack,
            settings: ArticulationSettings, seed: int = 0, normal_groups_Fx3: np.ndarray | None = None
            ) -> tuple[dict, dict]:
  """The observation arrays and the weights of the terms, as the jitted functions take them.

  `normal_groups`: each face corner's vertex in the mesh as the input gives it (`weld.normal_groups`), so that the
  shading term draws the smooth normals a renderer draws from it (`ops.fitting.smooth_normals`); None: each
  point's face's normal."""
  rng = np.random.default_rng(seed)
  px = camera.height / 256.0
  _, _, sample_face, sample_bary = mesh_io.sample_surface(verts_Vx3, faces_Fx3, settings.num_samples, seed=seed)
  # Tracks seeded in frame 0 are tied to the mesh exactly; later ones only as well as the rigid pose was.
  keep = np.nonzero(track.track_born == 0)[0][:settings.max_tracks]
  outline = [outline_points(m, settings.num_outline, rng) for m in obs.masks]
  edges, faces_of_edge = edge_faces(faces_Fx3)
  view = np.asarray(camera.view_4x4, np.float64)
  eye = -view[:3, :3].T @ view[:3, 3]
  # Padded (module docstring): vertices and edges by copies of the first (weighted 0), faces by degenerate ones
  # (no pixel, no edge), tracks by dead ones.
  num_v, num_e = len(verts_Vx3), len(edges)
  size_e = xla.bucket(num_e)
  # The track count varies with the video, not only with the mesh: two sizes per octave (padding to `max_tracks`
  # cost 0.5 s an articulation for 421 tracks).
  size_n = min(xla.bucket(len(keep), 256, per_octave=2), max(settings.max_tracks, len(keep)))
  data = {
      "edge_faces": jnp.asarray(xla.pad_rows(faces_of_edge, size_e), jnp.int32),
      "eye": jnp.asarray(eye, jnp.float32),
      "faces": jnp.asarray(xla.pad_rows(faces_Fx3, xla.bucket(len(faces_Fx3)), fill=0), jnp.int32),
      "edges": jnp.asarray(xla.pad_rows(edges, size_e), jnp.int32),
      "edge_w": jnp.asarray(xla.pad_rows(np.ones(num_e, np.float32), size_e, fill=0.0)),
      "vert_w": jnp.asarray(xla.pad_rows(np.ones(num_v, np.float32), xla.bucket(num_v), fill=0.0)),
      "sample_face": jnp.asarray(sample_face, jnp.int32), "sample_bary": jnp.asarray(sample_bary),
      "track_face": jnp.asarray(xla.pad_rows(track.tracks.face[keep], size_n, 0), jnp.int32),
      "track_bary": jnp.asarray(xla.pad_rows(track.tracks.bary[keep], size_n, 1.0 / 3.0), jnp.float32),
      "track_pixels": jnp.asarray(padded_columns(track.track_pixels[:, keep], size_n)),
      "track_w": jnp.asarray(padded_columns(track.track_alive[:, keep], size_n), jnp.float32),
      "track_template": jnp.asarray(xla.pad_rows(track.tracks.template[keep], size_n, 0.0), jnp.float32),
      "images": jnp.asarray(obs.frames, jnp.uint8), "image_unit": proj.unit_jax(),
      "sdf": jnp.asarray(obs.signed_distance),
      "outline": jnp.asarray(np.stack([o[0] for o in outline])),
      "outline_w": jnp.asarray(np.stack([o[1] for o in outline])),
      "view": jnp.asarray(camera.view_4x4, jnp.float32), "intrinsics": jnp.asarray(camera.intrinsics, jnp.float32)}
  extra = {}
  shading = None if settings.shading_weight <= 0 else shading_points(verts_Vx3, faces_Fx3, camera, obs, settings, seed,
                                                                     normal_groups_Fx3)
  if shading is not None:  # (None where frame 0 does not tell the light: the term left out)
    data.update(shading)
    if normal_groups_Fx3 is not None:  # padded as the faces are: degenerate faces add nothing to group 0
      data["normal_groups"] = jnp.asarray(xla.pad_rows(np.asarray(normal_groups_Fx3), data["faces"].shape[0], fill=0),
                                          jnp.int32)
    extra = {"shading_weight": settings.shading_weight, "shading_scale": settings.shading_scale}
  if settings.image_edge_weight > 0:
    data["edge_distance"] = jnp.asarray(np.stack([observe.edge_distance(g) for g in obs.grey]))
    extra.update(image_edge_weight=settings.image_edge_weight, image_edge_scale=settings.image_edge_scale_px * px)
  per_vertex = settings.vertex_reference / num_v if settings.vertex_reference > 0 else 1.0
  hyper = {"track_scale": settings.track_scale_px * px, "track_weight": settings.track_weight,
           "inside_weight": settings.inside_weight, "coverage_weight": settings.coverage_weight,
           "coverage_tol": settings.coverage_tolerance_px * px, "colour_weight": settings.colour_weight,
           "colour_scale": settings.colour_scale, "prior_weight": settings.prior_weight * per_vertex,
           "smooth_weight": settings.smooth_weight * per_vertex, "edge_weight": settings.edge_weight,
           "logit_weight": settings.logit_weight * per_vertex,
           "lr": settings.learning_rate, "logit_lr": settings.logit_learning_rate, **extra}
  return data, {k: jnp.float32(v) for k, v in hyper.items()}


def shading_points(verts_Vx3, faces_Fx3, camera: FitCamera, obs: Observations, settings: ArticulationSettings,
                   seed: int = 0, normal_groups_Fx3: np.ndarray | None = None) -> dict | None:
  """The shading term's arrays (`rigid.shading_points` of frame 0), every point taken as seen in every frame until
  `with_contours` decides again; None where frame 0's normals do not tell the light (`ShadingPoints.light_known`)."""
  points = rigid.shading_points(verts_Vx3, faces_Fx3, camera, obs.frames[0], obs.masks[0], settings.num_shading,
                                seed, crease_deg=settings.shading_crease_deg, normal_groups_Fx3=normal_groups_Fx3)
  if not points.light_known:
    return None
  size = xla.bucket(len(points.face), settings.num_shading)  # padded by points of face 0 never seen
  on = xla.pad_rows(np.ones(len(points.face), np.float32), size, fill=0.0)
  return {"shade_face": jnp.asarray(xla.pad_rows(points.face, size, 0), jnp.int32),
          "shade_bary": jnp.asarray(xla.pad_rows(points.bary, size, 1.0 / 3.0), jnp.float32),
          "shade_template": jnp.asarray(xla.pad_rows(points.template, size, 0.5), jnp.float32),
          "light": jnp.asarray(points.light, jnp.float32),
          "shade_s0": jnp.asarray(xla.pad_rows(points.shade0, size, 1.0)),
          "shade_w": jnp.asarray(on), "shade_visible": jnp.asarray(np.broadcast_to(on, (obs.frames.shape[0], size)))}


def articulate(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, obs: Observations,
               track: RigidTrack, start_rot_TxKx3x3: np.ndarray, start_trans_TxKx3: np.ndarray,
               start_weights_VxK: np.ndarray, settings: ArticulationSettings = ArticulationSettings(),
               seed: int = 0, prepared: tuple[dict, dict] | None = None) -> Articulation:
  """Fits components and weights (module docstring) from a start (world transforms per component, weights).

  `prepared`: what `prepare` returns for the same arguments, when the caller has it already."""
  data, hyper = prepare(verts_Vx3, faces_Fx3, camera, obs, track, settings, seed) if prepared is None else prepared
  num_v, size_v = len(verts_Vx3), data["vert_w"].shape[0]
  logits0 = xla.pad_rows(np.log(np.clip(start_weights_VxK, 1e-4, 1.0)).astype(np.float32), size_v)
  verts_now = blend_world(start_rot_TxKx3x3, start_trans_TxKx3, start_weights_VxK, verts_Vx3)
  args = (jnp.asarray(logits0), jnp.asarray(start_rot_TxKx3x3, jnp.float32),
          jnp.asarray(start_trans_TxKx3, jnp.float32), jnp.asarray(xla.pad_rows(verts_Vx3, size_v), jnp.float32))
  return _run(args, data, hyper, verts_now, settings.steps, settings, camera, num_v)


def _run(args: tuple, data: dict, hyper: dict, verts_now: np.ndarray, total_steps: int,
         settings: ArticulationSettings, camera: FitCamera, num_v: int) -> Articulation:
  """`total_steps` of the articulation from its start (`args`: the start's logits, transforms and the padded rest
  vertices, as `_optimize` takes them; `verts_now`: the start's vertices), the coverage term's candidate edges
  chosen again from the current animation every `contour_every` steps."""
  logits0, start_rot = args[0], args[1]
  params = {"xi": jnp.zeros(start_rot.shape[:2] + (6,), jnp.float32), "logits": logits0}
  state = _init(params, hyper)
  rounds = max(1, -(-total_steps // max(1, settings.contour_every)))
  first = None
  for r in range(rounds):
    steps = total_steps // rounds + (1 if r < total_steps % rounds else 0)
    round_hyper = hyper
    if settings.regularizer_schedule:
      factor = settings.regularizer_schedule[min(r, len(settings.regularizer_schedule) - 1)]
      round_hyper = {**hyper, **{k: hyper[k] * factor for k in settings.scheduled_terms}}
    params, state, rot, trans, weights, verts_t, start_terms, final, values = _optimize(
        params, state, *args, with_contours(data, verts_now, settings, camera), round_hyper, steps=steps,
        smoothness=settings.smoothness, edge_tolerance=float(settings.edge_tolerance))
    first = start_terms if first is None else first
    verts_now = np.asarray(verts_t)[:, :num_v]
  losses = {"start": {k: float(v) for k, v in first.items()}, "final": {k: float(v) for k, v in final.items()}}
  return Articulation(rotations=np.asarray(rot, np.float64), translations=np.asarray(trans, np.float64),
                      weights=np.asarray(weights)[:num_v], vertices=verts_now, losses=losses)


@dataclasses.dataclass(frozen=True)
class SequentialSettings:
  """The sequential articulation (`articulate_sequential`)."""
  window: int = 6  # frames solved together, the newest last
  hold: int = 2  # of them the first, held where the last rounds left them (frame 0 is always held)
  steps: int = 50  # per new frame
  # Per frame, per unit-box unit^2 of the whole object's mean depth off the tracked rigid pose's: the image does
  # not see a frame scaled about the camera's centre; 0: off.
  depth_weight: float = 1e4
  # Per vertex, component and frame, per unit-box unit^2 between the component's motion of every vertex and the
  # blend (module docstring): without it a component that moves few vertices wanders, and a rig that keeps 4
  # influences a vertex shows it (the demo from its view, true camera: top-4 error 3.8% of the diagonal, 2.2%
  # with it); 0: off.
  follow_weight: float = 1.0
  # How each new frame starts: "velocity" (each component's world transform carried on at its last step) or
  # "track" (each component moved by the tracked rigid pose's step).
  carry: str = "velocity"
  # The articulation of all frames, weights refined, from the sequential result; None: the articulation's steps.
  polish_steps: int | None = None


# The arrays of `prepare`'s data with a time axis (their first).
TIME_KEYS = ("track_pixels", "track_w", "images", "sdf", "outline", "outline_w", "shade_visible", "edge_distance")


def carried(rot0_Kx3x3, trans0_Kx3, rot1_Kx3x3, trans1_Kx3):
  """The next frame's world transforms from the last two (0 the older): each component's last step, D = X_1 X_0^-1,
  applied again (D X_1)."""
  step_rot = np.einsum("kij,klj->kil", rot1_Kx3x3, rot0_Kx3x3)
  step_trans = trans1_Kx3 - np.einsum("kij,kj->ki", step_rot, trans0_Kx3)
  return np.einsum("kij,kjl->kil", step_rot, rot1_Kx3x3), np.einsum("kij,kj->ki", step_rot, trans1_Kx3) + step_trans


def articulate_sequential(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, camera: FitCamera, obs: Observations,
                          track: RigidTrack, weights_VxK: np.ndarray,
                          settings: ArticulationSettings = ArticulationSettings(),
                          sequential: SequentialSettings = SequentialSettings(), seed: int = 0,
                          prepared: tuple[dict, dict] | None = None) -> Articulation:
  """The articulation grown a frame at a time from no motion, with these weights, then refined over all frames.

  Fitting all frames at once from a far start, parts that trade places (a walk's legs) stay where the start put
  them; frame by frame, each new frame starts where its neighbour is and the tracks still follow the parts. For
  each new frame k the frames of a window ending at k (`sequential.window`) are fitted together, its first
  `hold` frames held, the weights fixed; the window's arrays keep one shape (frames not yet reached weigh 0), so
  its program compiles once. The whole object's mean depth is held to the tracked rigid pose's
  (`depth_weight`), and every component follows the blend (`follow_weight`). Then `articulate` refines all frames
  and the weights from that result (`polish_steps`)."""
  data, hyper = prepare(verts_Vx3, faces_Fx3, camera, obs, track, settings, seed) if prepared is None else prepared
  num_v, size_v = len(verts_Vx3), data["vert_w"].shape[0]
  num_t, num_k = obs.frames.shape[0], weights_VxK.shape[1]
  window = max(2, min(sequential.window, num_t))
  weights = np.asarray(weights_VxK, np.float64)
  weights = weights / weights.sum(axis=1, keepdims=True)
  logits0 = jnp.asarray(xla.pad_rows(np.log(np.clip(weights, 1e-4, 1.0)).astype(np.float32), size_v))
  rest = jnp.asarray(xla.pad_rows(verts_Vx3, size_v), jnp.float32)
  view = np.asarray(camera.view_4x4, np.float64)
  centroid = np.asarray(verts_Vx3, np.float64).mean(axis=0)
  tracked_depth = (np.einsum("tij,j->ti", track.rotations, centroid) + track.translations) @ view[2, :3] + view[2, 3]
  rot = np.broadcast_to(np.eye(3), (num_t, num_k, 3, 3)).copy()
  trans = np.zeros((num_t, num_k, 3))
  # The weights stay the start's in the windows: the rounds move the motion only.
  if sequential.follow_weight > 0:
    hyper = {**hyper, "follow_weight": jnp.float32(sequential.follow_weight)}
  window_hyper = {**hyper, "logit_lr": jnp.float32(0.0), "depth_weight": jnp.float32(sequential.depth_weight)}
  for k in range(1, num_t):
    if sequential.carry == "track":  # the tracked pose's step x -> S x + s applied to every component
      step_rot = track.rotations[k] @ track.rotations[k - 1].T
      rot[k] = np.einsum("ij,kjl->kil", step_rot, rot[k - 1])
      trans[k] = trans[k - 1] @ step_rot.T + track.translations[k] - step_rot @ track.translations[k - 1]
    elif k >= 2:
      rot[k], trans[k] = carried(rot[k - 2], trans[k - 2], rot[k - 1], trans[k - 1])
    else:
      rot[k], trans[k] = rot[k - 1], trans[k - 1]
    start = max(0, k - window + 1)
    frames = np.arange(start, start + window)
    reached = (frames <= k).astype(np.float32)
    held = np.arange(window) < (1 if start == 0 else sequential.hold)
    win_rot, win_trans = rot[np.minimum(frames, k)], trans[np.minimum(frames, k)]
    win = {**data, **{key: data[key][start:start + window] for key in TIME_KEYS if key in data}}
    win.update(frame_w=jnp.asarray(reached), free_w=jnp.asarray(reached * ~held),
               target_depth=jnp.asarray(tracked_depth[np.minimum(frames, k)], jnp.float32))
    if sequential.depth_weight <= 0:
      del win["target_depth"]
    win_verts = blend_world(win_rot, win_trans, weights, verts_Vx3)
    args = (logits0, jnp.asarray(win_rot, jnp.float32), jnp.asarray(win_trans, jnp.float32), rest)
    fit = _run(args, win, window_hyper, win_verts, sequential.steps, settings, camera, num_v)
    upto = frames <= k
    rot[frames[upto]], trans[frames[upto]] = fit.rotations[upto], fit.translations[upto]
  return articulate(verts_Vx3, faces_Fx3, camera, obs, track, rot, trans, weights.astype(np.float32),
                    dataclasses.replace(settings, steps=settings.steps if sequential.polish_steps is None
                                        else sequential.polish_steps), seed, prepared=(data, hyper))
