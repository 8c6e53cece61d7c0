"""`python -m blarm_jax.features`: run the frozen encoders once over a prepared dataset, keep their outputs.

  python -m blarm_jax.features --data data/paper --out data/paper_features \
      --dinov3 weights/dinov3-vitl16-pretrain-lvd1689m --triposg weights/TripoSG --partfield partfield_out --batch 8

`--out` becomes a prepared dataset like `--data` (every split, the same shard names, a manifest) whose records hold

  video_tokens  (T,K,C) float16  DINOv3 patch tokens of the frames resized to --image-size (K = (size/16)^2)
  shape_tokens  (M,C)   float16  TripoSG latent means of all N stored points with their normals (M = 2048)
  part_features (N,P)   float16  PartField features at the stored points (with --partfield)

(float16 halves the bytes at a relative rounding of ~5e-4; `--token-dtype float32` stores them exactly) and every
other key of the source record unchanged. The tokens replace the frames: `frames` are dropped from
records that get `video_tokens` (the source folder keeps them; `--keep-frames` keeps a copy), because training on
cached features never reads them (16 frames of 512 x 512 pixels are 12 MiB per example). Size it beforehand: ViT-L/16
tokens of 16 frames at 512 px are 32 MiB per example in float16; where that is too much disk, encoding in the
training step (experiments/configs/paper.py:online) spends compute instead. Without `--dinov3` (or `--triposg`)
that input is left as it is, to be encoded during training.

The shape encoder sees all N stored points; training without cached shape tokens encodes the `data.num_points`
sampled ones, so the two agree when `data.num_points` is the stored count (10,000 in the paper's configuration).

PartField runs outside this project, with its own code, on the source meshes; `--partfield DIR` names the folder
of its outputs, one `.npy` per mesh file: `part_feat_<stem>_0.npy` (PartField's name) or `<stem>.npy`, with one row
per face or per vertex of the mesh as this project's readers load it. Each record's `source_item`, `face_index`
and `barycentric` (written by `blarm_jax.data.prepare`) find its mesh and carry the features to its points.

The manifest gains `features`: which encoders made the tokens (folder, config hash, sizes) and one hash of all
the settings that change the values; each shard's sidecar records that hash and its source shard's checksum.
Shards are written to a temporary name and renamed when whole; a re-run skips shards whose file, hash and source
are unchanged, rewrites those whose source changed, and refuses a folder made with other encoders or settings.
Encoding runs data-parallel over the local devices (the batch is rounded up to a multiple of their count).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence as Seq  # Seq: a sequence type (`Sequence` is the data class)
import dataclasses
import functools
import hashlib
import json
import os
import sys
from typing import Any, Iterator

from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter
import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import numpy as np
from tqdm import tqdm

from blarm_jax.backbones import frozen, partfield
from blarm_jax.backbones.dinov3 import DINOv3Config, target_size
from blarm_jax.backbones.triposg import TripoSGShapeEncoder
from blarm_jax.data import pipeline, prepare
from blarm_jax.data.sequence import Sequence, load_sequence
from blarm_jax.errors import UserError, run_cli
from blarm_jax.geometry import pad_frames
from blarm_jax.io import atomic, gltf

TOKEN_DTYPES = ("float16", "float32")


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
  """What to compute. Empty folders skip that encoder."""

  dinov3: str = ""  # DINOv3 checkpoint folder (config.json + model.safetensors)
  dinov3_variant: str = ""  # e.g. "vitl16": refuse a checkpoint of another size ("" = any)
  triposg: str = ""  # TripoSG folder (holding vae/) or its vae/ folder
  partfield: str = ""  # folder of PartField's per-mesh .npy outputs
  image_size: int = 512  # frames are resized to this square size for DINOv3
  batch_size: int = 4  # examples per encoder call
  keep_frames: bool = False  # keep `frames` next to `video_tokens`
  compute_dtype: str = "float32"  # "float32" or "bfloat16" inside the encoders
  token_dtype: str = "float16"  # how tokens and part features are stored: "float16" (half the bytes) or "float32"


def describe(cfg: FeatureConfig) -> dict[str, Any]:
  """The manifest's record of the encoders and settings (config files only, no weights read), with its hash."""
  if cfg.token_dtype not in TOKEN_DTYPES:
    raise UserError(f"--token-dtype must be one of {TOKEN_DTYPES}, got {cfg.token_dtype!r}")
  record: dict[str, Any] = {"token_dtype": cfg.token_dtype, "compute_dtype": cfg.compute_dtype,
                            "frames_kept": bool(cfg.keep_frames or not cfg.dinov3)}
  if cfg.dinov3:
    folder = frozen.check_folder(cfg.dinov3, "dinov3", "--dinov3")
    frozen.check_dinov3_variant(folder, cfg.dinov3_variant)
    raw = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    patch = DINOv3Config.from_hf_json(folder / "config.json").patch_size
    side = target_size(cfg.image_size, cfg.image_size, patch, cfg.image_size)[0] // patch
    record["video"] = {"encoder": "dinov3", "path": os.path.abspath(folder),
                       "config_sha256": frozen.config_sha256(folder, "dinov3"),
                       "hidden_size": raw.get("hidden_size"), "num_layers": raw.get("num_hidden_layers"),
                       "patch_size": patch, "image_size": cfg.image_size, "grid_hw": [side, side]}
  if cfg.triposg:
    folder = frozen.check_folder(cfg.triposg, "triposg", "--triposg")
    raw = json.loads(frozen.triposg_config_path(folder).read_text(encoding="utf-8"))
    defaults = {f.name: f.default for f in dataclasses.fields(TripoSGShapeEncoder) if f.name in
                ("features", "num_tokens", "seed", "input_scale")}
    record["shape"] = {"encoder": "triposg", "path": os.path.abspath(folder),
                       "config_sha256": frozen.config_sha256(folder, "triposg"),
                       "width": raw.get("latent_channels"), **defaults}
  if cfg.partfield:
    if not os.path.isdir(cfg.partfield):
      raise UserError("not a folder (--partfield names the folder of PartField's .npy outputs)", cfg.partfield)
    record["part"] = {"encoder": "partfield", "path": os.path.abspath(cfg.partfield)}
  record["hash"] = features_hash(record)
  return record


