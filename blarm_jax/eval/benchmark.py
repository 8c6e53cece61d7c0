"""The benchmark: score folders laid out as ActionBench does, or run methods end to end on animated meshes.

`score_folders(gt_dir, pred_dir, protocol)`: `GT/<uid>/surfaces.npy` (T, M, 6) xyz + normal, `PRED/<uid>/mesh_*.glb`
(one mesh per frame, sorted naturally, the same faces in every frame; read with trimesh, process=False) ->
CD-3D / CD-4D / CD-Motion per uid and their means, raw (ActionBench) and paper convention (`metrics.score_sequence`).

`run_benchmark(settings)`: the inputs are animated glTF files (every clip), sequence `.npz` files and synthetic seeds.
Each is cut into `num_frames`-frame windows (the first window of each clip, or all windows at a stride of
`num_frames` up to a cap; a clip shorter than a window is padded by holding its last frame). A window whose frames
are all the same (or a file without animation) is skipped and listed. Every window is
  * normalized by its first frame to the unit box (the frame the methods work in, as in training),
  * rendered to a video as the training data is (`data.prepare.make_example`: orbit camera, white background, the
    model's image size) from one viewpoint drawn from a seed and the window's uid (adding inputs changes no other
    window's view),
  * given to the methods: `static` (the first frame repeated), `oracle` (`eval.oracle`: J rigid components and
    softmax weights fitted to the ground-truth vertices, the representation's upper bound), `model` (a model
    bundle, default the bundled one), `offsets` (a per-vertex-offset model, when given) and, with `fit`, the
    fitting stage's methods (`eval.fit_methods`: `model+fit`, `model+fit known camera`, `static+fit`,
    `global oracle`, `articulation oracle`, `truth`; their videos are rendered at `FIT_VIDEO_SIZE` with masks),
  * scored in the source's own coordinates: each prediction is mapped back from the unit box, the ground truth is
    the tracked surface (`metrics.surfaces_from_mesh`, `num_samples` points) of the window, and
    `metrics.score_sequence` gives both conventions. The mean vertex L2 error is taken in the unit box of the
    window's first frame (all methods keep the input's topology), and Lat./Vtx, Lat./Shape where a method has
    skinning weights.
The results go to `<results_dir>/<name>.json` and `<name>.md` (written whole or not at all).

The benchmark set: every animated asset of the shared glTF folder (the first 16-frame window of each clip, sampled
at 24 fps; clips without animation or without motion in the window are skipped and listed) plus the synthetic
test split, seeds from `SYNTHETIC_TEST_SEED` (disjoint from the bundled model's data: training seeds 0..11999,
evaluation seeds 1000000..1000063). Any animated mesh saved as a sequence `.npz` joins it by being named in
`--inputs`:
  python -m blarm_jax.eval run --inputs ../shared/data/gltf --synthetic 16 --name bench

Above ~500 lines: the two entry points share the scoring and the report writers, and the rest (inputs, methods,
the run) serves only `run_benchmark`; the reports (about 100 lines) are the one part that could stand alone.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq  # Seq: a sequence type (`Sequence` is the data class)
import dataclasses
import datetime
import functools
import io as _io
import json
import os
import platform
import re
import sys
import time
from typing import Any, Callable
import warnings
import zlib

import jax
import numpy as np
import trimesh

from blarm_jax import model_io
from blarm_jax.data import synthetic as synth
from blarm_jax.data.prepare import PrepareConfig, discover, make_example, pad_window
from blarm_jax.data.sequence import Sequence, load_sequence
from blarm_jax.errors import UserError
from blarm_jax.eval import fit_methods, metrics
from blarm_jax.eval.oracle import OracleConfig, fit_oracle
from blarm_jax.geometry import strided_window_starts, unit_box_transform
from blarm_jax.io import atomic, gltf
from blarm_jax.io.video import write_mp4
from blarm_jax.model_io import DEFAULT_VIEWS, training_views
from blarm_jax.render.renderer import Renderer
from blarm_jax.runner import Runner

SYNTHETIC_TEST_SEED = 2_000_000  # the bundled model's data: training seeds 0..11999, evaluation 1000000..1000063
FIT_VIDEO_SIZE = fit_methods.VIDEO_SIZE
GT_SEED = 0  # ground-truth surface samples (the prediction's are the protocol's seed)
MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")
DISTINCT_TOL = 1e-6  # frames closer than this to frame 0 (in its unit box) are the same frame

# Small sizes for tests and smoke runs (the numbers are noisy; never report them).
QUICK_PROTOCOL = metrics.Protocol(num_samples=1000, icp_points=128, num_queries=500, icp_iters=20)
QUICK_ORACLE_ITERS = 100

SCORE_KEYS = ("cd_3d", "cd_4d", "cd_motion", "paper_cd_3d", "paper_cd_4d", "paper_cd_motion")
RUN_KEYS = SCORE_KEYS + ("vertex_l2", "lat_per_vertex", "lat_per_shape")
COLUMNS = {
    "cd_3d": "CD-3D raw", "cd_4d": "CD-4D raw", "cd_motion": "CD-Motion raw",
    "paper_cd_3d": "CD-3D x100 box", "paper_cd_4d": "CD-4D x100 box", "paper_cd_motion": "CD-Motion x100 box",
    "vertex_l2": "Vtx L2 box", "lat_per_vertex": "Lat./Vtx", "lat_per_shape": "Lat./Shape",
}


def _log(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


def natural_key(name: str) -> list:
  """Orders embedded numbers by value: mesh_2 < mesh_10."""
  return [(0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in re.split(r"(\d+)", name) if p]


def mean_scores(per_item: dict[str, dict[str, float]], keys: Seq[str]) -> dict[str, float]:
  """The mean of each key over the items that have it."""
  out = {}
  for key in keys:
    values = [s[key] for s in per_item.values() if s.get(key) is not None]
    if values:
      out[key] = float(np.mean(values))
  return out


# ----------------------------------------------------------------------------------------------- score


def load_surfaces(path: str) -> np.ndarray:
  try:
    surfaces = np.load(path, allow_pickle=False)
  except (OSError, ValueError, EOFError) as e:
    raise UserError(f"not a readable .npy file ({e})", path) from None
  if surfaces.ndim != 3 or surfaces.shape[-1] < 3 or surfaces.shape[0] < 1 or surfaces.shape[1] < 1:
    raise UserError(f"expected (T, V, 6) xyz + normal, got shape {surfaces.shape}", path)
  if not np.isfinite(surfaces[..., :3]).all():
    raise UserError("contains NaN or infinite coordinates", path)
  return surfaces


def load_mesh_frames(folder: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
  """`mesh_*` files of a folder, naturally sorted, read with trimesh (process=False): (verts TxVx3, faces, names)."""
  if not os.path.isdir(folder):
    raise UserError("no prediction folder for this uid", folder)
  names = sorted((f for f in os.listdir(folder) if f.startswith("mesh_") and f.lower().endswith(MESH_SUFFIXES)),
                 key=natural_key)
  if not names:
    raise UserError(f"no mesh_* files ({', '.join(MESH_SUFFIXES)})", folder)
  verts, faces = [], None
  for name in names:
    path = os.path.join(folder, name)
    try:
      mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # noqa: BLE001  (trimesh raises many kinds on a bad file)
      raise UserError(f"unreadable mesh ({type(e).__name__}: {e})", path) from None
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    if len(v) == 0 or len(f) == 0:
      raise UserError("the mesh has no triangles", path)
    if faces is None:
      faces = f
    elif f.shape != faces.shape or not np.array_equal(f, faces):
      raise UserError(f"its faces differ from those of {names[0]} (the frames must share one topology)", path)
    if verts and len(v) != len(verts[0]):
      raise UserError(f"{len(v)} vertices, {names[0]} has {len(verts[0])}", path)
    verts.append(v)
  return np.stack(verts), faces, names


def score_folders(gt_dir: str, pred_dir: str, protocol: metrics.Protocol = metrics.Protocol(),
                  log: Callable[[str], None] = _log) -> dict[str, Any]:
  """Scores every uid of `gt_dir` against `pred_dir` (module docstring): {"per_uid": ..., "mean": ...}."""
  if not os.path.isdir(gt_dir):
    raise UserError("no such ground-truth folder", gt_dir)
  if not os.path.isdir(pred_dir):
    raise UserError("no such prediction folder", pred_dir)
  uids = sorted((u for u in os.listdir(gt_dir) if os.path.isfile(os.path.join(gt_dir, u, "surfaces.npy"))),
                key=natural_key)
  if not uids:
    raise UserError("holds no <uid>/surfaces.npy", gt_dir)
  # Everything is read and checked before the (slow) scoring starts: a bad uid fails in seconds.
  loaded = {}
  for uid in uids:
    surfaces = load_surfaces(os.path.join(gt_dir, uid, "surfaces.npy"))
    verts, faces, names = load_mesh_frames(os.path.join(pred_dir, uid))
    if len(names) != surfaces.shape[0]:
      raise UserError(f"{len(names)} mesh frames, but the ground truth has {surfaces.shape[0]} frames",
                      os.path.join(pred_dir, uid))
    loaded[uid] = (surfaces, verts, faces)
  per_uid = {}
  for uid, (surfaces, verts, faces) in loaded.items():
    t0 = time.perf_counter()
    per_uid[uid] = metrics.score_sequence(verts, faces, surfaces, protocol=protocol)
    log(f"{uid}: " + ", ".join(f"{k} {v:.4g}" for k, v in per_uid[uid].items())
        + f" ({time.perf_counter() - t0:.1f} s)")
  return {"gt": os.path.abspath(gt_dir), "pred": os.path.abspath(pred_dir),
          "protocol": dataclasses.asdict(protocol), "num_uids": len(per_uid), "per_uid": per_uid,
          "mean": mean_scores(per_uid, SCORE_KEYS)}


# ----------------------------------------------------------------------------------------------- inputs


@dataclasses.dataclass
class Window:
  """One benchmark input: a window of a sequence, in the source's coordinates."""

  uid: str
  source: str
  clip: str | None
  start: int
  sequence: Sequence
  padded_frames: int = 0


