"""The benchmark's methods with the fitting stage (`blarm_jax.fit`), run on one window in its unit box.

- `model+fit`: the model's prediction, fitted to the window's video with the camera estimated from it (the
  headline: what `python -m blarm_jax.infer` does);
- `model+fit known camera`: the same with the video's true camera;
- `static+fit`: the same stages from no motion, with skinning weights that are not the network's (k-means parts
  of the mesh's vertex positions, as many as the model's components): what the network adds to the fit;
- `global oracle`: the L2-optimal rigid motion of the whole object per frame, fitted to the ground truth: the
  bound of the fit's global stage;
- `articulation oracle`: the network's skinning weights (shared by copies of a vertex, as the fit takes them)
  with every component's rigid motion per frame fitted to the ground truth by least squares
  (`geometry.refit_bone_transforms`): the bound of the articulation with the network's weights kept;
- `truth`: the window's own vertices, scored as a prediction: what the protocol gives an exact answer (its floor;
  not zero, since the prediction's and the ground truth's surface points are sampled apart and the ICP has few
  points and iterations at the CPU sizes; it can even exceed the static mesh's, where the frame-0 ICP settles on
  a mirrored pose of a near-symmetric object).
The video is the model's (same camera, drawn as `benchmark.render_window` draws it) rendered at `VIDEO_SIZE`
pixels, and the fit is given the render's object masks.
"""

from __future__ import annotations

import dataclasses
import time
import zlib

import numpy as np

from blarm_jax.data.prepare import PrepareConfig
from blarm_jax.eval.oracle import kmeans
from blarm_jax.geometry import blend_world, refit_bone_transforms, rigid_fit
from blarm_jax.fit import articulate
from blarm_jax.fit.camera import FitCamera
from blarm_jax.fit.stage import FitSettings, fit_animation
from blarm_jax.fit.weld import weld
from blarm_jax.render import camera as cam

VIDEO_SIZE = 256
METHODS = ("model+fit", "model+fit known camera", "static+fit", "global oracle", "articulation oracle", "truth")


def window_camera(uid: str, verts_TxVx3: np.ndarray, view_seed: int, views: dict) -> cam.Camera:
  """The camera of the window's model video (`benchmark.render_window` -> `prepare.make_example`)."""
  rng = np.random.default_rng([view_seed, zlib.crc32(uid.encode())])
  rng.integers(2**31)  # make_example draws its surface-sample seed first
  azimuth = float(rng.uniform(*views["azimuth_deg"]))
  elevation = float(rng.uniform(*views["elevation_deg"]))
  fov = PrepareConfig.fov_deg
  distance = cam.framing_distance(verts_TxVx3.reshape(-1, 3), azimuth, elevation, fov)
  return cam.orbit(azimuth, elevation, distance, target=(0.0, 0.0, 0.0), fov_deg=fov)


def kmeans_weights(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, num_parts: int, seed: int = 0,
                   iters: int = 20) -> np.ndarray:
  """One-hot (softened) weights of k-means parts of the welded vertex positions: `(V, num_parts)`."""
  welded = weld(verts_Vx3, faces_Fx3)
  points = welded.verts.astype(np.float64)
  labels = kmeans(points, min(num_parts, len(points)), iters, np.random.default_rng(seed))
  weights = np.full((len(points), num_parts), 1e-3)
  weights[np.arange(len(points)), labels] = 1.0
  weights /= weights.sum(axis=1, keepdims=True)
  return welded.gather(weights)