def features_hash(record: dict[str, Any]) -> str:
  """Hash of everything that changes the stored values; folders are left out, so moved weights still match."""
  def strip(node):
    if isinstance(node, dict):
      return {k: strip(v) for k, v in node.items() if k not in ("path", "hash")}
    return node
  return hashlib.sha256(json.dumps(strip(record), sort_keys=True).encode()).hexdigest()


# ----------------------------------------------------------------------------------------------------------------
# The encoders, data-parallel over the local devices.


@functools.partial(jax.jit, static_argnames=("module", "dtype"))
def _encode_video(module: Any, variables: Any, frames_BxTxHxWx3: jax.Array, dtype: Any) -> jax.Array:
  return module.apply(variables, frames_BxTxHxWx3).tokens.astype(dtype)


@functools.partial(jax.jit, static_argnames=("module", "dtype"))
def _encode_shape(module: Any, variables: Any, points_BxNx3: jax.Array, normals_BxNx3: jax.Array,
                  dtype: Any) -> jax.Array:
  return module.apply(variables, points_BxNx3, normals_BxNx3).astype(dtype)


class _Encoders:
  """Loaded frozen encoders and their jitted forward passes, the batch split over the local devices.

  The jitted functions are module-level and keyed by the (hashable) encoder modules, so another run in the same
  process with the same architectures compiles nothing.
  """

  def __init__(self, cfg: FeatureConfig):
    dtype = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}.get(cfg.compute_dtype)
    if dtype is None:
      raise UserError(f"--compute-dtype must be float32 or bfloat16, got {cfg.compute_dtype!r}")
    mesh = Mesh(np.asarray(jax.local_devices()), ("data",))
    self.batch_size = -(-cfg.batch_size // mesh.devices.size) * mesh.devices.size
    self._rows = NamedSharding(mesh, P("data"))
    replicated = NamedSharding(mesh, P())
    token_dtype = np.dtype(cfg.token_dtype)
    self.video = self.shape = None
    if cfg.dinov3:
      video_module, params = frozen.open_dinov3(cfg.dinov3, image_size=cfg.image_size,
                                                  variant=cfg.dinov3_variant, dtype=dtype, field="--dinov3")
      video_vars = jax.device_put({"params": params}, replicated)
      self.video = functools.partial(_encode_video, video_module, video_vars, dtype=token_dtype)
    if cfg.triposg:
      shape_module, params = frozen.open_triposg(cfg.triposg, dtype=dtype, field="--triposg")
      shape_vars = jax.device_put({"params": params}, replicated)
      self.shape = functools.partial(_encode_shape, shape_module, shape_vars, dtype=token_dtype)

  def run(self, fn, *arrays_BxN: np.ndarray) -> np.ndarray:
    """`fn` on a batch padded (repeating its last row) to the fixed batch size: one compilation per shape."""
    count = arrays_BxN[0].shape[0]
    padded = [pad_frames(a, self.batch_size) for a in arrays_BxN]
    out = fn(*(jax.device_put(a, self._rows) for a in padded))
    return np.asarray(jax.device_get(out))[:count]


# ----------------------------------------------------------------------------------------------------------------
# PartField outputs -> features at the stored points.


class _PartField:
  """Reads PartField's file for each source mesh once and carries it to an example's points."""

  def __init__(self, folder: str, prepare_cfg: prepare.PrepareConfig):
    self.folder = folder
    self.prepare_cfg = prepare_cfg
    self._cache: dict[str, tuple[Any, np.ndarray]] = {}

  def _mesh_faces(self, label: str) -> tuple[np.ndarray, int]:
    ext = os.path.splitext(label)[1].lower()
    if label.startswith("synthetic:") or ext not in prepare.GLTF_EXT + (".npz",):
      raise UserError(f"example from {label!r}: PartField features need a mesh file as the source")
    if not os.path.isfile(label):
      raise UserError("source mesh of the dataset not found (run from the folder data preparation ran in)", label)
    if ext == ".npz":
      seq = Sequence.load_npz(label)
    else:
      seq = load_sequence(label, clip=0 if gltf.list_clips(label) else None, fps=self.prepare_cfg.fps)
    return seq.faces, seq.num_vertices

  def _features(self, label: str):
    if label not in self._cache:
      stem = os.path.splitext(os.path.basename(label))[0]
      names = (f"part_feat_{stem}_0.npy", f"{stem}.npy")
      found = [os.path.join(self.folder, n) for n in names if os.path.isfile(os.path.join(self.folder, n))]
      if not found:
        raise UserError(f"no PartField features for {label} (expected {names[0]} or {names[1]})", self.folder)
      faces_Fx3, num_vertices = self._mesh_faces(label)
      self._cache[label] = (partfield.read_partfield_features(found[0], len(faces_Fx3), num_vertices), faces_Fx3)
    return self._cache[label]

  def at_points(self, label: str, example: dict[str, np.ndarray], record_path: str) -> np.ndarray:
    features, faces_Fx3 = self._features(label)
    face_index_N = example["face_index"]
    if face_index_N.max(initial=0) >= len(faces_Fx3):
      raise UserError(f"an example's face_index exceeds the {len(faces_Fx3)} faces of {label}: the mesh changed "
                      "since the dataset was prepared", record_path)
    return partfield.features_at_points(features, faces_Fx3, face_index_N, example["barycentric"])


# ----------------------------------------------------------------------------------------------------------------
# Shards.


def _read_shard(path: str) -> list[dict[str, np.ndarray]]:
  reader = ArrayRecordReader(path)
  try:
    return [pipeline.decode_example(r) for r in reader.read_all()]
  finally:
    reader.close()


def _batches(examples: list[dict[str, np.ndarray]], size: int) -> Iterator[list[int]]:
  """Runs of consecutive example indices of one input shape, at most `size` long."""
  def shape_key(e):
    return tuple(np.shape(e[k]) for k in ("frames", "points") if k in e)
  run: list[int] = []
  for i, e in enumerate(examples):
    if run and (len(run) == size or shape_key(examples[run[0]]) != shape_key(e)):
      yield run
      run = []
    run.append(i)
  if run:
    yield run


def _encode_shard(src_path: str, dst_path: str, label_of: list[str], cfg: FeatureConfig, encs: _Encoders,
                  part: _PartField | None) -> dict[str, int]:
  examples = _read_shard(src_path)
  need = (["frames"] if encs.video else []) + (["face_index", "barycentric", "source_item"] if part else [])
  for key in need:
    if examples and key not in examples[0]:
      raise UserError(f"the examples have no {key!r}" + (" (prepare the dataset again: older preparations did not "
                                                          "store it)" if key != "frames" else ""), src_path)
  key_counts: dict[str, int] = {}
  with atomic.atomic_path(dst_path) as tmp:
    writer = ArrayRecordWriter(tmp, "group_size:1")
    for run in _batches(examples, encs.batch_size):
      group = [examples[i] for i in run]
      if encs.video:
        tokens = encs.run(encs.video, np.stack([e["frames"] for e in group]))
        for e, t in zip(group, tokens):
          e["video_tokens"] = t
          if not cfg.keep_frames:
            del e["frames"]
      if encs.shape:
        tokens = encs.run(encs.shape, np.stack([e["points"] for e in group]), np.stack([e["normals"] for e in group]))
        for e, t in zip(group, tokens):
          e["shape_tokens"] = t
      for e in group:
        if part is not None:
          item = int(e["source_item"])
          if not 0 <= item < len(label_of):
            raise UserError(f"an example's source_item {item} is not one of the shard's {len(label_of)} inputs",
                            src_path)
          e["part_features"] = part.at_points(label_of[item], e, src_path).astype(cfg.token_dtype)
        writer.write(pipeline.encode_example(e))
        for key in e:
          key_counts[key] = key_counts.get(key, 0) + 1
    writer.close()
  return key_counts


def _sidecar(path: str) -> dict[str, Any] | None:
  try:
    with open(path + ".json") as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError):
    return None


