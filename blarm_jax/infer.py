"""`python -m blarm_jax.infer`: a static mesh + a video of the object moving -> animated mesh files.

  python -m blarm_jax.infer --mesh fox.glb --video fox.mp4 --out results/fox

Pipeline (`run`):
1. Video: a video file or a frame folder; frames between `--start` and `--end` (seconds), resampled to the model's
   frame rate (nearest frame in time), then cropped to a square: around the object where masks are known (RGBA
   frames or `--mask-dir`; the background becomes white, as in the training renders), else the centered square;
   resized to the model's `image_size`.
2. Mesh: the unit-box transform of the input mesh (center the bounding box, longest side 1) is the frame the model
   works in. `num_points` surface points with their face normals (seeded, `SAMPLE_SEED`) feed the shape encoder;
   skinning weights are evaluated at every vertex of the mesh (area-weighted vertex normals), in chunks of
   `Predictor.vertex_chunk` vertices so that memory stays bounded on large meshes.
3. Windows: the model sees `max_frames` (M) frames at once. Window w covers frames [w (M-1), w (M-1) + M): each
   window's first frame is the previous window's last frame, and its canonical mesh is the mesh predicted at that
   frame (re-normalized by its own unit box, as every training window is). Each window contributes its frames
   1..M-1 (window 0 also its frame 0, where the canonical mesh is the input mesh). A window shorter than M (the
   last one, or a video of fewer than M frames) is padded by repeating its last frame, and the padded outputs are
   dropped.
4. Outputs, in the input mesh's coordinates. Undoing the normalization S(x) = (x - c) s conjugates every rigid
   transform: x -> R x + t in the model's frame is x -> R x + (t / s + c - R c) in the input's (rotations stay,
   translations are rescaled and shifted). Because the blend weights sum to one, conjugating each component's
   transform conjugates the blend, so the vertices are exactly the model's vertices mapped back by S^-1.
   Across windows the transforms compose per component: with world bones G = A_root A_i (the root applied after
   the component, the paper's root-relative form) and C_g the transform that takes the input mesh to frame g,
   C_root(s + k) = A_root(k) C_root(s) and C_world,i(s + k) = G_i(k) C_world,i(s) for frame k of the window starting
   at frame s; the root-relative transforms stored are C_root^-1 C_world,i. Blending them with the first window's
   weights reproduces the first window's frames exactly and later frames approximately (the weights change from
   window to window and a composition of blends is not a blend).

Exports (each written atomically, the whole folder renamed into place at the end, so a failure leaves nothing):
- `animation.npz`: `rotations (T,J,3,3)`, `translations (T,J,3)` (the composed transforms above, component 0 the
  root), `weights (V,J-1)` (the first window's), `vertices (T,V,3)` (the model's predictions exactly), `faces`,
  `fps`, plus `window_starts (W,)`, `window_weights (W,V,J-1)`, `normalization_center (3,)` and
  `normalization_scale ()` (the unit-box transform of the input mesh).
- `animated_morph.glb`: one morph target per frame: the predicted vertices exactly at key times.
- `mesh_00.glb`, ...: one static mesh per frame (ActionBench's layout).
- `animated_skinned.glb`: a real rig with the first window's weights (top-k influences per vertex). Its bones are
  the composed transforms; in frames after the first window they are refitted by least squares to the predicted
  vertices (`io.export.refit_bone_transforms`) wherever that fits better. Its reported error is the top-k error
  against the exact blend of its bones plus, after the first window, the refit error against the predictions.
- `preview.mp4` (H.264): the model's input frames | the animated mesh in its own appearance | the mesh colored by
  its dominant component (fixed palette), seen from an orbit camera.
- `viewer.html`: the input frames and `animated_skinned.glb` side by side in a browser (`blarm_jax.io.viewer`).
- `report.json`: the settings, the errors above and the seconds each stage took.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
from typing import Any, Callable, Iterator, Sequence as Seq

import numpy as np

from blarm_jax.errors import UserError, run_cli

FORMATS = ("skinned", "morph", "frames", "npz", "preview", "viewer")
SAMPLE_SEED = 0  # surface samples of the shape encoder: the same points for the same mesh, run after run
DEFAULT_MODEL_FPS = 24.0
DEFAULT_PREVIEW_VIEW = (30.0, 15.0)  # (azimuth, elevation) in degrees of the preview's orbit camera
PREVIEW_FOV_DEG = 40.0

# A fixed palette for the dominant-component view (colors that stay apart from each other and from white).
_PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
    (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (70, 70, 70),
    (219, 219, 141), (158, 218, 229), (57, 59, 121), (99, 121, 57), (140, 109, 49), (132, 60, 57),
    (123, 65, 115), (82, 84, 163), (140, 162, 82), (189, 158, 57), (173, 73, 74), (165, 81, 148),
    (107, 110, 207), (206, 219, 156)], np.uint8)


def component_palette(num_components: int) -> np.ndarray:
  """`(num_components, 3) uint8` colors: the fixed palette, repeated when there are more components."""
  return _PALETTE[np.arange(num_components) % len(_PALETTE)]


# ----------------------------------------------------------------------------------------------- rigid math


def unnormalize_transforms(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray, center_3: np.ndarray,
                           scale: float) -> tuple[np.ndarray, np.ndarray]:
  """Transforms x -> R x + t of the normalized frame (x_n = (x - c) s) in input coordinates: t' = t/s + c - R c."""
  rot = np.asarray(rot_Nx3x3, np.float64)
  center = np.asarray(center_3, np.float64)
  trans = np.asarray(trans_Nx3, np.float64) / scale + center - np.einsum("...ij,j->...i", rot, center)
  return rot, trans


