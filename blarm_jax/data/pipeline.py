"""The training input pipeline: prepared shards -> seeded, per-process, fixed-shape batches (grain).

A prepared dataset is a folder with `manifest.json` and ArrayRecord shards (written by `blarm_jax.data.prepare`).
Where a dataset is named, several folders separated by commas read as one: their shards, concatenated in order
(e.g. many synthetic objects and a few real clips prepared with `--views`).
Each record is one training example, an `.npz` byte string (no pickle) with

  frames        (T,H,W,3) uint8    the rendered video
  points        (N,3)     float32  surface samples of the canonical (first, normalized) frame
  normals       (N,3)     float32  their normals
  trajectories  (T,N,3)   float32  ground-truth positions of those samples in every frame
  part_labels   (N,)      int32    optional, the synthetic generator's ground-truth part of each sample; in a
                                   folder where some examples have them, the pipeline gives the others -1
                                   (unknown), so that batches mixing sources keep one structure
  face_index    (N,)      int32    optional, the triangle each sample lies on
  barycentric   (N,3)     float32  optional, its barycentric coordinates in that triangle
  part_features (N,P)     float    optional, PartField features of the samples
  video_tokens  (T,K,C)   float16  optional, cached frozen video-encoder tokens (replace `frames`)
  shape_tokens  (M,C)     float16  optional, cached frozen shape-encoder tokens

The batch order is fully determined by the seed and independent of how many processes read it: a global shuffle
re-seeded every epoch defines a stream of examples; global batch `j` is stream positions `j*B .. j*B+B-1`, and
process `p` of `P` reads rows `p*B/P .. (p+1)*B/P - 1` of each global batch, so concatenating the processes' rows in
process order gives the single-process batch. Augmentation is seeded by (seed, stream position), so it too does not
depend on the process count. Each example carries its stream position as `example_index`. The iterator's
`get_state()` / `set_state()` restore the exact position, which the training checkpoints save.

Damaged or hostile shards: every array header of a record is checked against the bytes the record holds before
anything is allocated (and a record decodes to at most `limits.MAX_EXAMPLE_BYTES`); manifests are read within the
JSON limits of `blarm_jax.io.limits`. Each failure is one UserError.
"""

from __future__ import annotations

import dataclasses
import io
import os
import threading
import zipfile
from typing import TYPE_CHECKING, Any, Iterator, Mapping

import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.io import limits

if TYPE_CHECKING:
  import grain  # imported where used: it pulls in jax, which data-preparation workers have no use for

MANIFEST = "manifest.json"
FLOAT_KEYS = ("points", "normals", "trajectories", "part_features", "video_tokens", "shape_tokens")
# Arrays with one row per sampled point: a subset of the points takes the same rows of each.
PER_POINT_KEYS = ("points", "normals", "part_labels", "part_features", "face_index", "barycentric")
# Keys of a stored example that are bookkeeping of data preparation (the features cache reads them), not inputs.
PREPARATION_KEYS = ("face_index", "barycentric", "source_item")


def encode_example(example: Mapping[str, np.ndarray]) -> bytes:
  """One example -> `.npz` bytes (uncompressed: frames are already small and decode speed matters)."""
  buf = io.BytesIO()
  np.savez(buf, **{k: np.asarray(v) for k, v in example.items()})
  return buf.getvalue()


# The pipeline's read threads decode records concurrently, and numpy parses each .npy header with
# `ast.literal_eval`. On CPython 3.11 the AST constructor keeps its recursion depth in state shared by all threads,
# so two parses at once can fail with "SystemError: AST constructor recursion depth mismatch" (CPython gh-106905;
# seen here on 3.11.7, in a training run's read thread). Decoding is serialized (its array copies are cheap next to
# the augmentation, which stays parallel).
_DECODE_LOCK = threading.Lock()