def cache_features(data_dir: str, out_dir: str, cfg: FeatureConfig, progress: bool = True) -> dict[str, Any]:
  """Writes the cached-feature dataset of `data_dir` into `out_dir` (see the module docstring); its manifest."""
  if not (cfg.dinov3 or cfg.triposg or cfg.partfield):
    raise UserError("nothing to compute: give --dinov3, --triposg and/or --partfield")
  if os.path.abspath(out_dir) == os.path.abspath(data_dir):
    raise UserError("--out must be another folder than --data (the source dataset is kept)", out_dir)
  if cfg.batch_size < 1 or cfg.image_size < 1:
    raise UserError("--batch and --image-size must be positive")
  source = pipeline.read_manifest(data_dir)
  record = describe(cfg)
  os.makedirs(out_dir, exist_ok=True)
  for name in sorted(os.listdir(out_dir)):
    if name.endswith(".array_record.json"):
      meta = _sidecar(os.path.join(out_dir, name[:-len(".json")])) or {}
      if meta.get("features_hash") not in (None, record["hash"]):
        raise UserError(f"holds features made with other encoders or settings ({name}); write to another --out "
                        "folder or empty this one", out_dir)
  prepare_cfg = prepare.PrepareConfig(**{f.name: source["config"][f.name] for f in
                                         dataclasses.fields(prepare.PrepareConfig) if f.name in source["config"]})
  part = _PartField(cfg.partfield, prepare_cfg) if cfg.partfield else None

  todo = []
  for shard in source["shards"]:
    src = os.path.join(data_dir, shard["file"])
    if not os.path.isfile(src):
      raise UserError("shard listed in the manifest is missing", src)
    dst = os.path.join(out_dir, shard["file"])
    meta = _sidecar(dst)
    done = (meta is not None and os.path.isfile(dst) and meta.get("features_hash") == record["hash"]
            and meta.get("source_sha256") == shard["sha256"] and meta.get("sha256") == prepare._file_sha256(dst))
    if not done:
      todo.append((shard, src, dst))
  encs = _Encoders(cfg) if todo else None
  for shard, src, dst in tqdm(todo, desc="features", unit="shard", disable=not progress, file=sys.stderr):
    label_of = (_sidecar(src) or {}).get("inputs", [])
    key_counts = _encode_shard(src, dst, label_of, cfg, encs, part)
    meta = {"file": shard["file"], "split": shard.get("split", "train"), "num_examples": shard["num_examples"],
            "sha256": prepare._file_sha256(dst), "source_sha256": shard["sha256"], "features_hash": record["hash"],
            "key_counts": key_counts}
    atomic.write_text(dst + ".json", json.dumps(meta, indent=1))
  manifest = _write_manifest(data_dir, out_dir, source, record)
  print(f"features: wrote {len(todo)} shard(s), {len(source['shards']) - len(todo)} already done; "
        f"{manifest['num_examples']} examples ({manifest['splits']}) in {out_dir}", file=sys.stderr)
  return manifest