def fit_settings(sequential: bool = False, turns_margin: float | None = None, restarts: int = 0,
                 second_start: str | None = None, proxy: tuple | None = None,
                 shading_crease_deg: float | None = None, steps: int | None = None) -> FitSettings:
  """The fit's settings: the stage's defaults, with the articulation frame by frame among the candidates where
  `sequential`, the choice's margin for the turned start `turns_margin` where given, `restarts` more
  articulations from the turns with other seeds, the articulation's second start `second_start` where given
  (`FitSettings.second_start`), `proxy` = (max_vertices, proxy_vertices) where given, the shading term's
  crease angle (`ArticulationSettings.shading_crease_deg`) and the articulation's steps where given."""
  settings = FitSettings(sequential=articulate.SequentialSettings()) if sequential else FitSettings()
  settings = dataclasses.replace(settings, restarts=restarts)
  if second_start is not None:
    settings = dataclasses.replace(settings, second_start=second_start)
  if proxy is not None:
    settings = dataclasses.replace(settings, max_vertices=int(proxy[0]), proxy_vertices=int(proxy[1]))
  articulation = {**({} if shading_crease_deg is None else {"shading_crease_deg": float(shading_crease_deg)}),
                  **({} if steps is None else {"steps": int(steps)})}
  if articulation:
    settings = dataclasses.replace(settings, articulation=dataclasses.replace(settings.articulation, **articulation))
  return settings if turns_margin is None else dataclasses.replace(settings, turns_margin=turns_margin)


def run(uid: str, norm_TxVx3: np.ndarray, faces_Fx3: np.ndarray, model_pred, num_components: int, view_seed: int,
        views: dict, renderer, settings: FitSettings = FitSettings()) -> dict[str, tuple[np.ndarray, np.ndarray | None,
                                                                                       float]]:
  """Every method of `METHODS` on one window: name -> (vertices (T,V,3) unit box, weights or None, seconds).

  `model_pred` is the model's `runner.WindowPrediction` on its own video (root-relative transforms, unit box)."""
  camera = window_camera(uid, norm_TxVx3, view_seed, views)
  frames, coverage = renderer.render_sequence(norm_TxVx3, faces_Fx3, camera, width=VIDEO_SIZE, height=VIDEO_SIZE)
  masks = np.asarray(coverage) > 0.5
  rest = norm_TxVx3[0]
  num_t = norm_TxVx3.shape[0]
  out = {}
  known = FitCamera(camera.view_4x4, camera.fov_deg, VIDEO_SIZE, VIDEO_SIZE)
  for name, given in (("model+fit", None), ("model+fit known camera", known)):
    t0 = time.perf_counter()
    fitted = fit_animation(rest, faces_Fx3, np.asarray(frames), masks, model_pred.rotations,
                           model_pred.translations, model_pred.weights, camera=given, views=views, settings=settings)
    out[name] = (fitted.vertices, fitted.weights, time.perf_counter() - t0)
  t0 = time.perf_counter()
  identity_rot = np.broadcast_to(np.eye(3), (num_t, num_components + 1, 3, 3))
  fitted = fit_animation(rest, faces_Fx3, np.asarray(frames), masks, identity_rot,
                         np.zeros((num_t, num_components + 1, 3)), kmeans_weights(rest, faces_Fx3, num_components),
                         views=views, settings=settings)
  out["static+fit"] = (fitted.vertices, fitted.weights, time.perf_counter() - t0)
  t0 = time.perf_counter()
  rot, trans = rigid_fit(rest, norm_TxVx3)
  out["global oracle"] = (np.einsum("tij,vj->tvi", rot, rest) + trans[:, None], None, time.perf_counter() - t0)
  t0 = time.perf_counter()
  out["articulation oracle"] = (*articulation_oracle(norm_TxVx3, faces_Fx3, model_pred.weights),
                                time.perf_counter() - t0)
  out["truth"] = (np.asarray(norm_TxVx3), None, 0.0)
  return out


def articulation_oracle(verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray,
                        weights_VxK: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The `articulation oracle` (module docstring): the vertices (T, V, 3) and the weights (V, K) it blends with.

  The weights are averaged over the copies of each position (as the fit takes them), the ground truth too, so
  copies stay together; each component's rigid motion per frame is then the least-squares fit to it."""
  welded = weld(verts_TxVx3[0], faces_Fx3)
  weights = welded.average(np.asarray(weights_VxK, np.float64))
  weights /= weights.sum(axis=1, keepdims=True)
  truth = np.stack([welded.average(np.asarray(frame, np.float64)) for frame in verts_TxVx3])
  rot, trans = refit_bone_transforms(welded.verts, weights, truth)
  return welded.gather(blend_world(rot, trans, weights, welded.verts)), welded.gather(weights)
