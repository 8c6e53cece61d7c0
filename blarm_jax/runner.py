"""A loaded model with its jitted stages: one window of frames + a mesh -> the network's prediction, and a whole
video -> an `Animation` by overlapping windows composed across. Inference, the demo and the benchmark all run
models through this module, with the small trainable encoders or frozen ones alike.

A window (`Runner.predict_window`) is one call of the network in the unit box the mesh is given in:
`config.num_points` surface points with their face normals (seeded, `SAMPLE_SEED`) feed the shape encoder, the
frames the video encoder, and the skinning network is queried at every vertex (area-weighted vertex normals) in
chunks of `vertex_chunk` vertices, the last one padded with copies of its last vertex, so that memory stays bounded
on large meshes and every chunk has one compiled size. The stages are separate programs so that each is timed on
its own; the video tokens are read on the grid `SystemConfig.video_grid_hw`.

A video (`Runner.predict`, "lbs" models only): the model sees `max_frames` (M) frames at once. Window w covers
frames [w (M-1), w (M-1) + M): each window's first frame is the previous window's last frame, and its canonical mesh
is the mesh predicted at that frame (re-normalized by its own unit box, as every training window is). Each window
contributes its frames 1..M-1 (window 0 also its frame 0, where the canonical mesh is the input mesh). A window
shorter than M (the last one, or a video of fewer than M frames) is padded by repeating its last frame, and the
padded outputs are dropped.

Outputs are in the input mesh's coordinates. Undoing the normalization S(x) = (x - c) s conjugates every rigid
transform: x -> R x + t in the model's frame is x -> R x + (t / s + c - R c) in the input's (rotations stay,
translations are rescaled and shifted). Because the blend weights sum to one, conjugating each component's transform
conjugates the blend, so the vertices are exactly the model's vertices mapped back by S^-1. Across windows the
transforms compose per component: with world bones G = A_root A_i (the root applied after the component, the
paper's root-relative form) and C_g the transform that takes the input mesh to frame g, C_root(s + k) =
A_root(k) C_root(s) and C_world,i(s + k) = G_i(k) C_world,i(s) for frame k of the window starting at frame s; the
root-relative transforms stored are C_root^-1 C_world,i. Blending them with the first window's weights reproduces
the first window's frames exactly and later frames approximately (the weights change from window to window and a
composition of blends is not a blend).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import numpy as np

from blarm_jax import geometry, model_io
from blarm_jax.backbones.frozen import load_frozen_encoders
from blarm_jax.errors import UserError
from blarm_jax.io import mesh as mesh_io
from blarm_jax.io.animation import Animation
from blarm_jax.system import FROZEN_SHAPE_KINDS, FROZEN_VIDEO_KINDS, BLARMSystem, SystemConfig, build_system
from blarm_jax.timings import Timings

SAMPLE_SEED = 0  # surface samples of the shape encoder: the same points for the same mesh, run after run
DEFAULT_MODEL_FPS = 24.0
DEFAULT_VERTEX_CHUNK = 1 << 16


@dataclasses.dataclass
class WindowPrediction:
  """The network's output for one window, in the unit box the mesh was given in."""

  vertices: np.ndarray  # (M, V, 3) float32
  weights: np.ndarray | None  # (V, J-1) float32; None for "vertex_offsets"
  rotations: np.ndarray | None  # (M, J, 3, 3) float64, component 0 the root; None for "vertex_offsets"
  translations: np.ndarray | None  # (M, J, 3) float64


def model_fps(meta: dict) -> float:
  """The training frame rate recorded in a bundle's metadata (`fps`, or the training data's), else 24."""
  for candidate in (meta.get("fps"), ((meta.get("training") or {}).get("data") or {}).get("fps")):
    if isinstance(candidate, (int, float)) and not isinstance(candidate, bool) and candidate > 0:
      return float(candidate)
  return DEFAULT_MODEL_FPS