def _write_manifest(data_dir: str, out_dir: str, source: dict[str, Any], record: dict[str, Any]) -> dict[str, Any]:
  shards, key_counts = [], {}
  for shard in source["shards"]:
    meta = _sidecar(os.path.join(out_dir, shard["file"]))
    shards.append({k: meta[k] for k in ("file", "split", "num_examples", "sha256")})
    for key, n in meta.get("key_counts", {}).items():
      key_counts[key] = key_counts.get(key, 0) + n
  keys = [k for k in source.get("example_keys", []) if k != "frames" or record["frames_kept"]]
  keys += [k for k, part in (("video_tokens", "video"), ("shape_tokens", "shape"), ("part_features", "part"))
           if part in record and k not in keys]
  manifest = {
      **source,
      "num_examples": sum(s["num_examples"] for s in shards),
      "splits": {sp: sum(s["num_examples"] for s in shards if s["split"] == sp)
                 for sp in sorted({s["split"] for s in shards})},
      "example_keys": keys,
      "key_counts": dict(sorted(key_counts.items())),
      "shards": shards,
      "features": record,
      "source": os.path.abspath(data_dir),
  }
  atomic.write_text(os.path.join(out_dir, pipeline.MANIFEST), json.dumps(manifest, indent=1))
  return manifest