def compose(rot_a: np.ndarray, trans_a: np.ndarray, rot_b: np.ndarray,
            trans_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(A o B)(x) = R_a (R_b x + t_b) + t_a, over matching leading axes."""
  return rot_a @ rot_b, np.einsum("...ij,...j->...i", rot_a, trans_b) + trans_a


def invert(rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The inverse rigid transform x -> R^T (x - t)."""
  rot_t = np.swapaxes(rot, -1, -2)
  return rot_t, -np.einsum("...ij,...j->...i", rot_t, trans)


def world_from_relative(rot_xJ: np.ndarray, trans_xJ: np.ndarray
                        ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
  """Root-relative transforms (..., J) -> (root (...), world bones (..., J-1)) with world_i = root o rel_i."""
  root_rot, root_trans = rot_xJ[..., 0, :, :], trans_xJ[..., 0, :]
  world_rot, world_trans = compose(root_rot[..., None, :, :], root_trans[..., None, :], rot_xJ[..., 1:, :, :],
                                   trans_xJ[..., 1:, :])
  return (root_rot, root_trans), (world_rot, world_trans)


def window_starts(num_frames: int, max_frames: int) -> list[int]:
  """Starts of the windows covering `num_frames` frames, consecutive windows sharing one frame."""
  if num_frames <= max_frames:
    return [0]
  stride = max_frames - 1
  return [w * stride for w in range(-(-(num_frames - 1) // stride))]


# ----------------------------------------------------------------------------------------------- the model


class Timings:
  """Wall seconds and CPU seconds (all threads of this process) per stage; a stage timed again adds up.

  Both are kept because the cores may be shared: wall time grows with other load, CPU time much less.
  """

  def __init__(self):
    self.wall: dict[str, float] = {}
    self.cpu: dict[str, float] = {}

  @contextlib.contextmanager
  def __call__(self, stage: str) -> Iterator[None]:
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
      yield
    finally:
      self.wall[stage] = self.wall.get(stage, 0.0) + time.perf_counter() - wall0
      self.cpu[stage] = self.cpu.get(stage, 0.0) + time.process_time() - cpu0


@dataclasses.dataclass
class Animation:
  """The prediction for a whole video, in input mesh coordinates (see the module docstring)."""

  vertices: np.ndarray  # (T, V, 3) float32: the model's predictions exactly
  rotations: np.ndarray  # (T, J, 3, 3) composed root-relative transforms, component 0 the root
  translations: np.ndarray  # (T, J, 3)
  weights: np.ndarray  # (V, J-1) float32, the first window's
  window_starts: np.ndarray  # (W,) int64
  window_weights: np.ndarray  # (W, V, J-1) float32
  fps: float

  @property
  def num_frames(self) -> int:
    return int(self.vertices.shape[0])


class Predictor:
  """A system and its parameters, with the jitted stages of inference (compiled once per input size).

  Args:
    config: the system's config.
    params: its parameters.
    fps: the frame rate the model was trained at.
    system: the built module (default: `build_system(config)`; pass one with frozen encoders handed in).
    vertex_chunk: vertices per skinning call (bounds memory on large meshes; rounded to the model's chunk).
    source: where the model came from, for error messages.
    views: the camera band of the training renders (`model_io.training_views`); the demo renders from it.
  """

  def __init__(self, config, params: Any, fps: float = DEFAULT_MODEL_FPS, system=None,
               vertex_chunk: int = 1 << 16, source: str | None = None, views: dict | None = None):
    import jax

    from blarm_jax.model_io import DEFAULT_VIEWS
    from blarm_jax.system import BLARMSystem, build_system

    model = config.model
    if model.representation != "lbs":
      raise UserError(f"the model predicts '{model.representation}' (an ablation); inference needs an 'lbs' "
                      "model with rigid components and skinning weights", source)
    if model.use_part_features:
      raise UserError("the model needs PartField part features, which inference does not compute", source)
    if model.max_frames < 2:
      raise UserError(f"the model sees max_frames={model.max_frames} frame(s); windows need at least 2", source)
    self.config = config
    self.params = params
    self.fps = float(fps)
    self.views = dict(DEFAULT_VIEWS if views is None else views)
    self.system = build_system(config) if system is None else system
    if self.system.video_encoder is None or self.system.shape_encoder is None:
      raise UserError(f"the model has no built-in {'video' if self.system.video_encoder is None else 'shape'} "
                      f"encoder ({config.video_encoder!r} / {config.shape_encoder!r}): it needs frozen encoder "
                      "weights that this command does not load", source)
    chunk = model.skin_query_chunk
    self.vertex_chunk = max(chunk, (vertex_chunk // chunk) * chunk)
    self._grid_hw: tuple[int, int] | None = None
    system = self.system

    # The two encoders run as separate programs so that each is timed on its own (frozen or not, inference
    # needs no gradient stop).
    def video_tokens(params, frames):
      features = system.apply({"params": params}, frames, method=lambda m, f: m.video_encoder(f))
      self._grid_hw = tuple(int(v) for v in features.grid_hw)  # static: recorded while tracing
      return features.tokens

    def shape_tokens(params, points, normals):
      return system.apply({"params": params}, points, normals, method=lambda m, p, n: m.shape_encoder(p, n))

    def encode(params, video_tokens, shape_tokens):
      return system.apply({"params": params}, video_tokens=video_tokens, shape_tokens=shape_tokens,
                          video_grid_hw=self._grid_hw, method=BLARMSystem.encode)

    def skin(params, latents, points, normals):
      pred = system.apply({"params": params}, latents, points, normals, method=BLARMSystem.skin)
      return pred.rotations, pred.translations, pred.weights, pred.vertices

    self._video_tokens = jax.jit(video_tokens)
    self._shape_tokens = jax.jit(shape_tokens)
    self._encode = jax.jit(encode)
    self._skin = jax.jit(skin)

  @classmethod
  def from_checkpoint(cls, path: str | None = None, **kwargs) -> Predictor:
    """A bundle folder or training workdir (default: the bundled model); the fps comes from its metadata."""
    from blarm_jax import model_io

    config, params, meta = model_io.load_model(path)
    return cls(config, params, fps=model_fps(meta), source=path or model_io.BUNDLED_MODEL,
               views=model_io.training_views(meta), **kwargs)

  def _window(self, frames_MxSxSx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, timings: Timings):
    """One window in the model's frame: (rotations (M,J,3,3), translations (M,J,3), weights (V,K), verts (M,V,3))."""
    import jax

    from blarm_jax.io import mesh as mesh_io

    with timings("mesh_sampling"):
      points_Nx3, normals_Nx3, _, _ = mesh_io.sample_surface(verts_Vx3, faces_Fx3, self.config.num_points,
                                                             seed=SAMPLE_SEED)
      query_normals_Vx3 = mesh_io.vertex_normals(verts_Vx3, faces_Fx3)
    with timings("video_encoder"):
      video_tokens = jax.block_until_ready(self._video_tokens(self.params, frames_MxSxSx3[None]))
    with timings("shape_encoder"):
      shape_tokens = jax.block_until_ready(self._shape_tokens(self.params, points_Nx3[None], normals_Nx3[None]))
    with timings("motion_model"):
      latents = jax.block_until_ready(self._encode(self.params, video_tokens, shape_tokens))
    with timings("skinning"):
      num_v = verts_Vx3.shape[0]
      query_chunk = self.config.model.skin_query_chunk
      chunk = min(self.vertex_chunk, -(-num_v // query_chunk) * query_chunk)
      weights_VxK = np.empty((num_v, self.config.model.num_bones), np.float32)
      out_MxVx3 = np.empty((frames_MxSxSx3.shape[0], num_v, 3), np.float32)
      rot = trans = None
      for lo in range(0, num_v, chunk):
        hi = min(lo + chunk, num_v)
        # The last chunk is padded with copies of its last vertex: one compiled size for every chunk.
        pad = chunk - (hi - lo)
        q = np.pad(verts_Vx3[lo:hi], ((0, pad), (0, 0)), mode="edge")
        n = np.pad(query_normals_Vx3[lo:hi], ((0, pad), (0, 0)), mode="edge")
        r, t, w, v = self._skin(self.params, latents, q[None], n[None])
        if rot is None:
          rot, trans = np.asarray(r[0], np.float64), np.asarray(t[0], np.float64)
        weights_VxK[lo:hi] = np.asarray(w[0, :hi - lo])
        out_MxVx3[:, lo:hi] = np.asarray(v[0, :, :hi - lo])
    return rot, trans, weights_VxK, out_MxVx3

  def predict(self, frames_TxSxSx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray,
              timings: Timings | None = None, log: Callable[[str], None] | None = None) -> Animation:
    """Runs every window (module docstring) on frames at the model's size and rate; outputs in mesh coordinates."""
    from blarm_jax.io.mesh import unit_box_transform

    timings = Timings() if timings is None else timings
    frames = np.asarray(frames_TxSxSx3, np.uint8)
    size = self.config.image_size
    if frames.ndim != 4 or frames.shape[1:] != (size, size, 3) or frames.shape[0] < 1:
      raise UserError(f"frames must have shape (T>=1, {size}, {size}, 3), got {frames.shape}")
    num_t, num_m = frames.shape[0], self.config.model.max_frames
    num_v, num_k = verts_Vx3.shape[0], self.config.model.num_bones
    faces_Fx3 = np.asarray(faces_Fx3, np.int64)
    starts = window_starts(num_t, num_m)
    vertices = np.empty((num_t, num_v, 3), np.float32)
    rotations = np.empty((num_t, num_k + 1, 3, 3))
    translations = np.empty((num_t, num_k + 1, 3))
    window_weights = np.empty((len(starts), num_v, num_k), np.float32)
    canonical_Vx3 = np.asarray(verts_Vx3, np.float32)
    for w, start in enumerate(starts):
      clip = frames[start:start + num_m]
      valid = clip.shape[0]
      if valid < num_m:
        clip = np.concatenate([clip, np.repeat(clip[-1:], num_m - valid, axis=0)])
      center_3, scale = unit_box_transform(canonical_Vx3)
      normalized_Vx3 = ((canonical_Vx3 - center_3) * np.float32(scale)).astype(np.float32)
      rot, trans, weights_VxK, verts_MxVx3 = self._window(clip, normalized_Vx3, faces_Fx3, timings)
      rot, trans = unnormalize_transforms(rot[:valid], trans[:valid], center_3, scale)
      first = 0 if w == 0 else 1  # a later window's frame 0 is the previous window's last frame
      frames_out = slice(start + first, start + valid)
      vertices[frames_out] = verts_MxVx3[first:valid] / np.float32(scale) + center_3
      window_weights[w] = weights_VxK
      if w == 0:
        rotations[:valid], translations[:valid] = rot, trans
      else:
        (root_rot, root_trans), (world_rot, world_trans) = world_from_relative(rot[first:], trans[first:])
        (prev_root_rot, prev_root_trans), (prev_rot, prev_trans) = world_from_relative(rotations[start],
                                                                                        translations[start])
        c_root = compose(root_rot, root_trans, prev_root_rot[None], prev_root_trans[None])
        c_world = compose(world_rot, world_trans, prev_rot[None], prev_trans[None])
        inv_root = invert(*c_root)
        rel_rot, rel_trans = compose(inv_root[0][:, None], inv_root[1][:, None], *c_world)
        rotations[frames_out] = np.concatenate([c_root[0][:, None], rel_rot], axis=1)
        translations[frames_out] = np.concatenate([c_root[1][:, None], rel_trans], axis=1)
      canonical_Vx3 = vertices[start + valid - 1]
      if log is not None and len(starts) > 1:
        log(f"window {w + 1}/{len(starts)}: frames {start}..{start + valid - 1}")
    return Animation(vertices=vertices, rotations=rotations, translations=translations, weights=window_weights[0],
                     window_starts=np.asarray(starts, np.int64), window_weights=window_weights, fps=self.fps)


def model_fps(meta: dict) -> float:
  """The training frame rate recorded in a bundle's metadata (`fps`, or the training data's), else 24."""
  for candidate in (meta.get("fps"), ((meta.get("training") or {}).get("data") or {}).get("fps")):
    if isinstance(candidate, (int, float)) and not isinstance(candidate, bool) and candidate > 0:
      return float(candidate)
  return DEFAULT_MODEL_FPS


# ----------------------------------------------------------------------------------------------- inputs


@dataclasses.dataclass
class MeshInput:
  verts: np.ndarray  # (V, 3) float32, input coordinates
  faces: np.ndarray  # (F, 3) int32
  vertex_colors: np.ndarray | None = None
  uv: np.ndarray | None = None
  texture: np.ndarray | None = None


def load_input_mesh(path: str) -> MeshInput:
  """The static mesh (glb/gltf/obj/ply, and what else `io.mesh.load_mesh` reads), vertex order kept."""
  from blarm_jax.io import mesh as mesh_io

  verts, faces, extras = mesh_io.load_mesh(path)
  lo, hi = verts.min(axis=0), verts.max(axis=0)
  if not np.any(hi > lo):
    raise UserError("all vertices lie at one point", path)
  return MeshInput(verts=verts, faces=faces, **extras)


@dataclasses.dataclass
class VideoInput:
  frames: np.ndarray  # (T, H, W, 3) uint8, the chosen time range at the video's own rate
  masks: np.ndarray | None  # (T, H, W) bool object masks (from --mask-dir or the frames' alpha)
  fps: float
  source: str


def read_input_video(path: str, *, fps: float | None = None, start: float | None = None, end: float | None = None,
                     mask_dir: str | None = None) -> VideoInput:
  """The frames between `start` and `end` seconds (both included) and their object masks, if any."""
  from blarm_jax.io import video as video_io

  if fps is not None and not (math.isfinite(fps) and fps > 0):
    raise UserError(f"--fps must be positive, got {fps}")
  frames, alpha, fps_in = video_io.read_frames_with_alpha(path, folder_fps=fps or video_io.DEFAULT_FOLDER_FPS)
  if fps is not None:
    fps_in = float(fps)
  masks = None
  if mask_dir is not None:
    masks = video_io.read_masks(mask_dir)
    if masks.shape[0] < frames.shape[0]:
      raise UserError(f"{masks.shape[0]} masks for {frames.shape[0]} video frames", mask_dir)
    masks = masks[:frames.shape[0]]
    if masks.shape[1:] != frames.shape[1:3]:
      raise UserError(f"masks are {masks.shape[2]}x{masks.shape[1]}, the video {frames.shape[2]}x{frames.shape[1]}",
                      mask_dir)
  elif alpha is not None and int(alpha.min()) < 255:
    masks = alpha > 127
  times_T = np.arange(frames.shape[0]) / fps_in
  keep = np.ones(frames.shape[0], bool)
  if start is not None:
    keep &= times_T >= start - 1e-9
  if end is not None:
    keep &= times_T <= end + 1e-9
  if not keep.any():
    raise UserError(f"no frames between --start {start} and --end {end} (the video lasts "
                    f"{(frames.shape[0] - 1) / fps_in:.3f} s)", path)
  if masks is not None:
    masks = masks[keep]
    if not masks.any():
      raise UserError("the object masks are empty in every frame", mask_dir or path)
  return VideoInput(frames=frames[keep], masks=masks, fps=fps_in, source=path)


def model_frames(video: VideoInput, size: int, fps: float) -> np.ndarray:
  """`(T', size, size, 3) uint8` at `fps` (nearest frame in time), cropped to the object where masks are known
  (white background, as the training renders) or else to the centered square."""
  from blarm_jax.io import video as video_io

  index = video_io.resample_indices(video.frames.shape[0], video.fps, fps)
  frames = video.frames[index]
  if video.masks is not None:
    return video_io.crop_to_object(frames, video.masks[index], size, background=(255, 255, 255))
  return video_io.center_square_crop(frames, size)


# ----------------------------------------------------------------------------------------------- output folder


@contextlib.contextmanager
def staging_folder(out_dir: str, overwrite: bool) -> Iterator[str]:
  """A temporary sibling folder, renamed onto `out_dir` when the block succeeds; removed when it fails.

  An existing `out_dir` is replaced only after success (and only when empty or with `overwrite`).
  """
  out_dir = os.path.abspath(out_dir)
  check_output_folder(out_dir, overwrite)
  parent = os.path.dirname(out_dir)
  created = []
  probe = parent
  while not os.path.exists(probe):
    created.append(probe)
    probe = os.path.dirname(probe)
  try:
    os.makedirs(parent, exist_ok=True)
  except OSError as e:
    raise UserError(f"cannot create the output folder ({e.strerror})", parent) from None
  tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.", suffix=".partial", dir=parent)
  try:
    yield tmp
    os.chmod(tmp, 0o777 & ~_umask())
    if os.path.exists(out_dir):
      check_output_folder(out_dir, overwrite)
      old = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.", suffix=".old", dir=parent)
      os.rmdir(old)
      os.rename(out_dir, old)
      try:
        os.rename(tmp, out_dir)
      except OSError:
        os.rename(old, out_dir)
        raise
      shutil.rmtree(old, ignore_errors=True)
    else:
      os.rename(tmp, out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    for folder in created:
      with contextlib.suppress(OSError):
        os.rmdir(folder)
    raise


def _umask() -> int:
  mask = os.umask(0)
  os.umask(mask)
  return mask


def check_output_folder(out_dir: str, overwrite: bool) -> None:
  if os.path.exists(out_dir):
    if not os.path.isdir(out_dir):
      raise UserError("the output path exists and is not a folder", out_dir)
    if os.listdir(out_dir) and not overwrite:
      raise UserError("the output folder exists and is not empty (pass --overwrite to replace it)", out_dir)


# ----------------------------------------------------------------------------------------------- exports


def skinned_bones(anim: Animation, rest_Vx3: np.ndarray) -> tuple[tuple, tuple, np.ndarray]:
  """Root and world bones (T) of the skinned export for the first window's weights, and the per-frame refit error.

  Frames of the first window use the model's transforms (exact). Later frames take the composed transforms or
  a least-squares refit to the predicted vertices, whichever blends closer to them.
  """
  from blarm_jax.io import export

  (root_rot, root_trans), (world_rot, world_trans) = world_from_relative(anim.rotations, anim.translations)
  world_rot, world_trans = world_rot.copy(), world_trans.copy()
  rest = np.asarray(rest_Vx3, np.float64)

  def frame_errors(rot, trans, frames):
    blended = export.blend_world(rot, trans, anim.weights, rest)
    return np.linalg.norm(blended - anim.vertices[frames], axis=-1).max(axis=1)

  num_t = anim.num_frames
  first_end = min(num_t, int(anim.window_starts[1]) + 1) if len(anim.window_starts) > 1 else num_t
  errors_T = np.zeros(num_t)
  errors_T[:first_end] = frame_errors(world_rot[:first_end], world_trans[:first_end], slice(0, first_end))
  if first_end < num_t:
    later = slice(first_end, num_t)
    composed_err = frame_errors(world_rot[later], world_trans[later], later)
    refit_rot, refit_trans = export.refit_bone_transforms(rest, anim.weights, anim.vertices[later])
    refit_err = frame_errors(refit_rot, refit_trans, later)
    better = refit_err < composed_err
    idx = np.arange(first_end, num_t)[better]
    world_rot[idx], world_trans[idx] = refit_rot[better], refit_trans[better]
    errors_T[later] = np.where(better, refit_err, composed_err)
  return (root_rot, root_trans), (world_rot, world_trans), errors_T


def render_preview(anim: Animation, mesh: MeshInput, input_frames: np.ndarray, size: int,
                   view: tuple[float, float]) -> np.ndarray:
  """`(T, size, 3 size, 3) uint8`: input frames | animation in its appearance | dominant components."""
  import cv2

  from blarm_jax.data.prepare import framing_distance
  from blarm_jax.io.mesh import unit_box_transform
  from blarm_jax.render import camera as cam
  from blarm_jax.render import render_sequence

  center_3, scale = unit_box_transform(mesh.verts)
  verts_TxVx3 = ((anim.vertices - center_3) * np.float32(scale)).astype(np.float32)
  azimuth, elevation = view
  distance = framing_distance(verts_TxVx3.reshape(-1, 3), azimuth, elevation, PREVIEW_FOV_DEG)
  camera = cam.orbit(azimuth, elevation, distance, target=(0.0, 0.0, 0.0), fov_deg=PREVIEW_FOV_DEG)
  appearance, _ = render_sequence(verts_TxVx3, mesh.faces, camera, width=size, vertex_colors=mesh.vertex_colors,
                                  uv=mesh.uv, texture=mesh.texture)
  dominant_V = np.argmax(anim.weights, axis=1)
  components, _ = render_sequence(verts_TxVx3, mesh.faces, camera, width=size,
                                  vertex_colors=component_palette(anim.weights.shape[1])[dominant_V])
  interp = cv2.INTER_NEAREST if size >= input_frames.shape[1] else cv2.INTER_AREA
  inputs = np.stack([cv2.resize(f, (size, size), interpolation=interp) for f in input_frames])
  return np.concatenate([inputs, np.asarray(appearance, np.uint8), np.asarray(components, np.uint8)], axis=2)


def export_all(folder: str, anim: Animation, mesh: MeshInput, formats: Seq[str], *, input_frames: np.ndarray,
               normalization: tuple[np.ndarray, float], max_influences: int = 4, preview_size: int = 256,
               preview_view: tuple[float, float] = DEFAULT_PREVIEW_VIEW, timings: Timings | None = None,
               log: Callable[[str], None] = print, rig: str = "flat") -> dict[str, Any]:
  """Writes the requested formats into `folder`; returns what was written and the skinned export's errors."""
  from blarm_jax.io import export, video as video_io

  timings = Timings() if timings is None else timings
  appearance = dict(vertex_colors=mesh.vertex_colors, uv=mesh.uv, texture=mesh.texture)
  written: dict[str, Any] = {}
  lo, hi = anim.vertices.reshape(-1, 3).min(axis=0), anim.vertices.reshape(-1, 3).max(axis=0)
  diagonal = float(np.linalg.norm(hi.astype(np.float64) - lo))

  def timed(name: str, fn: Callable[[], Any]) -> Any:
    with timings(f"export_{name}"):
      return fn()

  if "npz" in formats:
    path = os.path.join(folder, "animation.npz")
    timed("npz", lambda: export.write_animation_npz(
        path, anim.rotations.astype(np.float32), anim.translations.astype(np.float32), anim.weights,
        anim.vertices, mesh.faces, anim.fps, window_starts=anim.window_starts, window_weights=anim.window_weights,
        normalization_center=np.asarray(normalization[0], np.float32),
        normalization_scale=np.float64(normalization[1])))
    written["npz"] = "animation.npz"
  if "morph" in formats:
    timed("morph", lambda: export.write_morph_glb(os.path.join(folder, "animated_morph.glb"), anim.vertices,
                                                  mesh.faces, anim.fps, name="blarm", **appearance))
    written["morph"] = "animated_morph.glb"
  if "frames" in formats:
    paths = timed("frames", lambda: export.write_frame_meshes(folder, anim.vertices, mesh.faces, **appearance))
    written["frames"] = {"count": len(paths), "first": os.path.basename(paths[0]),
                         "last": os.path.basename(paths[-1])}
  if "skinned" in formats:
    def skinned():
      (root_rot, root_trans), (world_rot, world_trans), errors_T = skinned_bones(anim, mesh.verts)
      if rig == "tree":  # bones at the joints, in a hierarchy (blarm_jax.rig); "flat": one bone per component
        from blarm_jax.io.rig_export import write_rig_glb
        return write_rig_glb(os.path.join(folder, "animated_skinned.glb"), mesh.verts, mesh.faces, anim.weights,
                             world_rot, world_trans, anim.fps, max_influences=max_influences, name="blarm",
                             **appearance)[0], errors_T
      report = export.write_skinned_glb(
          os.path.join(folder, "animated_skinned.glb"), mesh.verts, mesh.faces, anim.weights, world_rot,
          world_trans, anim.fps, max_influences=max_influences, root_rot_Tx3x3=root_rot,
          root_trans_Tx3=root_trans, name="blarm", **appearance)
      return report, errors_T
    report, errors_T = timed("skinned", skinned)
    refit = float(errors_T.max())
    written["skinned"] = "animated_skinned.glb"
    written["skinned_report"] = {
        "bones": report.num_bones, "max_influences": report.max_influences,
        "topk_max_error": report.topk_max_error, "topk_relative_error": report.relative_error,
        "refit_max_error": refit, "refit_relative_error": refit / diagonal if diagonal > 0 else refit,
        "max_error_bound": report.topk_max_error + refit, "bbox_diagonal": diagonal}
    log(f"animated_skinned.glb: {report.num_bones} bones, {report.max_influences} influences per vertex; "
        f"max vertex error of the top-{report.max_influences} rig vs exact blending {report.topk_max_error:.3g} "
        f"({100 * report.relative_error:.3g}% of the bounding-box diagonal)")
    if len(anim.window_starts) > 1:
      log(f"animated_skinned.glb: one weight set for {len(anim.window_starts)} windows; max distance of the "
          f"rig's exact blend from the predicted vertices {refit:.3g} ({100 * refit / max(diagonal, 1e-30):.3g}%)")
  if "preview" in formats:
    def preview():
      frames = render_preview(anim, mesh, input_frames, preview_size, preview_view)
      video_io.write_mp4(os.path.join(folder, "preview.mp4"), frames, anim.fps)
    timed("preview", preview)
    written["preview"] = "preview.mp4"
  if "viewer" in formats:  # after the skinned GLB, which the page shows
    from blarm_jax.io.viewer import write_viewer
    palette_Kx3 = component_palette(anim.weights.shape[1])
    written["viewer"] = timed("viewer", lambda: write_viewer(folder, input_frames, anim.weights, palette_Kx3,
                                                             fps=anim.fps))
  return written


# ----------------------------------------------------------------------------------------------- entry


def parse_formats(text: str) -> tuple[str, ...]:
  names = [f.strip() for f in text.split(",") if f.strip()]
  unknown = [f for f in names if f not in FORMATS]
  if unknown or not names:
    problem = f"unknown format {unknown[0]!r}" if unknown else "no format given"
    raise UserError(f"--formats: {problem} (choose from {','.join(FORMATS)})")
  return tuple(f for f in FORMATS if f in names)


def run(mesh_path: str, video_path: str, out_dir: str, *, checkpoint: str | None = None,
        formats: Seq[str] = FORMATS, fps: float | None = None, start: float | None = None, end: float | None = None,
        overwrite: bool = False, mask_dir: str | None = None, max_influences: int = 4, preview_size: int = 256,
        preview_view: tuple[float, float] = DEFAULT_PREVIEW_VIEW, predictor: Predictor | None = None,
        log: Callable[[str], None] = print, rig: str = "tree") -> dict[str, Any]:
  """The whole command: returns the report it also writes as `report.json`."""
  from blarm_jax.io import atomic
  from blarm_jax.io.mesh import unit_box_transform

  t_start, cpu_start = time.perf_counter(), time.process_time()
  timings = Timings()
  formats = tuple(f for f in FORMATS if f in formats)
  if not formats:
    raise UserError(f"no output format chosen (choose from {','.join(FORMATS)})")
  if max_influences not in (4, 8):
    raise UserError(f"--influences must be 4 or 8, got {max_influences}")
  if rig not in ("tree", "flat"):
    raise UserError(f"--rig must be tree or flat, got {rig!r}")
  if start is not None and end is not None and end < start:
    raise UserError(f"--end {end} lies before --start {start}")
  check_output_folder(os.path.abspath(out_dir), overwrite)
  if predictor is None:
    checkpoint_label = os.path.abspath(checkpoint) if checkpoint else "bundled"
  else:
    checkpoint_label = "given"
  with timings("mesh_load"):
    mesh = load_input_mesh(mesh_path)
  with timings("video_decode"):
    video = read_input_video(video_path, fps=fps, start=start, end=end, mask_dir=mask_dir)
  if predictor is None:
    with timings("model_load"):
      predictor = Predictor.from_checkpoint(checkpoint)
  with timings("video_preprocess"):
    frames = model_frames(video, predictor.config.image_size, predictor.fps)
  log(f"{len(frames)} frames at {predictor.fps:g} fps (video at {video.fps:g} fps), mesh of {len(mesh.verts)} "
      f"vertices and {len(mesh.faces)} faces")
  anim = predictor.predict(frames, mesh.verts, mesh.faces, timings=timings, log=log)
  normalization = unit_box_transform(mesh.verts)
  with staging_folder(out_dir, overwrite) as folder:
    written = export_all(folder, anim, mesh, formats, input_frames=frames, normalization=normalization,
                         max_influences=max_influences, preview_size=preview_size, preview_view=preview_view,
                         timings=timings, log=log, rig=rig)
    report = {
        "mesh": os.path.abspath(mesh_path), "video": os.path.abspath(video_path), "checkpoint": checkpoint_label,
        "num_frames": anim.num_frames, "fps": anim.fps, "input_fps": video.fps,
        "num_vertices": int(mesh.verts.shape[0]), "num_faces": int(mesh.faces.shape[0]),
        "num_components": int(anim.rotations.shape[1]), "window_starts": anim.window_starts.tolist(),
        "outputs": written,
        "seconds": {k: round(v, 4) for k, v in timings.wall.items()},
        "cpu_seconds": {k: round(v, 4) for k, v in timings.cpu.items()},
    }
    report["seconds"]["total"] = round(time.perf_counter() - t_start, 4)
    report["cpu_seconds"]["total"] = round(time.process_time() - cpu_start, 4)
    atomic.write_text(os.path.join(folder, "report.json"), json.dumps(report, indent=1))
  for key in ("skinned", "morph", "npz", "preview", "viewer"):
    if key in written:
      log(f"wrote {os.path.join(out_dir, written[key])}")
  if "frames" in written:
    log(f"wrote {os.path.join(out_dir, written['frames']['first'])} .. {written['frames']['last']}")
  return report


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m blarm_jax.infer",
      description="Animate a static mesh from a video of the object moving: predicts rigid motion components and "
                  "skinning weights and writes the animated mesh.",
      epilog="Outputs in OUT: animated_skinned.glb (rigged), animated_morph.glb (one morph target per frame), "
             "mesh_00.glb... (one mesh per frame), animation.npz (transforms, weights, vertices), preview.mp4, "
             "viewer.html (a page to look at them in a browser), report.json. Errors print one line and exit "
             "with status 2; nothing is left half-written.")
  p.add_argument("--mesh", required=True, help="the static mesh to animate (.glb, .gltf, .obj or .ply); outputs "
                                                "keep its vertex order, coordinates, texture and colors")
  p.add_argument("--video", required=True, help="a video file (.mp4, .mov, .avi, .webm) or a folder of frame "
                                                 "images; RGBA frames are cropped to the object")
  p.add_argument("--out", required=True, help="output folder; must not exist or be empty unless --overwrite")
  p.add_argument("--checkpoint", default=None, help="model bundle folder or training workdir (default: the "
                                                     "bundled demo model)")
  p.add_argument("--formats", default=",".join(FORMATS), help="comma-separated outputs among "
                                                              f"{','.join(FORMATS)} (default: all)")
  p.add_argument("--fps", type=float, default=None, help="frame rate of the input: needed for frame folders "
                                                          "(default 24) and overrides a video file's own rate; "
                                                          "frames are resampled to the model's rate")
  p.add_argument("--start", type=float, default=None, help="first second of the video to use (default: 0)")
  p.add_argument("--end", type=float, default=None, help="last second of the video to use (default: its end)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing output folder (only once the new "
                                                          "one is complete)")
  p.add_argument("--mask-dir", default=None, help="folder of object masks, one image per video frame (white or "
                                                  "opaque = object): frames are cropped to the object and the "
                                                  "background is made white")
  p.add_argument("--influences", type=int, default=4, choices=(4, 8), help="bone influences per vertex in the "
                                                                           "skinned GLB (default 4)")
  p.add_argument("--rig", default="tree", choices=("tree", "flat"), help="bones of the skinned GLB: tree (default: "
                 "bones at the joints, in a hierarchy, only those that deform) or flat (one bone per component)")
  p.add_argument("--preview-size", type=int, default=256, help="side in pixels of each preview panel")
  p.add_argument("--preview-view", type=float, nargs=2, default=DEFAULT_PREVIEW_VIEW,
                 metavar=("AZIMUTH", "ELEVATION"), help="orbit camera of the preview, in degrees "
                                                        f"(default {DEFAULT_PREVIEW_VIEW[0]:g} "
                                                        f"{DEFAULT_PREVIEW_VIEW[1]:g})")
  return p


def main(argv: Seq[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  if args.preview_size < 16:
    raise UserError(f"--preview-size must be at least 16, got {args.preview_size}")
  run(args.mesh, args.video, args.out, checkpoint=args.checkpoint, formats=parse_formats(args.formats),
      fps=args.fps, start=args.start, end=args.end, overwrite=args.overwrite, mask_dir=args.mask_dir,
      max_influences=args.influences, preview_size=args.preview_size, preview_view=tuple(args.preview_view),
      log=lambda line: print(line, file=sys.stderr), rig=args.rig)
  return 0


if __name__ == "__main__":
  run_cli(main)