def _uid(*parts: Any) -> str:
  return re.sub(r"[^A-Za-z0-9_.-]+", "_", ".".join(str(p) for p in parts if p is not None and p != ""))


def distinct_frames(verts_TxVx3: np.ndarray) -> int:
  """How many frames differ from frame 0 (plus frame 0 itself), measured in frame 0's unit box."""
  _, scale = _unit_box(verts_TxVx3[0])
  moved_T = np.abs((verts_TxVx3 - verts_TxVx3[:1]) * scale).reshape(len(verts_TxVx3), -1).max(axis=1)
  return 1 + int(np.sum(moved_T[1:] > DISTINCT_TOL))


def _unit_box(verts_Vx3: np.ndarray) -> tuple[np.ndarray, float]:
  center_3, scale = unit_box_transform(verts_Vx3)
  return center_3.astype(np.float64), float(scale)


def windows_of(seq: Sequence, source: str, clip: str | None, num_frames: int, all_windows: bool,
               max_windows: int) -> tuple[list[Window], list[dict[str, str]]]:
  """The benchmark windows of one sequence and the ones skipped (with the reason)."""
  label = source if clip is None else f"{source} [{clip}]"
  # Whole windows side by side (stride = window), as a dataset is cut; not `geometry.window_starts`, whose windows
  # share a frame so that the model's motions compose over a whole video.
  starts = (strided_window_starts(seq.num_frames, num_frames, num_frames, max_windows=max_windows) if all_windows
            else [0])
  base = os.path.splitext(os.path.basename(source))[0] if not source.startswith("synthetic:") else seq.name
  windows, skipped = [], []
  for start in starts:
    win = seq.window(start, num_frames)
    padded = num_frames - win.num_frames
    if padded:
      win = pad_window(win, num_frames)
    uid = _uid(base, clip, f"{start:04d}" if all_windows else None)
    if distinct_frames(win.vertices) < 2:
      skipped.append({"input": f"{label} @ {start}", "reason": "fewer than 2 distinct frames"})
      continue
    windows.append(Window(uid, source, clip, start, win, padded))
  return windows, skipped