def main(argv: Seq[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m blarm_jax.features",
                              description="Runs the frozen encoders once over a prepared dataset and writes a "
                                          "dataset of their outputs beside it.")
  p.add_argument("--data", required=True, help="a prepared dataset (python -m blarm_jax.data.prepare)")
  p.add_argument("--out", required=True, help="the new dataset folder with cached features")
  p.add_argument("--dinov3", default="", help="DINOv3 checkpoint folder (config.json + model.safetensors)")
  p.add_argument("--dinov3-variant", default="", help=f"refuse other sizes: one of {sorted(frozen.DINOV3_VARIANTS)}")
  p.add_argument("--triposg", default="", help="TripoSG folder (holding vae/) or its vae/ folder")
  p.add_argument("--partfield", default="", help="folder of PartField's per-mesh .npy outputs")
  p.add_argument("--batch", type=int, default=4, help="examples per encoder call")
  p.add_argument("--image-size", type=int, default=512, help="side the frames are resized to for DINOv3")
  p.add_argument("--keep-frames", action="store_true", help="keep the frames next to the video tokens")
  p.add_argument("--compute-dtype", default="float32", choices=("float32", "bfloat16"),
                 help="precision inside the encoders")
  p.add_argument("--token-dtype", default="float16", choices=TOKEN_DTYPES,
                 help="storage of tokens and part features (float16: half the bytes; float32: exact)")
  args = p.parse_args(argv)
  cfg = FeatureConfig(dinov3=args.dinov3, dinov3_variant=args.dinov3_variant, triposg=args.triposg,
                      partfield=args.partfield, image_size=args.image_size, batch_size=args.batch,
                      keep_frames=args.keep_frames, compute_dtype=args.compute_dtype,
                      token_dtype=args.token_dtype)
  cache_features(args.data, args.out, cfg)
  return 0


if __name__ == "__main__":
  run_cli(main)
