"""The fitting stage: the network proposes the rig and its articulation, the video decides the motion.

`fit_animation` takes the input mesh, the video frames at their own resolution (resampled to the model's frame
rate), optional object masks, the camera if known, and the model's animation (root-relative transforms and
skinning weights in the mesh's coordinates). In the mesh's unit box, on the welded mesh (`fit.weld`), or on a
coarse proxy of it where it has more than `FitSettings.max_vertices` vertices (`weld.proxy`, of
`FitSettings.proxy_vertices`; the fit's weights then carried back to every vertex):
1. observations: masks (given or from the plain background), signed distances, dense flow (`fit.observe`);
2. the camera: given (`--camera`), or estimated from frame 0's silhouette (`fit.camera`), its IoU reported;
3. global tracking: the whole object's rigid pose per frame, frame by frame from frame 0 (`fit.rigid`);
4. articulation: every component and the skinning weights (from the network's) refined against the video, all
   frames at once (`fit.articulate`), from two starts: all components on the tracked pose, each turned about its
   joint where the silhouette gains (`fit.pose_search`), and no motion, each component turned the same way
   (`FitSettings.second_start`; or no motion alone); with `FitSettings.sequential` (off by default), also with
   the weights the first of them ends with, grown a frame at a time from no motion
   (`fit.articulate.articulate_sequential`) and refined over all frames; with `FitSettings.restarts` (off),
   more from the turns, each with its own seed;
5. the choice: among no motion, the model alone, the tracked rigid motion and the articulated fits, the one
   whose image terms (tracks, silhouette, colour, shading) are lowest (`choose`; `FitSettings.turns_margin` can
   make the articulation from the turns beat the one from no motion by a margin: off); the video is the only
   evidence used.
The result is one weight set for the whole video, shared by copies of a vertex, and root-relative transforms
(root = the tracked pose) in the mesh's coordinates.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.fit import articulate, observe, pose_search, rigid, weld, xla
from blarm_jax.fit.camera import (MIN_IOU, Appearance, FitCamera, default_fov_y_deg, estimate_camera, resized,
                                  silhouette_iou)
from blarm_jax.geometry import blend_world, unit_box_transform, unnormalize_transforms
from blarm_jax.render.face_ids import face_id_chunks

# The choice's candidates (the last only with `FitSettings.sequential`; with `FitSettings.restarts`, also
# "fitted_restart1", ...).
CHOICES = ("static", "model", "rigid", "fitted", "fitted_from_static", "fitted_sequential")


# Measured and not kept (docs/FITTING.md, "The choice"): a margin of 0.15 made the choice nearer on 24 of the 33
# windows and cameras it changed in recorded candidates (`experiments/choice_margin.py`), but their mean worse on 5
# of 9 sets, and on the benchmark, in one machine's two runs, it moved the real clips' CD-Motion from 8.55 to 9.11:
# where it is wrong it loses much.
TURNS_MARGIN = 0.0

SECOND_STARTS = ("static", "turned_static")  # `FitSettings.second_start`


def choose(costs: dict[str, float], turns_margin: float = TURNS_MARGIN) -> str:
  """The candidate with the lowest image terms (`costs`: name -> their sum), except that where it is the
  articulation from the turns ("fitted"), the one from no motion ("fitted_from_static") is kept instead unless it
  costs more than (1 + `turns_margin`) times as much."""
  choice = min(costs, key=costs.get)
  if (choice == "fitted" and "fitted_from_static" in costs
      and costs["fitted_from_static"] <= (1.0 + turns_margin) * costs["fitted"]):
    return "fitted_from_static"
  return choice


@dataclasses.dataclass(frozen=True)
class FitSettings:
  rigid: rigid.RigidSettings = rigid.RigidSettings()
  articulation: articulate.ArticulationSettings = articulate.ArticulationSettings()
  search: pose_search.SearchSettings | None = pose_search.SearchSettings()  # None: no turns in the first start
  # The articulation frame by frame, a third candidate (None: off). Measured and not kept: on the benchmark it
  # moved the real clips from 8.21 to 8.25 and failed the 5% rule on one more window (docs/FITTING.md).
  sequential: articulate.SequentialSettings | None = None
  # The articulation from the turns is kept over the one from no motion only where its image terms are lower by
  # more than this fraction of its own (`choose`; 0: the lowest image terms, whichever start).
  turns_margin: float = TURNS_MARGIN
  # More articulations from the turns, each with its own seed (the turns' and the articulation's samples:
  # seed + 1, seed + 2, ...), among the choice's candidates ("fitted_restart1", ...), judged on the same image
  # terms as the rest (0: none).
  restarts: int = 0
  # The second start: no motion at all ("static"), or no motion with each component turned about its joint where
  # the silhouette gains ("turned_static": the turns of the first start, searched from no motion instead of from
  # the tracked pose; a still object stays still). Measured (docs/FITTING.md, "The second start"): on the
  # benchmark, in one machine's two runs, the synthetic objects 8.85 to 8.60 and the real clips 8.55 to 8.47; with
  # the true camera and seeds 1 and 2, the synthetic objects nearer with both and the real clips with one; 0.4-0.6 s
  # more a window.
  second_start: str = "turned_static"
  # A welded mesh with more vertices than `max_vertices` is fitted through a proxy of at most `proxy_vertices`
  # (`weld.proxy`; max_vertices 0: never). Measured (`experiments/bench/fit_density.py`, docs/FITTING.md, "Mesh
  # resolution"): the demo's fox split into 18,434 positions scored 4.00% whole and 3.84% through a proxy of 1,200
  # (3.88% as it is, 290; in an earlier run, one of 2,500 did no better than the whole mesh); the benchmark's meshes
  # (up to 2,338) are left as they are: through a proxy of 1,200 they went both ways.
  max_vertices: int = 2500
  proxy_vertices: int = 1200
  seed: int = 0

  def __post_init__(self):
    if self.second_start not in SECOND_STARTS:
      raise ValueError(f"unknown second start {self.second_start!r}: one of {', '.join(SECOND_STARTS)}")


@dataclasses.dataclass
class FitResult:
  rotations: np.ndarray  # (T, J, 3, 3) root-relative, component 0 the root, mesh coordinates
  translations: np.ndarray  # (T, J, 3)
  weights: np.ndarray  # (V, J-1) for every input vertex (copies of a position share theirs)
  vertices: np.ndarray  # (T, V, 3) mesh coordinates
  camera: FitCamera  # mesh coordinates
  camera_source: str  # "given" or "estimated"
  camera_iou: float  # frame 0 silhouette IoU of the static mesh under the camera
  iou_model: np.ndarray  # (T,) silhouette IoU per frame of the model alone
  iou_fitted: np.ndarray  # (T,) of the chosen result
  silhouettes: np.ndarray  # (T, H, W) bool: the chosen result drawn by the camera
  masks: np.ndarray  # (T, H, W) bool: the object masks the fit used
  choice: str
  costs: dict  # image terms of every candidate
  losses: dict  # the articulation's terms at its start and end
  seconds: dict
  # With `keep_candidates`: every candidate of the choice (`CHOICES`), (T, W, 3) on the welded mesh in its unit
  # box, and the map of such an array to the input's vertices in mesh coordinates (`candidate_vertices`).
  candidates: dict = dataclasses.field(default_factory=dict, repr=False)
  to_mesh: Callable[[np.ndarray], np.ndarray] | None = dataclasses.field(default=None, repr=False)
  proxy_vertices: int | None = None  # the vertices of the proxy the fit ran on (`weld.proxy`); None: the mesh's own

  def candidate_vertices(self, name: str) -> np.ndarray:
    """(T, V, 3) the candidate `name`'s vertices for every input vertex, in mesh coordinates."""
    return self.to_mesh(self.candidates[name])

  def arrays(self) -> dict[str, np.ndarray]:
    """The choice and the fit's final losses as arrays (for `animation.npz`): `fit_choice`, the candidates'
    names (`fit_candidates`) and their image terms (`fit_image_terms`, candidates x `fit_image_term_names`, the
    last one their total), and each articulation's losses at its end (`fit_losses`, `fit_articulations` x
    `fit_loss_names`)."""
    candidates = list(self.costs)
    image_names = sorted(t for t in self.costs[candidates[0]] if t != "total") + ["total"]
    articulations = list(self.losses)
    loss_names = sorted(self.losses[articulations[0]]["final"]) if articulations else []
    image_terms = [[self.costs[c][t] for t in image_names] for c in candidates]
    losses = [[self.losses[a]["final"][t] for t in loss_names] for a in articulations]
    return {"fit_choice": np.asarray(self.choice), "fit_candidates": np.asarray(candidates),
            "fit_image_term_names": np.asarray(image_names), "fit_image_terms": np.asarray(image_terms, np.float64),
            "fit_articulations": np.asarray(articulations, dtype=str),
            "fit_loss_names": np.asarray(loss_names, dtype=str),
            "fit_losses": np.asarray(losses, np.float64).reshape(len(articulations), len(loss_names))}

  def report(self) -> dict:
    return {"choice": self.choice, "camera": self.camera.to_json(), "camera_source": self.camera_source,
            "camera_iou": self.camera_iou, "iou_model": [round(float(v), 4) for v in self.iou_model],
            "iou_fitted": [round(float(v), 4) for v in self.iou_fitted],
            "costs": {k: {t: round(float(x), 3) for t, x in v.items()} for k, v in self.costs.items()},
            "losses": self.losses, "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
            "proxy_vertices": self.proxy_vertices}