def decode_example(record: bytes, source: str | None = None) -> dict[str, np.ndarray]:
  """The arrays of one record; a damaged one (or one whose headers claim more than it holds) is a UserError."""
  try:
    with _DECODE_LOCK:
      _check_record(record)
      with np.load(io.BytesIO(record), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
  except UserError as e:
    raise UserError(f"not a readable prepared example ({e.problem})", source) from None
  except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
    raise UserError(f"not a readable prepared example ({type(e).__name__}: {e})", source) from None


def _check_record(record: bytes) -> None:
  """Every member's .npy header asks for no more bytes than the member holds, and the whole within the budget."""
  limits.check_npz(record, limits.MAX_EXAMPLE_BYTES)


def read_manifest(data_dir: str | os.PathLike) -> dict[str, Any]:
  path = os.path.join(data_dir, MANIFEST)
  if not os.path.isfile(path):
    raise UserError(f"not a prepared dataset (no {MANIFEST}); run `python -m blarm_jax.data.prepare` first", data_dir)
  manifest = limits.read_json_file(path, "manifest")
  if not isinstance(manifest, dict):
    raise UserError("the manifest is not a JSON object", path)
  for key in ("shards", "num_examples"):
    if key not in manifest:
      raise UserError(f"manifest has no '{key}'", path)
  return manifest


def data_dirs(spec: str | os.PathLike) -> list[str]:
  """The folders of a dataset spec: one folder, or several separated by commas (none for an empty spec)."""
  return [d.strip() for d in os.fspath(spec).split(",") if d.strip()]


def _sources(spec: str | os.PathLike, split: str) -> tuple[list[str], bool]:
  """The shards of `split` in every folder of `spec`, and whether any of the folders has part labels."""
  dirs = data_dirs(spec)
  if not dirs:
    raise UserError(f"no dataset folder given ({os.fspath(spec)!r})")
  paths, labels_somewhere = [], False
  for data_dir in dirs:
    manifest = read_manifest(data_dir)
    paths += _shard_paths(data_dir, manifest, split)
    labels_somewhere = labels_somewhere or _labels_somewhere(manifest)
  return paths, labels_somewhere


def _shard_paths(data_dir: str | os.PathLike, manifest: Mapping[str, Any], split: str) -> list[str]:
  paths = [os.path.join(data_dir, s["file"]) for s in manifest["shards"] if s.get("split", "train") == split]
  if not paths:
    raise UserError(f"no shards of split '{split}'", os.path.join(data_dir, MANIFEST))
  for p in paths:
    if not os.path.isfile(p):
      raise UserError("shard listed in the manifest is missing", p)
  return paths


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
  """What the pipeline does to each example. `num_points` <= the stored count: a random subset per example."""

  batch_size: int = 8  # global batch size; each process reads batch_size // process_count
  num_points: int | None = None
  seed: int = 0
  shuffle: bool = True
  num_epochs: int | None = None  # None: repeat forever
  brightness: float = 0.1  # colour jitter of the frames, uniform in [-b, b] (fraction of 255)
  contrast: float = 0.1  # uniform in [1-c, 1+c] about the frame mean
  num_workers: int = 0  # grain worker processes (0: in-process)
  use_cached_features: bool = False  # drop `frames` and read `video_tokens` / `shape_tokens` instead
  use_part_features: bool = True  # False: drop `part_features` (a model that does not read them)


def _labels_somewhere(manifest: Mapping[str, Any]) -> bool:
  """Whether any example of the folder has `part_labels` (manifests written before key counts: no)."""
  return manifest.get("key_counts", {}).get("part_labels", 0) > 0


def _complete(example: dict[str, np.ndarray], labels_somewhere: bool) -> dict[str, np.ndarray]:
  """Unknown part labels (-1) where other examples of the folder have labels: one structure for every example."""
  if labels_somewhere and "part_labels" not in example:
    example["part_labels"] = np.full(example["points"].shape[0], -1, np.int32)
  return example


class _ReadExample:
  """Local index -> the decoded, augmented example at its global stream position (picklable for workers)."""

  def __init__(self, stream: grain.MapDataset, cfg: PipelineConfig, process_index: int, process_count: int,
               labels_somewhere: bool = False):
    self.stream = stream
    self.cfg = cfg
    self.process_index = process_index
    self.local_batch = cfg.batch_size // process_count
    self.labels_somewhere = labels_somewhere

  def global_position(self, local_index: int) -> int:
    batch, row = divmod(local_index, self.local_batch)
    return batch * self.cfg.batch_size + self.process_index * self.local_batch + row

  def __call__(self, local_index: int) -> dict[str, np.ndarray]:
    position = self.global_position(int(local_index))
    example = _complete(decode_example(self.stream[position]), self.labels_somewhere)
    rng = np.random.default_rng([self.cfg.seed, position])
    example = augment(example, self.cfg, rng)
    example["example_index"] = np.int64(position)
    return example


def model_example(example: Mapping[str, np.ndarray], use_cached_features: bool,
                  use_part_features: bool = True) -> dict[str, np.ndarray]:
  """A copy of the example with only what training reads: the one place where an example's keys are filtered.

  Dropped: the preparation bookkeeping (`PREPARATION_KEYS`); the frames when cached features are used, the cached
  tokens otherwise; and the part features when the model does not use them (an ablation can then train on the same
  cached dataset).
  """
  drop = set(PREPARATION_KEYS) | ({"frames"} if use_cached_features else {"video_tokens", "shape_tokens"})
  if not use_part_features:
    drop.add("part_features")
  return {k: v for k, v in example.items() if k not in drop}


def take_points(example: dict[str, np.ndarray], keep_N: np.ndarray) -> dict[str, np.ndarray]:
  """A copy of the example with only the points `keep_N`: the same rows of every per-point array."""
  out = dict(example)
  for key in PER_POINT_KEYS:
    if key in out:
      out[key] = out[key][keep_N]
  out["trajectories"] = out["trajectories"][:, keep_N]
  return out


def _as_float32(example: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  return {k: (v.astype(np.float32) if k in FLOAT_KEYS else v) for k, v in example.items()}


def _check_num_points(num_points: int, example: dict[str, np.ndarray]) -> int:
  n = example["points"].shape[0]
  if num_points > n:
    raise ValueError(f"num_points={num_points} exceeds the {n} points stored per example")
  return n


def augment(example: dict[str, np.ndarray], cfg: PipelineConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
  """Colour jitter of the frames and a random subset of points; geometry is never changed (it is supervised).

  The jitter is one contrast gain about the video's mean and one brightness shift per example, so the frames of a
  video stay consistent with each other. A point subset takes the same rows of every per-point array. Only the
  keys of `model_example` are kept.
  """
  out = model_example(example, cfg.use_cached_features, cfg.use_part_features)
  if "frames" in out and (cfg.brightness > 0 or cfg.contrast > 0):
    frames = out["frames"].astype(np.float32)
    gain = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    shift = rng.uniform(-cfg.brightness, cfg.brightness) * 255.0
    mean = frames.mean()
    out["frames"] = np.clip((frames - mean) * gain + mean + shift, 0, 255).astype(np.uint8)
  if cfg.num_points is not None:
    n = _check_num_points(cfg.num_points, out)
    out = take_points(out, np.sort(rng.choice(n, size=cfg.num_points, replace=False)))
  return _as_float32(out)


def evaluation_view(example: dict[str, np.ndarray], num_points: int | None, use_cached_features: bool,
                    use_part_features: bool = True) -> dict[str, np.ndarray]:
  """What periodic evaluation feeds the model: `augment` without its randomness (no jitter, the first
  `num_points` points), so that every evaluation sees the same inputs."""
  out = model_example(example, use_cached_features, use_part_features)
  if num_points is not None:
    _check_num_points(num_points, out)
    out = take_points(out, np.arange(num_points))
  return _as_float32(out)


def make_dataset(
    data_dir: str | os.PathLike,
    cfg: PipelineConfig,
    *,
    split: str = "train",
    process_index: int = 0,
    process_count: int = 1,
) -> grain.IterDataset:
  """The per-process dataset of batches of `cfg.batch_size // process_count` examples."""
  if cfg.batch_size % process_count:
    raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {process_count} processes")
  if not 0 <= process_index < process_count:
    raise ValueError(f"process_index {process_index} is not in [0, {process_count})")
  import grain  # noqa: PLC0415  (pulls in jax: see the TYPE_CHECKING import at the top)
  paths, labels_somewhere = _sources(data_dir, split)
  source = grain.sources.ArrayRecordDataSource(paths)
  stream = grain.MapDataset.source(source)
  if cfg.shuffle:
    stream = stream.shuffle(seed=cfg.seed)
  stream = stream.repeat(cfg.num_epochs)
  num_global_batches = len(stream) // cfg.batch_size
  local_batch = cfg.batch_size // process_count
  ds = grain.MapDataset.range(num_global_batches * local_batch)
  ds = ds.map(_ReadExample(stream, cfg, process_index, process_count, labels_somewhere))
  ds = ds.batch(local_batch, drop_remainder=True)
  it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=4))
  if cfg.num_workers > 0:
    it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.num_workers))
  return it_ds


def make_iterator(data_dir, cfg: PipelineConfig, **kwargs) -> Iterator[dict[str, np.ndarray]]:
  """An iterator with `get_state()` / `set_state(state)` for exact resume."""
  return iter(make_dataset(data_dir, cfg, **kwargs))


def load_split(data_dir: str | os.PathLike, split: str, limit: int | None = None) -> list[dict[str, np.ndarray]]:
  """All examples of a (small) split in stored order, e.g. the held-out split for periodic evaluation."""
  import grain  # noqa: PLC0415  (pulls in jax: see the TYPE_CHECKING import at the top)
  paths, labels_somewhere = _sources(data_dir, split)
  source = grain.sources.ArrayRecordDataSource(paths)
  n = len(source) if limit is None else min(limit, len(source))
  return [_complete(decode_example(source[i]), labels_somewhere) for i in range(n)]