class Runner:
  """A system and its parameters, with the jitted stages of inference (compiled once per input size).

  Args:
    config: the system's config.
    params: its parameters (frozen encoders' weights included).
    fps: the frame rate the model was trained at.
    system: the built module (default: `build_system(config)`; pass one with frozen encoders handed in).
    vertex_chunk: vertices per skinning call (bounds memory on large meshes; rounded to the model's chunk).
    source: where the model came from, for error messages.
    views: the camera band of the training renders (`model_io.training_views`); the demo and the benchmark render
      their inputs from it.
    meta: the bundle's metadata (`model_io.load_model`).
  """

  def __init__(self, config: SystemConfig, params: Any, fps: float = DEFAULT_MODEL_FPS,
               system: BLARMSystem | None = None, vertex_chunk: int = DEFAULT_VERTEX_CHUNK,
               source: str | None = None, views: dict | None = None, meta: dict | None = None):
    if config.model.use_part_features:
      raise UserError("the model needs PartField part features, which are not computed from a mesh here", source)
    for kind, field in ((config.video_encoder, "video_encoder"), (config.shape_encoder, "shape_encoder")):
      if kind == "precomputed":
        raise UserError(f"system.{field} is 'precomputed': the model cannot run on frames and meshes", source)
    self.config = config
    self.params = params
    self.fps = float(fps)
    self.source = source
    self.meta = dict(meta or {})
    self.views = dict(model_io.DEFAULT_VIEWS if views is None else views)
    self.system = build_system(config) if system is None else system
    if self.system.video_encoder is None or self.system.shape_encoder is None:
      raise UserError(f"the system was built without its {'video' if self.system.video_encoder is None else 'shape'}"
                      " encoder: hand the frozen encoder to build_system", source)
    chunk = config.model.skin_query_chunk
    self.vertex_chunk = max(chunk, (vertex_chunk // chunk) * chunk)
    system = self.system
    grid_hw = config.video_grid_hw

    def video_tokens(params, frames):
      return system.apply({"params": params}, frames, method=lambda m, f: m.video_encoder(f)).tokens

    def shape_tokens(params, points, normals):
      return system.apply({"params": params}, points, normals, method=lambda m, p, n: m.shape_encoder(p, n))

    def encode(params, video_tokens, shape_tokens):
      return system.apply({"params": params}, video_tokens=video_tokens, shape_tokens=shape_tokens,
                          video_grid_hw=grid_hw, method=BLARMSystem.encode)

    def skin(params, latents, points, normals):
      pred = system.apply({"params": params}, latents, points, normals, method=BLARMSystem.skin)
      return pred.rotations, pred.translations, pred.weights, pred.vertices

    self.video_tokens = jax.jit(video_tokens)
    self.shape_tokens = jax.jit(shape_tokens)
    self.encode = jax.jit(encode)
    self.skin = jax.jit(skin)

  @classmethod
  def from_checkpoint(cls, path: str | None = None, **kwargs) -> Runner:
    """A bundle folder or training workdir (default: the bundled model), frozen encoders loaded from the paths its
    config names (weights the bundle holds win over freshly loaded ones); fps and views from its metadata."""
    config, params, meta = model_io.load_model(path)
    system = None
    if config.video_encoder in FROZEN_VIDEO_KINDS or config.shape_encoder in FROZEN_SHAPE_KINDS:
      video_encoder, shape_encoder, frozen = load_frozen_encoders(config)
      system = build_system(config, video_encoder, shape_encoder)
      params = {**frozen, **params}
    return cls(config, params, fps=model_fps(meta), system=system, source=path or model_io.BUNDLED_MODEL,
               views=model_io.training_views(meta), meta=meta, **kwargs)

  @property
  def representation(self) -> str:
    return self.config.model.representation

  @property
  def num_components(self) -> int:
    return self.config.model.num_components

  @property
  def max_frames(self) -> int:
    return self.config.model.max_frames

  def predict_window(self, frames_MxSxSx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
                     timings: Timings | None = None) -> WindowPrediction:
    """One call of the network (module docstring) on at most `max_frames` frames and a mesh in its unit box."""
    timings = Timings() if timings is None else timings
    frames = np.asarray(frames_MxSxSx3, np.uint8)
    size = self.config.image_size
    if frames.ndim != 4 or frames.shape[1:] != (size, size, 3) or not 1 <= frames.shape[0] <= self.max_frames:
      raise UserError(f"a window's frames must have shape (1..{self.max_frames}, {size}, {size}, 3), got "
                      f"{frames.shape}", self.source)
    verts_Vx3 = np.asarray(verts_Vx3, np.float32)
    with timings("mesh_sampling"):
      points_Nx3, normals_Nx3, _, _ = mesh_io.sample_surface(verts_Vx3, faces_Fx3, self.config.num_points,
                                                             seed=SAMPLE_SEED)
      query_normals_Vx3 = geometry.vertex_normals(verts_Vx3, faces_Fx3).astype(np.float32)
    with timings("video_encoder"):
      video_tokens = jax.block_until_ready(self.video_tokens(self.params, frames[None]))
    with timings("shape_encoder"):
      shape_tokens = jax.block_until_ready(self.shape_tokens(self.params, points_Nx3[None], normals_Nx3[None]))
    with timings("motion_model"):
      latents = jax.block_until_ready(self.encode(self.params, video_tokens, shape_tokens))
    with timings("skinning"):
      return self._skin_all(latents, verts_Vx3, query_normals_Vx3, frames.shape[0])

  def _skin_all(self, latents, verts_Vx3: np.ndarray, normals_Vx3: np.ndarray, num_m: int) -> WindowPrediction:
    num_v = verts_Vx3.shape[0]
    query_chunk = self.config.model.skin_query_chunk
    chunk = min(self.vertex_chunk, -(-num_v // query_chunk) * query_chunk)
    lbs = self.representation == "lbs"
    weights_VxK = np.empty((num_v, self.config.model.num_bones), np.float32) if lbs else None
    out_MxVx3 = np.empty((num_m, num_v, 3), np.float32)
    rot = trans = None
    for lo in range(0, num_v, chunk):
      hi = min(lo + chunk, num_v)
      # The last chunk is padded with copies of its last vertex: one compiled size for every chunk.
      pad = chunk - (hi - lo)
      q = np.pad(verts_Vx3[lo:hi], ((0, pad), (0, 0)), mode="edge")
      n = np.pad(normals_Vx3[lo:hi], ((0, pad), (0, 0)), mode="edge")
      r, t, w, v = self.skin(self.params, latents, q[None], n[None])
      if lbs and rot is None:
        rot, trans = np.asarray(r[0], np.float64), np.asarray(t[0], np.float64)
      if lbs:
        weights_VxK[lo:hi] = np.asarray(w[0, :hi - lo])
      out_MxVx3[:, lo:hi] = np.asarray(v[0, :, :hi - lo])
    return WindowPrediction(vertices=out_MxVx3, weights=weights_VxK, rotations=rot, translations=trans)

  def predict(self, frames_TxSxSx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
              timings: Timings | None = None, log: Callable[[str], None] | None = None) -> Animation:
    """Runs every window (module docstring) on frames at the model's size and rate; outputs in mesh coordinates."""
    if self.representation != "lbs":
      raise UserError(f"the model predicts '{self.representation}' (an ablation); an animation needs an 'lbs' "
                      "model with rigid components and skinning weights", self.source)
    if self.max_frames < 2:
      raise UserError(f"the model sees max_frames={self.max_frames} frame(s); windows need at least 2", self.source)
    timings = Timings() if timings is None else timings
    frames = np.asarray(frames_TxSxSx3, np.uint8)
    size = self.config.image_size
    if frames.ndim != 4 or frames.shape[1:] != (size, size, 3) or frames.shape[0] < 1:
      raise UserError(f"frames must have shape (T>=1, {size}, {size}, 3), got {frames.shape}")
    num_t, num_m = frames.shape[0], self.max_frames
    num_v, num_k = verts_Vx3.shape[0], self.config.model.num_bones
    faces_Fx3 = np.asarray(faces_Fx3, np.int64)
    starts = geometry.window_starts(num_t, num_m)
    vertices = np.empty((num_t, num_v, 3), np.float32)
    rotations = np.empty((num_t, num_k + 1, 3, 3))
    translations = np.empty((num_t, num_k + 1, 3))
    window_weights = np.empty((len(starts), num_v, num_k), np.float32)
    canonical_Vx3 = np.asarray(verts_Vx3, np.float32)
    for w, start in enumerate(starts):
      clip = frames[start:start + num_m]
      valid = clip.shape[0]
      center_3, scale = geometry.unit_box_transform(canonical_Vx3)
      normalized_Vx3 = ((canonical_Vx3 - center_3) * np.float32(scale)).astype(np.float32)
      pred = self.predict_window(geometry.pad_frames(clip, num_m), normalized_Vx3, faces_Fx3, timings)
      rot, trans = geometry.unnormalize_transforms(pred.rotations[:valid], pred.translations[:valid], center_3,
                                                   scale)
      first = 0 if w == 0 else 1  # a later window's frame 0 is the previous window's last frame
      frames_out = slice(start + first, start + valid)
      vertices[frames_out] = pred.vertices[first:valid] / np.float32(scale) + center_3
      window_weights[w] = pred.weights
      if w == 0:
        rotations[:valid], translations[:valid] = rot, trans
      else:
        rotations[frames_out], translations[frames_out] = _compose_window(rot[first:], trans[first:],
                                                                          rotations[start], translations[start])
      canonical_Vx3 = vertices[start + valid - 1]
      if log is not None and len(starts) > 1:
        log(f"window {w + 1}/{len(starts)}: frames {start}..{start + valid - 1}")
    return Animation(vertices=vertices, rotations=rotations, translations=translations, weights=window_weights[0],
                     window_starts=np.asarray(starts, np.int64), window_weights=window_weights, fps=self.fps)


def _compose_window(rot_KxJx3x3: np.ndarray, trans_KxJx3: np.ndarray, prev_rot_Jx3x3: np.ndarray,
                    prev_trans_Jx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """A later window's root-relative transforms (from its canonical frame) composed after the composed ones of that
  frame: root-relative transforms from the input mesh (module docstring)."""
  (root_rot, root_trans), (world_rot, world_trans) = geometry.world_from_relative(rot_KxJx3x3, trans_KxJx3)
  (prev_root_rot, prev_root_trans), (prev_rot, prev_trans) = geometry.world_from_relative(prev_rot_Jx3x3,
                                                                                          prev_trans_Jx3)
  c_root = geometry.compose(root_rot, root_trans, prev_root_rot[None], prev_root_trans[None])
  c_world = geometry.compose(world_rot, world_trans, prev_rot[None], prev_trans[None])
  inv_root = geometry.invert(*c_root)
  rel_rot, rel_trans = geometry.compose(inv_root[0][:, None], inv_root[1][:, None], *c_world)
  return (np.concatenate([c_root[0][:, None], rel_rot], axis=1),
          np.concatenate([c_root[1][:, None], rel_trans], axis=1))