def to_unit_box(rot, trans, center_3, scale):
  """x -> R x + t in mesh coordinates as a transform of the unit box x_n = (x - c) s: t_n = s (R c + t - c).
  The inverse is `geometry.unnormalize_transforms`."""
  return rot, scale * (np.einsum("...ij,j->...i", rot, center_3) + trans - center_3)


def silhouettes(verts_TxVx3, faces_Fx3, camera: FitCamera) -> np.ndarray:
  return np.concatenate([face >= 0 for _, face, _ in face_id_chunks(verts_TxVx3, faces_Fx3, camera.render_camera(),
                                                                     camera.width, camera.height)])


def ious(drawn_TxHxW: np.ndarray, masks_TxHxW: np.ndarray) -> np.ndarray:
  inter = np.logical_and(drawn_TxHxW, masks_TxHxW).reshape(len(drawn_TxHxW), -1).sum(1)
  union = np.logical_or(drawn_TxHxW, masks_TxHxW).reshape(len(drawn_TxHxW), -1).sum(1)
  return inter / np.maximum(union, 1)


def fit_animation(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, frames_TxHxWx3: np.ndarray,
                  masks_TxHxW: np.ndarray | None, model_rotations: np.ndarray, model_translations: np.ndarray,
                  model_weights: np.ndarray, *, camera: FitCamera | None = None, views: dict | None = None,
                  settings: FitSettings = FitSettings(), source: str | None = None,
                  log: Callable[[str], None] | None = None,
                  progress: Callable[[str, int, int], None] | None = None,
                  keep_candidates: bool = False, fov_deg: float | None = None,
                  judged: dict[str, np.ndarray] | None = None, appearance: dict | None = None) -> FitResult:
  """The fitted animation (module docstring). Transforms in and out are root-relative, in mesh coordinates.

  `fov_deg`: where `camera` is None, the field of view across the frame's shorter side that the estimated camera
  has (`camera.default_fov_y_deg`; None: 40 degrees).

  `keep_candidates`: the result also holds every candidate of the choice (`FitResult.candidates`).

  `appearance`: the mesh's own colours, `vertex_colors` or `uv` and `texture` of its vertices (as `io.mesh.load_mesh`
  reads them), with which the camera search tells apart views whose silhouettes are alike
  (`camera.estimate_camera`).

  `judged`: animations of the input's vertices (name -> (T, V, 3), mesh coordinates), e.g. a known truth, whose
  image terms go into `FitResult.costs` beside the candidates' and which are never chosen (on a proxy, each proxy
  vertex takes its nearest vertex's motion).

  `progress(stage, done, total)` is called as the tracking goes through the frames and after each articulation."""
  log = log or (lambda _: None)
  seconds: dict[str, float] = {}
  clock = time.perf_counter()

  def lap(name):
    nonlocal clock
    now = time.perf_counter()
    seconds[name] = seconds.get(name, 0.0) + now - clock
    clock = now

  verts = np.asarray(verts_Vx3, np.float64)
  # The box's centre in float64 (`unit_box_transform` rounds it to float32), its scale as the model's.
  _, scale = unit_box_transform(verts)
  center = (verts.min(axis=0) + verts.max(axis=0)) / 2.0
  welded = weld.weld((verts - center) * scale, faces_Fx3)
  # A finely cut mesh is fitted through a coarse proxy (`weld.proxy`); `rest` and `fit_faces` are what the fit
  # works on, `welded` what it answers for.
  proxy = None
  if 0 < settings.max_vertices < len(welded.verts):
    try:
      proxy = weld.proxy(welded.verts, welded.faces, min(settings.proxy_vertices, settings.max_vertices))
    except ValueError as err:  # a mesh the simplification cannot bring down: fitted whole, only slower
      log(f"fit: {err}; fitting the whole mesh")
  rest = (welded.verts if proxy is None else proxy.verts).astype(np.float64)
  # Faces of no area (a collapsed edge, or one welded away) have no pixel; left out of the fit.
  with_area = weld.with_area(welded.verts, welded.faces)
  fit_faces = welded.faces[with_area] if proxy is None else proxy.faces
  # The shading term's normals as a renderer draws them from the input's own vertices (split ones shade apart);
  # a proxy's faces are none of the input's, so there they are the proxy's smooth normals.
  shading_groups = weld.normal_groups(np.asarray(faces_Fx3)[with_area] if proxy is None else proxy.faces)
  if proxy is not None:
    log(f"fit: on a proxy of {len(rest)} vertices for the mesh's {len(welded.verts)} positions")
  num_t = frames_TxHxWx3.shape[0]
  height, width = frames_TxHxWx3.shape[1:3]
  obs = observe.observe(frames_TxHxWx3, masks_TxHxW, source)
  lap("observe")

  if camera is not None:
    cam_box = resized(camera, width, height, source).to_unit_box(center, scale)
    cam_source = "given"
  else:
    band = views or {}
    colours = None if appearance is None else Appearance.of((verts - center) * scale, faces_Fx3, **appearance)
    cam_box, _ = estimate_camera(rest, fit_faces, obs.masks[0], fov_y_deg=default_fov_y_deg(height, width, fov_deg),
                                 azimuth_band=tuple(band.get("azimuth_deg", (0.0, 360.0))),
                                 elevation_band=tuple(band.get("elevation_deg", (-30.0, 60.0))),
                                 appearance=colours, frame_HxWx3=obs.frames[0])
    cam_box = rigid.refine_camera(rest, fit_faces, cam_box, obs.masks[0], obs.signed_distance[0],
                                  seed=settings.seed)
    cam_source = "estimated"
  cam_iou = silhouette_iou(rest, fit_faces, cam_box, obs.masks[0])
  log(f"fit: camera {cam_source}, frame 0 silhouette IoU {cam_iou:.3f}"
      + ("" if cam_iou >= MIN_IOU else f" (below {MIN_IOU}: the camera is doubtful; --camera gives it)"))
  lap("camera")

  track = rigid.track_rigid(rest, fit_faces, cam_box, obs, settings.rigid, seed=settings.seed,
                            progress=None if progress is None else (lambda t, n: progress("tracking", t, n)))
  log(f"fit: tracked the whole object over {num_t} frames ({int(track.track_counts.min())}+ tracks a frame)")
  lap("rigid")
  # The flow is the tracking's alone, and the largest of the observations (8 bytes a pixel and frame).
  obs = dataclasses.replace(obs, flow_forward=obs.flow_forward[:0], flow_valid=obs.flow_valid[:0])

  # The model in the unit box, its weights shared by copies of a vertex.
  m_rot, m_trans = to_unit_box(np.asarray(model_rotations, np.float64), np.asarray(model_translations, np.float64),
                               center, scale)
  fine_net_weights = welded.average(np.asarray(model_weights, np.float64))
  fine_net_weights /= fine_net_weights.sum(axis=1, keepdims=True)
  net_weights = fine_net_weights if proxy is None else proxy.to_proxy(fine_net_weights)
  num_k = net_weights.shape[1]
  model_world_rot = np.einsum("tij,tkjl->tkil", m_rot[:, 0], m_rot[:, 1:])
  model_world_trans = np.einsum("tij,tkj->tki", m_rot[:, 0], m_trans[:, 1:]) + m_trans[:, :1]
  identity_rot = np.broadcast_to(np.eye(3), (num_t, num_k, 3, 3)).copy()
  rigid_rot = np.repeat(track.rotations[:, None], num_k, axis=1)
  rigid_trans = np.repeat(track.translations[:, None], num_k, axis=1)
  # Two starts of the articulation: every component on the tracked pose, turned about its joint where the
  # silhouette gains (`pose_search`), and no motion, turned the same way or not at all (`second_start`: the rigid
  # stage can take an articulated object's part motion for a global one, mostly in depth; the image terms then
  # decide).
  rest32, weights32 = rest.astype(np.float32), net_weights.astype(np.float32)

  def turned(seed: int, root=(track.rotations, track.translations)):
    if settings.search is None:
      return np.repeat(root[0][:, None], num_k, axis=1), np.repeat(root[1][:, None], num_k, axis=1)
    rot, trans, _ = pose_search.search_turns(rest, fit_faces, net_weights, cam_box, obs.masks, *root,
                                             settings.search, seed=seed, tracks=track, frames_TxHxWx3=obs.frames)
    return rot, trans

  def prepare(seed: int):
    return articulate.prepare(rest32, fit_faces, cam_box, obs, track, settings.articulation, seed=seed,
                              normal_groups_Fx3=shading_groups)

  def articulated(start: tuple, seed: int, prepared_seed: tuple) -> articulate.Articulation:
    return articulate.articulate(rest32, fit_faces, cam_box, obs, track, *start, weights32,
                                 settings.articulation, seed=seed, prepared=prepared_seed)

  turned_start = turned(settings.seed)
  static_start = (identity_rot, np.zeros((num_t, num_k, 3)))
  if settings.second_start == "turned_static":
    static_start = turned(settings.seed, (identity_rot[:, 0], np.zeros((num_t, 3))))
  if settings.search is not None:
    lap("search")
  prepared = prepare(settings.seed)
  if settings.articulation.shading_weight > 0 and "shade_face" not in prepared[0]:
    log("fit: frame 0's normals lie near one plane (a mesh of few face directions), so they do not tell the light; "
        "the shading term is off")
  fits = {}
  num_fits = 2 + settings.restarts + (settings.sequential is not None)
  for name, start in (("fitted", turned_start), ("fitted_from_static", static_start)):
    fits[name] = articulated(start, settings.seed, prepared)
    if progress is not None:
      progress("articulation", len(fits), num_fits)
  for restart in range(1, settings.restarts + 1):
    seed = settings.seed + restart
    fits[f"fitted_restart{restart}"] = articulated(turned(seed), seed, prepare(seed))
    if progress is not None:
      progress("articulation", len(fits), num_fits)
  lap("articulate")
  if settings.sequential is not None:
    fits["fitted_sequential"] = articulate.articulate_sequential(
        rest32, fit_faces, cam_box, obs, track, fits["fitted"].weights, settings.articulation,
        settings.sequential, seed=settings.seed, prepared=prepared)
    if progress is not None:
      progress("articulation", num_fits, num_fits)
  log(f"fit: articulated {num_k} components over {num_t} frames from two starts "
      f"({settings.articulation.steps} steps each)"
      + ("" if settings.sequential is None else ", and frame by frame with the first's weights"))
  lap("sequential")

  candidates = {
      "static": (identity_rot, np.zeros((num_t, num_k, 3)), net_weights),
      "model": (model_world_rot, model_world_trans, net_weights),
      "rigid": (rigid_rot, rigid_trans, net_weights),
      **{name: (f.rotations, f.translations, f.weights.astype(np.float64)) for name, f in fits.items()},
  }
  data, hyper = prepared
  terms_of = xla.jit(articulate.data_terms)

  def image_terms(verts_TxWx3) -> dict:  # the choice's costs of an animation of the fit's vertices
    terms = terms_of(jnp.asarray(articulate.padded_vertices(verts_TxWx3, data)),
                     articulate.with_contours(data, verts_TxWx3, settings.articulation, cam_box), hyper)
    return {**{k: float(v) for k, v in terms.items()}, "total": float(sum(terms.values()))}
  welded_verts = {name: blend_world(rot, trans, w, rest) for name, (rot, trans, w) in candidates.items()}
  costs = {name: image_terms(verts) for name, verts in welded_verts.items()}
  choice = choose({name: c["total"] for name, c in costs.items()}, settings.turns_margin)
  for name, verts_TxVx3 in (judged or {}).items():
    box = np.stack([welded.average((np.asarray(v, np.float64) - center) * scale) for v in verts_TxVx3])
    costs[name] = image_terms(box if proxy is None else np.stack([proxy.to_proxy(v) for v in box]))
  log("fit: image terms " + ", ".join(f"{n} {costs[n]['total']:.4g}" for n in costs) + f": keeping '{choice}'")
  lap("choose")

  rot_w, trans_w, weights_w = candidates[choice]
  # The root: the tracked pose where the choice moved from it, the model's own root, or none.
  on_track = choice in ("rigid", "fitted", "fitted_sequential") or choice.startswith("fitted_restart")
  root_rot = track.rotations if on_track else (
      m_rot[:, 0] if choice == "model" else np.broadcast_to(np.eye(3), (num_t, 3, 3)))
  root_trans = track.translations if on_track else (
      m_trans[:, 0] if choice == "model" else np.zeros((num_t, 3)))
  inv_rot = np.swapaxes(root_rot, -1, -2)
  rel_rot = np.einsum("tij,tkjl->tkil", inv_rot, rot_w)
  rel_trans = np.einsum("tij,tkj->tki", inv_rot, trans_w - root_trans[:, None])
  all_rot = np.concatenate([root_rot[:, None], rel_rot], axis=1)
  all_trans = np.concatenate([root_trans[:, None], rel_trans], axis=1)
  out_rot, out_trans = unnormalize_transforms(all_rot, all_trans, center, scale)
  if proxy is not None:  # the fine mesh's own blend: the network's weights, or the fit's carried over
    fine_rest = welded.verts.astype(np.float64)

    def fine_weights(w):
      return fine_net_weights if w is net_weights else proxy.to_fine(w)
    welded_verts = {name: blend_world(rot, trans, fine_weights(w), fine_rest)
                    for name, (rot, trans, w) in candidates.items() if keep_candidates or name in (choice, "model")}
    weights_w = fine_weights(weights_w)
  weights = welded.gather(weights_w).astype(np.float32)
  def to_mesh(welded_TxWx3):
    return (welded.gather(welded_TxWx3) / scale + center).astype(np.float32)
  out_verts = to_mesh(welded_verts[choice])
  iou_model = ious(silhouettes(welded_verts["model"], welded.faces, cam_box), obs.masks)
  drawn = silhouettes(welded_verts[choice], welded.faces, cam_box)
  iou_fitted = ious(drawn, obs.masks)
  lap("outputs")
  if not np.all(np.isfinite(out_verts)):
    raise UserError("the fit diverged (non-finite vertices); run with --no-fit", source)
  return FitResult(rotations=out_rot, translations=out_trans, weights=weights, vertices=out_verts,
                   camera=cam_box.to_mesh_coordinates(center, scale), camera_source=cam_source, camera_iou=cam_iou,
                   iou_model=iou_model, iou_fitted=iou_fitted, silhouettes=drawn, masks=obs.masks, choice=choice,
                   costs=costs,
                   losses={name: f.losses for name, f in fits.items()},
                   seconds=seconds, candidates=welded_verts if keep_candidates else {}, to_mesh=to_mesh,
                   proxy_vertices=None if proxy is None else len(proxy.verts))