def collect_windows(paths: Seq[str], synthetic: int, synthetic_seed: int, *, num_frames: int, fps: float,
                    all_windows: bool = False, max_windows: int = 4) -> tuple[list[Window], list[dict[str, str]]]:
  """Every window of the inputs (glTF files and folders, .npz files, synthetic seeds) and the skipped inputs."""
  windows, skipped = [], []

  def add(seq: Sequence, source: str, clip: str | None) -> None:
    got, skip = windows_of(seq, source, clip, num_frames, all_windows, max_windows)
    windows.extend(got)
    skipped.extend(skip)

  for item in discover(paths, synthetic, synthetic_seed):
    label = item.label
    try:
      if item.kind == "synthetic":
        add(synth.generate(item.seed, num_frames=num_frames, fps=fps), label, None)
      elif item.kind == "npz":
        add(Sequence.load_npz(item.path), label, None)
      else:
        with warnings.catch_warnings():
          warnings.simplefilter("ignore")  # importer notes (ignored extensions, ...) are not benchmark results
          clips = gltf.list_clips(item.path)
          if not clips:
            skipped.append({"input": label, "reason": "no animation"})
            continue
          for index, clip in enumerate(clips):
            add(load_sequence(item.path, clip=index, fps=fps), label, clip.name or f"clip{index}")
    except UserError as e:
      skipped.append({"input": label, "reason": e.problem})
  seen: dict[str, int] = {}
  for win in windows:  # equal file names in different folders
    count = seen.get(win.uid, 0)
    seen[win.uid] = count + 1
    if count:
      win.uid = f"{win.uid}-{count}"
  return windows, skipped


# ----------------------------------------------------------------------------------------------- methods


@dataclasses.dataclass
class MethodOutput:
  vertices: np.ndarray  # (T, V, 3) in the unit box of the window's first frame
  weights: np.ndarray | None = None  # (V, K) skinning weights


class ModelMethod:
  """A trained system (bundle folder or training workdir) run on one window, in the window's unit box: one call of
  the network (`runner.Runner.predict_window`; the benchmark's windows are no longer than the model's
  `max_frames`). Works for both representations ("lbs" with weights, "vertex_offsets" without)."""

  def __init__(self, path: str | None):
    self.runner = _load_runner(path)
    self.path = self.runner.source
    self.config, self.meta = self.runner.config, self.runner.meta

  @property
  def representation(self) -> str:
    return self.runner.representation

  @property
  def num_components(self) -> int:
    return self.runner.num_components

  def check_frames(self, num_frames: int) -> None:
    if num_frames > self.runner.max_frames:
      raise UserError(f"the model sees at most {self.runner.max_frames} frames at once; benchmark windows "
                      f"have {num_frames} (use --frames {self.runner.max_frames})", self.path)

  def predict(self, frames_TxSxSx3: np.ndarray, verts_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> MethodOutput:
    pred = self.runner.predict_window(frames_TxSxSx3, verts_Vx3, faces_Fx3)
    self.last_prediction = pred  # the transforms too, for the fitting methods
    return MethodOutput(pred.vertices, pred.weights)


@functools.lru_cache(maxsize=4)
def _load_runner(path: str | None) -> Runner:
  """One runner per model: a process that runs several benchmarks (or a model twice) loads and compiles it once."""
  # Skinning in blocks of the model's own `skin_query_chunk` (a chunk of 1 is rounded up to it): the result of a
  # vertex depends on the block size in the last bits, and the benchmark's figures were made with these blocks.
  return Runner.from_checkpoint(path, vertex_chunk=1)


def _model_views(settings: RunSettings, model) -> dict:
  return dict(settings.views) if settings.views is not None else training_views(model.meta)


def render_window(win: Window, image_size: int, view_seed: int, renderer, views: dict | None = None) -> np.ndarray:
  """The window's video as the training data renders it (orbit camera, white background): (T, S, S, 3) uint8.

  The camera is drawn in `views` (`model_io.training_views`; default `model_io.DEFAULT_VIEWS`)."""
  views = DEFAULT_VIEWS if views is None else views
  (az_lo, az_hi), (el_lo, el_hi) = views["azimuth_deg"], views["elevation_deg"]
  cfg = PrepareConfig(num_frames=win.sequence.num_frames, resolution=image_size, num_points=16,
                      azimuth_min=az_lo, azimuth_max=az_hi, elevation_min=el_lo, elevation_max=el_hi)
  rng = np.random.default_rng([view_seed, zlib.crc32(win.uid.encode())])
  return make_example(win.sequence, cfg, rng, renderer)["frames"]


# ----------------------------------------------------------------------------------------------- run


@dataclasses.dataclass
class RunSettings:
  """What `run_benchmark` does (the CLI's `run` flags)."""

  inputs: tuple[str, ...] = ()
  synthetic: int = 0
  synthetic_seed: int = SYNTHETIC_TEST_SEED
  num_frames: int = 16
  fps: float = 24.0
  all_windows: bool = False
  max_windows: int = 4
  checkpoint: str | None = None  # None: the bundled model (skipped with a note if there is none)
  use_model: bool = True
  offsets_checkpoint: str | None = None
  oracle_components: int | None = None  # None: J of the model's config (else 32)
  oracle_iters: int | None = None  # None: OracleConfig's default
  oracle_init: str = "kmeans"
  protocol: metrics.Protocol = metrics.Protocol()
  view_seed: int = 0
  # The camera band of the input videos, {"azimuth_deg": (lo, hi), "elevation_deg": (lo, hi)}; None: each model's
  # training band (`model_io.training_views`).
  views: dict | None = None
  name: str = "benchmark"
  results_dir: str = os.path.join("experiments", "results")
  export_dir: str | None = None
  fit: bool = False  # also the fitting methods (`eval.fit_methods`), from the model's prediction
  fit_sequential: bool = False  # the fits also articulate frame by frame (`fit.stage.FitSettings.sequential`)
  fit_turns_margin: float | None = None  # the choice's margin for the turned start (None: the stage's default)
  fit_restarts: int = 0  # more articulations from the turns with other seeds (`fit.stage.FitSettings.restarts`)
  fit_second_start: str | None = None  # the articulation's second start (None: the stage's default)
  # (max, size): a welded mesh of more than max vertices is fitted through a proxy of size (None: the stage's)
  fit_proxy: tuple | None = None
  # the shading term's crease angle (`fit.articulate.ArticulationSettings.shading_crease_deg`; None: the stage's)
  fit_shading_crease: float | None = None
  fit_steps: int | None = None  # the articulation's steps (`ArticulationSettings.steps`; None: the stage's)
  command: str = ""


def _load_methods(settings: RunSettings, notes: list[str]) -> dict[str, ModelMethod]:
  models: dict[str, ModelMethod] = {}
  if settings.use_model:
    if settings.checkpoint is None and not os.path.isdir(model_io.BUNDLED_MODEL):
      notes.append(f"model: skipped, no bundled model at {model_io.BUNDLED_MODEL} (give --checkpoint)")
    else:
      models["model"] = ModelMethod(settings.checkpoint)
      if models["model"].representation != "lbs":
        raise UserError(f"--checkpoint is a '{models['model'].representation}' model; give it as "
                        "--offsets-checkpoint", models["model"].path)
  if settings.offsets_checkpoint is not None:
    models["offsets"] = ModelMethod(settings.offsets_checkpoint)
    if models["offsets"].representation != "vertex_offsets":
      raise UserError(f"--offsets-checkpoint is a '{models['offsets'].representation}' model, not "
                      "'vertex_offsets'", models["offsets"].path)
  for model in models.values():
    model.check_frames(settings.num_frames)
  return models


def _oracle_config(settings: RunSettings, models: dict[str, ModelMethod]) -> OracleConfig:
  num_components = settings.oracle_components
  if num_components is None:
    num_components = next((m.num_components for m in models.values() if m.representation == "lbs"), 32)
  cfg = OracleConfig(num_components=num_components, init=settings.oracle_init)
  if settings.oracle_iters is not None:
    cfg = dataclasses.replace(cfg, num_iters=settings.oracle_iters)
  try:
    return cfg.validate()
  except ValueError as e:
    raise UserError(f"bad oracle setting: {e}") from None


def score_window(pred: MethodOutput, win: Window, gt_surfaces: np.ndarray, protocol: metrics.Protocol
                 ) -> dict[str, float]:
  """Scores of one method on one window (see the module docstring)."""
  center_3, scale = _unit_box(win.sequence.vertices[0])
  pred_norm = np.asarray(pred.vertices, np.float64)
  # float32, as a mesh file would hold it: scoring a written prediction gives the same numbers.
  pred_src = (pred_norm / scale + center_3).astype(np.float32)
  scores = metrics.score_sequence(pred_src, win.sequence.faces, gt_surfaces, protocol=protocol)
  gt_norm = (win.sequence.vertices.astype(np.float64) - center_3) * scale
  scores["vertex_l2"] = float(np.mean(np.linalg.norm(pred_norm - gt_norm, axis=-1)))
  if pred.weights is not None:
    scores["lat_per_vertex"] = float(metrics.active_components_per_vertex(pred.weights))
    scores["lat_per_shape"] = float(metrics.active_components_per_shape(pred.weights))
  return scores


def _export_mesh_frames(folder: str, verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray) -> None:
  os.makedirs(folder, exist_ok=True)
  for t, verts in enumerate(verts_TxVx3):
    data = trimesh.Trimesh(np.asarray(verts, np.float32), faces_Fx3, process=False).export(file_type="glb")
    atomic.write_bytes(os.path.join(folder, f"mesh_{t:02d}.glb"), data)


def run_benchmark(settings: RunSettings, log: Callable[[str], None] = _log) -> dict[str, Any]:
  """Runs every method on every window and writes `<results_dir>/<name>.{json,md}`; returns the JSON's dict."""
  if not re.fullmatch(r"[A-Za-z0-9_.-]+", settings.name) or settings.name.startswith("."):
    raise UserError(f"--name must be a plain file name (letters, digits, _ . -), got {settings.name!r}")
  if settings.num_frames < 2:
    raise UserError(f"--frames must be at least 2, got {settings.num_frames}")
  notes: list[str] = []
  models = _load_methods(settings, notes)
  oracle_cfg = _oracle_config(settings, models)
  windows, skipped = collect_windows(settings.inputs, settings.synthetic, settings.synthetic_seed,
                                     num_frames=settings.num_frames, fps=settings.fps,
                                     all_windows=settings.all_windows, max_windows=settings.max_windows)
  if not windows:
    raise UserError("no benchmark windows: give animated glTF/.npz inputs or --synthetic N"
                    + (f" ({len(skipped)} input(s) skipped: {skipped[0]['input']}: {skipped[0]['reason']})"
                       if skipped else ""))
  method_names = ["static", "oracle"] + list(models)
  if settings.fit:
    if "model" not in models:
      raise UserError("--fit needs the model (it starts from its prediction)")
    method_names += list(fit_methods.METHODS)
  renderers: dict[int, Any] = {}
  per_method: dict[str, dict[str, dict[str, float]]] = {m: {} for m in method_names}
  seconds: dict[str, float] = {m: 0.0 for m in method_names}
  fit_seconds: dict[str, list[float]] = {}
  fit_cfg = fit_methods.fit_settings(settings.fit_sequential, settings.fit_turns_margin, settings.fit_restarts,
                                     settings.fit_second_start, settings.fit_proxy, settings.fit_shading_crease,
                                     settings.fit_steps)
  inputs = []
  for i, win in enumerate(windows):
    seq = win.sequence
    center_3, scale = _unit_box(seq.vertices[0])
    norm_TxVx3 = ((seq.vertices.astype(np.float64) - center_3) * scale).astype(np.float32)
    gt_surfaces = metrics.surfaces_from_mesh(seq.vertices, seq.faces, settings.protocol.num_samples, seed=GT_SEED)
    outputs: dict[str, MethodOutput] = {}
    t0 = time.perf_counter()
    outputs["static"] = MethodOutput(np.repeat(norm_TxVx3[:1], seq.num_frames, axis=0))
    seconds["static"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = fit_oracle(norm_TxVx3, oracle_cfg)
    outputs["oracle"] = MethodOutput(fit.vertices, fit.weights)
    seconds["oracle"] += time.perf_counter() - t0
    frames_by_size: dict[int, np.ndarray] = {}  # the first model's video of each size is the one exported
    videos: dict[tuple, np.ndarray] = {}
    for name, model in models.items():
      size = model.config.image_size
      views = _model_views(settings, model)
      key = (size, tuple(views["azimuth_deg"]), tuple(views["elevation_deg"]))
      if key not in videos:
        if size not in renderers:
          renderers[size] = Renderer(size, size)
        videos[key] = render_window(win, size, settings.view_seed, renderers[size], views)
        frames_by_size.setdefault(size, videos[key])
      t0 = time.perf_counter()
      outputs[name] = model.predict(videos[key], norm_TxVx3[0], seq.faces)
      seconds[name] += time.perf_counter() - t0
    if settings.fit:
      model = models["model"]
      if FIT_VIDEO_SIZE not in renderers:
        renderers[FIT_VIDEO_SIZE] = Renderer(FIT_VIDEO_SIZE, FIT_VIDEO_SIZE)
      fitted = fit_methods.run(win.uid, norm_TxVx3, seq.faces, model.last_prediction, model.num_components - 1,
                               settings.view_seed, _model_views(settings, model), renderers[FIT_VIDEO_SIZE],
                               fit_cfg)
      for name, (verts, weights, spent) in fitted.items():
        outputs[name] = MethodOutput(verts, weights)
        seconds[name] += spent
        fit_seconds.setdefault(name, []).append(spent)
    for name in method_names:
      per_method[name][win.uid] = score_window(outputs[name], win, gt_surfaces, settings.protocol)
    log(f"[{i + 1}/{len(windows)}] {win.uid}: " + ", ".join(
        f"{name} CD-Motion {per_method[name][win.uid]['paper_cd_motion']:.3g}" for name in method_names))
    inputs.append({"uid": win.uid, "source": win.source, "clip": win.clip, "start": win.start,
                   "num_frames": seq.num_frames, "padded_frames": win.padded_frames,
                   "num_vertices": seq.num_vertices, "num_faces": int(len(seq.faces)),
                   "oracle_init_error": fit.init_error, "oracle_error": fit.error})
    if settings.export_dir is not None:
      _export_window(settings.export_dir, win, gt_surfaces, frames_by_size, outputs, center_3, scale)
  results = {
      "name": settings.name,
      "command": settings.command,
      "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "machine": machine_description(),
      "protocol": dataclasses.asdict(settings.protocol),
      "settings": {
          "num_frames": settings.num_frames, "fps": settings.fps, "all_windows": settings.all_windows,
          "max_windows": settings.max_windows, "view_seed": settings.view_seed, "gt_seed": GT_SEED,
          "synthetic": settings.synthetic, "synthetic_seed": settings.synthetic_seed,
          "oracle": dataclasses.asdict(oracle_cfg),
          **({"fit": {"sequential": settings.fit_sequential, "turns_margin": fit_cfg.turns_margin,
                      "restarts": fit_cfg.restarts, "second_start": fit_cfg.second_start,
                      "max_vertices": fit_cfg.max_vertices, "proxy_vertices": fit_cfg.proxy_vertices}}
             if settings.fit else {}),
          "models": {name: {"path": os.path.abspath(m.path), "representation": m.representation,
                            "num_components": m.num_components, "image_size": m.config.image_size,
                            "step": m.meta.get("step"),
                            "views": {k: list(v) for k, v in _model_views(settings, m).items()}}
                     for name, m in models.items()},
      },
      "methods": method_names,
      "inputs": inputs,
      "skipped": skipped,
      "notes": notes,
      "seconds": {k: round(v, 3) for k, v in seconds.items()},
      "seconds_per_window": {k: round(v / max(len(windows), 1), 3) for k, v in seconds.items()},
      "per_input": per_method,
      "mean": {name: mean_scores(per_method[name], RUN_KEYS) for name in method_names},
  }
  os.makedirs(settings.results_dir, exist_ok=True)
  base = os.path.join(settings.results_dir, settings.name)
  atomic.write_text(base + ".json", json.dumps(results, indent=1))
  atomic.write_text(base + ".md", markdown_report(results))
  log(f"wrote {base}.json and {base}.md")
  return results


def _export_window(export_dir: str, win: Window, gt_surfaces: np.ndarray, frames_by_size: dict[int, np.ndarray],
                   outputs: dict[str, MethodOutput], center_3: np.ndarray, scale: float) -> None:
  """ActionBench's layout for other tools: gt/<uid>/surfaces.npy, inputs/<uid>/{mesh.glb, video_<S>.mp4},
  <method>/<uid>/mesh_XX.glb (source coordinates)."""
  seq = win.sequence
  gt_folder = os.path.join(export_dir, "gt", win.uid)
  os.makedirs(gt_folder, exist_ok=True)
  buffer = _io.BytesIO()
  np.save(buffer, gt_surfaces)
  atomic.write_bytes(os.path.join(gt_folder, "surfaces.npy"), buffer.getvalue())
  in_folder = os.path.join(export_dir, "inputs", win.uid)
  os.makedirs(in_folder, exist_ok=True)
  atomic.write_bytes(os.path.join(in_folder, "mesh.glb"),
                     trimesh.Trimesh(seq.vertices[0], seq.faces, process=False).export(file_type="glb"))
  for size, frames in frames_by_size.items():
    write_mp4(os.path.join(in_folder, f"video_{size}.mp4"), frames, seq.fps)
  for name, out in outputs.items():
    _export_mesh_frames(os.path.join(export_dir, name, win.uid),
                        (np.asarray(out.vertices, np.float64) / scale + center_3).astype(np.float32), seq.faces)


# ----------------------------------------------------------------------------------------------- reports


def machine_description() -> dict[str, Any]:
  cpu = platform.processor() or ""
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
  except OSError:
    pass
  devices = jax.devices()
  return {"platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
          "python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
          "devices": f"{len(devices)} x {devices[0].device_kind}"}


def _fmt(value: float | None) -> str:
  return "-" if value is None else f"{value:.4g}"


def _table(rows: list[tuple[list[str], dict[str, float]]], lead: list[str], last: str | None = None,
           last_cells: list[str] | None = None) -> list[str]:
  """A markdown table of the run's scores, after the `lead` cells of each row; `last`: one more column's header,
  `last_cells` its cell in each row."""
  extra = [] if last is None else [last]
  lines = ["| " + " | ".join(lead + [COLUMNS[k] for k in RUN_KEYS] + extra) + " |",
           "|" + "---|" * (len(lead) + len(RUN_KEYS) + len(extra))]
  for i, (cells, scores) in enumerate(rows):
    lines.append("| " + " | ".join(cells + [_fmt(scores.get(k)) for k in RUN_KEYS]
                                   + ([] if last is None else [last_cells[i]])) + " |")
  return lines


def markdown_report(results: dict[str, Any]) -> str:
  """The results as a markdown page: conventions, the command, date and machine, mean and per-input tables."""
  p, s, m = results["protocol"], results["settings"], results["machine"]
  oracle = s["oracle"]
  windows = (f"all windows at a stride of {s['num_frames']} (at most {s['max_windows']} per clip)"
             if s["all_windows"] else "the first window of each clip")
  lines = [
      f"# Benchmark: {results['name']}", "",
      f"Made by `{results['command']}` on {results['date']}.", "",
      f"Machine: {m['platform']}; {m['cpu']} ({m['cpu_count']} cores); Python {m['python']}, JAX {m['jax']} on "
      f"{m['backend']} ({m['devices']}).", "",
      f"Inputs: {len(results['inputs'])} windows of {s['num_frames']} frames at {s['fps']:g} fps, {windows}; "
      f"synthetic test seeds from {s['synthetic_seed']} ({s['synthetic']} objects). Each window is normalized by "
      "its first frame to the unit box and rendered as the training data is (orbit camera from a seeded "
      f"viewpoint, view seed {s['view_seed']}, white background).", "",
      f"Protocol: {p['num_samples']} surface points per predicted frame, ICP on {p['icp_points']}-point subsets "
      f"({p['icp_iters']} Adam iterations, lr {p['icp_lr']:g}, 24 axis-aligned starts), chamfer with "
      f"{p['num_queries']} queries per side, seed {p['seed']}; ground truth: {p['num_samples']} tracked surface "
      f"points of the window (seed {s['gt_seed']}). ActionBench's sizes are 100000 / 10000 / 200 iterations. On a "
      "shape with a rotational symmetry (a cube, a cylinder) the best of the 24 ICP starts can be a symmetric pose "
      "whose tie with the right one is broken by sampling noise: CD-4D and CD-Motion are then unreliable there (even "
      "an exact prediction can score above the static baseline).", "",
      "Columns: *raw* = ActionBench's convention (the source's own units, no scale factor); *x100 box* = the "
      "paper's convention (both clouds moved by the transform that puts the ground truth's frame-0 bounding box "
      "in the unit box, the protocol run again, distances x100); *Vtx L2 box* = mean vertex distance over frames "
      "and vertices in the unit box of the window's first frame; *Lat./Vtx*, *Lat./Shape* = non-root components "
      "with weight > 0.01 per vertex (mean) and per shape, for methods with skinning weights. Lower is better "
      "except for the last two.", "",
      "Methods: `static` = the first frame repeated; `oracle` = "
      f"J = {oracle['num_components']} rigid components + softmax weights fitted to the ground-truth vertices "
      f"({oracle['num_iters']} Adam iterations, {oracle['init']} init; the representation's upper bound)"
      + "".join(f"; `{name}` = {info['representation']} model at {info['path']} (J = {info['num_components']}, "
                f"{info['image_size']} px, step {info['step']})" for name, info in s["models"].items())
      + ("; `model+fit` = the model's prediction fitted to the window's video (256 px, the render's masks, camera "
         "estimated from the video), `model+fit known camera` = the same with the true camera, `static+fit` = the "
         "fit from no motion with k-means parts as weights, `global oracle` = the L2-optimal rigid motion per frame, "
         "`articulation oracle` = the network's weights with each component's motion fitted to the ground truth, "
         "`truth` = the window's own vertices (the protocol's floor) (see `blarm_jax.eval.fit_methods`)"
         if any(m in results["methods"] for m in fit_methods.METHODS) else "")
      + ".", "",
      f"## Mean over {len(results['inputs'])} inputs", "",
  ]
  per_window = results.get("seconds_per_window", {})
  lines += _table([([name], results["mean"][name]) for name in results["methods"]], ["method"], "s / window",
                  [f"{per_window[name]:.2f}" if name in per_window else "-" for name in results["methods"]])
  lines += ["", "## Per input", ""]
  lines += _table([([uid if j == 0 else "", name], results["per_input"][name][uid])
                   for uid in [x["uid"] for x in results["inputs"]]
                   for j, name in enumerate(results["methods"])], ["input", "method"])
  lines += ["", "## Inputs", "", "| input | source | clip | start | vertices | faces | note |",
            "|---|---|---|---|---|---|---|"]
  for x in results["inputs"]:
    note = f"padded by {x['padded_frames']} held frames" if x["padded_frames"] else ""
    lines.append(f"| {x['uid']} | {x['source']} | {x['clip'] or '-'} | {x['start']} | {x['num_vertices']} | "
                 f"{x['num_faces']} | {note} |")
  if results["skipped"]:
    lines += ["", "## Skipped", ""] + [f"- {x['input']}: {x['reason']}" for x in results["skipped"]]
  if results["notes"]:
    lines += ["", "## Notes", ""] + [f"- {n}" for n in results["notes"]]
  lines += ["", "Seconds per method (all inputs): " + ", ".join(f"{k} {v:.1f}" for k, v in results["seconds"].items()),
            "", "Seconds per window: " + ", ".join(f"{k} {v:.2f}" for k, v in
                                                  results.get("seconds_per_window", {}).items()), ""]
  return "\n".join(lines)


def score_report(results: dict[str, Any]) -> str:
  """A plain-text table of `score_folders`' results."""
  header = ["uid"] + [COLUMNS[k] for k in SCORE_KEYS]
  rows = [[uid] + [_fmt(s.get(k)) for k in SCORE_KEYS] for uid, s in results["per_uid"].items()]
  rows.append([f"mean ({results['num_uids']})"] + [_fmt(results["mean"].get(k)) for k in SCORE_KEYS])
  widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
  return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in [header] + rows)
