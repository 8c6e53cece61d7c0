"""`python -m blarm_jax.data.prepare`: animated meshes -> rendered training examples in ArrayRecord shards.

Sources: folders (or files) of animated glTF (.glb/.gltf, every clip), sequence `.npz` files (DESIGN.md), and
the procedural generator (`--synthetic N` objects from `--synthetic-seed`). Each sequence is cut into T-frame
windows at a stride (from `--first-frame` on: a later start holds out the beginning of every clip, such as the
windows an evaluation scores); each window is normalized by its first frame (unit box, appendix C of the paper),
seen from a random viewpoint (a band of azimuths, all by default, and a band of elevations), rendered, and
sampled: N surface points of the first frame with their normals and their positions in every frame (the same face
and barycentric coordinates). `--views K` makes K such examples of every window, each from its own viewpoint and
with its own samples: a few sequences can then weigh as much as many.

Work is split into shards of `--items-per-shard` source items; each shard is written by one worker to a temporary
name, renamed when complete, and described by a sidecar `.json` (examples, checksum, inputs, settings, skipped
inputs). Re-running skips shards whose checksum is intact and that were made of the same inputs with the same
settings; any other shard is written again. `manifest.json` lists every finished shard of the folder (all splits)
with counts, the settings and checksums, and every skipped input. A file that cannot be read (or fails anywhere
on its way to examples) is reported and skipped whole; the others are written.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence as Seq  # Seq: a sequence type (`Sequence` is the data class)
import dataclasses
import hashlib
import json
import multiprocessing
import os
import sys
from typing import Iterator

from array_record.python.array_record_module import ArrayRecordWriter
import numpy as np
from tqdm import tqdm

from blarm_jax.data import pipeline, synthetic
from blarm_jax.data.sequence import Sequence, load_sequence
from blarm_jax.errors import UserError, run_cli
from blarm_jax.geometry import pad_frames, strided_window_starts
from blarm_jax.io import atomic, gltf, mesh
from blarm_jax.render import camera as cam, renderer as render_mod

GLTF_EXT = (".glb", ".gltf")


@dataclasses.dataclass(frozen=True)
class PrepareConfig:
  num_frames: int = 16
  stride: int = 8
  resolution: int = 128
  num_points: int = 2048
  elevation_min: float = cam.DEFAULT_ELEVATION_BAND[0]
  elevation_max: float = cam.DEFAULT_ELEVATION_BAND[1]
  # Azimuths are drawn uniformly from [azimuth_min, azimuth_max) degrees (render.camera.orbit's convention).
  azimuth_min: float = cam.DEFAULT_AZIMUTH_BAND[0]
  azimuth_max: float = cam.DEFAULT_AZIMUTH_BAND[1]
  fov_deg: float = 40.0
  fps: float = 24.0  # glTF clips are sampled at this rate
  max_windows_per_sequence: int = 8
  seed: int = 0
  first_frame: int = 0  # windows start at this frame or later
  views_per_window: int = 1  # examples of each window, each from its own camera and with its own samples


@dataclasses.dataclass(frozen=True)
class Item:
  """One source: a file (every clip of a glTF) or one synthetic seed."""

  kind: str  # "gltf" | "npz" | "synthetic"
  path: str = ""
  seed: int = 0

  @property
  def label(self) -> str:
    return f"synthetic:{self.seed}" if self.kind == "synthetic" else self.path


def discover(paths: Seq[str], synthetic: int, synthetic_seed: int) -> list[Item]:
  items = []
  for p in paths:
    if os.path.isdir(p):
      for root, _, files in sorted(os.walk(p)):
        for f in sorted(files):
          kind = _kind(f)
          if kind:
            items.append(Item(kind, os.path.join(root, f)))
    elif os.path.isfile(p):
      kind = _kind(p)
      if not kind:
        raise UserError("not a .glb, .gltf or .npz file", p)
      items.append(Item(kind, p))
    else:
      raise UserError("no such file or folder", p)
  items += [Item("synthetic", seed=synthetic_seed + i) for i in range(synthetic)]
  return items


def _kind(name: str) -> str | None:
  ext = os.path.splitext(name)[1].lower()
  return "gltf" if ext in GLTF_EXT else "npz" if ext == ".npz" else None


def load_item(item: Item, cfg: PrepareConfig) -> list[Sequence]:
  if item.kind == "synthetic":
    return [synthetic.generate(item.seed, num_frames=cfg.first_frame + cfg.num_frames + cfg.stride * 2,
                               fps=cfg.fps)]
  if item.kind == "npz":
    return [Sequence.load_npz(item.path)]
  clips = gltf.list_clips(item.path)
  if not clips:
    return [load_sequence(item.path, fps=cfg.fps)]
  return [load_sequence(item.path, clip=i, fps=cfg.fps) for i in range(len(clips))]


def window_starts(num_frames: int, cfg: PrepareConfig) -> list[int]:
  """Window starts at the stride from `cfg.first_frame`. From frame 0, a sequence shorter than a window is padded
  by holding its last frame; from a later frame, only whole windows are cut (a short sequence gives none)."""
  return strided_window_starts(num_frames, cfg.num_frames, cfg.stride, first_frame=cfg.first_frame,
                               max_windows=cfg.max_windows_per_sequence)


def pad_window(seq: Sequence, length: int) -> Sequence:
  """The sequence with its last frame held up to `length` frames (itself when already that long)."""
  if seq.num_frames >= length:
    return seq
  return dataclasses.replace(seq, vertices=pad_frames(seq.vertices, length))


def make_example(seq: Sequence, cfg: PrepareConfig, rng: np.random.Generator, renderer) -> dict[str, np.ndarray]:
  """One normalized, rendered, sampled window."""
  seq = seq.normalized()
  verts_TxVx3 = seq.vertices
  points_Nx3, normals_Nx3, face_N, bary_Nx3 = mesh.sample_surface(
      verts_TxVx3[0], seq.faces, cfg.num_points, seed=int(rng.integers(2**31)))
  traj_TxNx3 = mesh.interpolate_barycentric(verts_TxVx3, seq.faces, face_N, bary_Nx3)
  azimuth = float(rng.uniform(cfg.azimuth_min, cfg.azimuth_max))
  elevation = float(rng.uniform(cfg.elevation_min, cfg.elevation_max))
  distance = cam.framing_distance(verts_TxVx3.reshape(-1, 3), azimuth, elevation, cfg.fov_deg)
  camera = cam.orbit(azimuth, elevation, distance, target=(0.0, 0.0, 0.0), fov_deg=cfg.fov_deg)
  frames, _ = renderer.render_sequence(verts_TxVx3, seq.faces, camera, vertex_colors=seq.vertex_colors,
                                       uv=seq.uv, texture=seq.texture)
  example = {
      "frames": np.asarray(frames, np.uint8),
      "points": points_Nx3.astype(np.float32),
      "normals": normals_Nx3.astype(np.float32),
      "trajectories": traj_TxNx3.astype(np.float32),
      # Where each sample lies on the mesh: per-face or per-vertex features (PartField) are read off it later.
      "face_index": face_N.astype(np.int32),
      "barycentric": bary_Nx3.astype(np.float32),
  }
  if seq.part_labels is not None:
    # The dominant part of the triangle corner with the largest barycentric weight.
    corner = seq.faces[face_N, np.argmax(bary_Nx3, axis=-1)]
    example["part_labels"] = seq.part_labels[corner].astype(np.int32)
  return example


def examples_of_item(item: Item, cfg: PrepareConfig, item_index: int, renderer) -> Iterator[dict[str, np.ndarray]]:
  for clip_index, seq in enumerate(load_item(item, cfg)):
    for start in window_starts(seq.num_frames, cfg):
      window = pad_window(seq.window(start, cfg.num_frames), cfg.num_frames)
      for view in range(cfg.views_per_window):
        # The first view's stream is the one a single view has always drawn.
        rng = np.random.default_rng([cfg.seed, item_index, clip_index, start] + ([view] if view else []))
        yield make_example(window, cfg, rng, renderer)


def _file_sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def shard_name(split: str, index: int) -> str:
  return f"{split}-{index:05d}.array_record"


def shard_is_done(out_dir: str, split: str, index: int, inputs: Seq[str] | None = None,
                  cfg: PrepareConfig | None = None) -> bool:
  """Whether the shard's file matches its sidecar's checksum (and, if given, was made of `inputs` with `cfg`)."""
  sidecar = os.path.join(out_dir, shard_name(split, index) + ".json")
  data = os.path.join(out_dir, shard_name(split, index))
  if not (os.path.isfile(sidecar) and os.path.isfile(data)):
    return False
  try:
    with open(sidecar) as f:
      meta = json.load(f)
    # Other inputs (a folder that changed) or other settings make another shard: the old one is stale.
    if inputs is not None and meta.get("inputs") != list(inputs):
      return False
    # A setting the sidecar lacks was added later: the shard was made with its default.
    if cfg is not None and {**dataclasses.asdict(PrepareConfig()), **meta.get("config", {})} != dataclasses.asdict(cfg):
      return False
    return meta.get("sha256") == _file_sha256(data)
  except (OSError, json.JSONDecodeError):
    return False


def write_shard(args) -> dict:
  """Worker: renders every example of one shard's items into one ArrayRecord file (atomically)."""
  out_dir, split, index, items, first_item_index, cfg = args

  renderer = render_mod.Renderer(cfg.resolution, cfg.resolution)
  path = os.path.join(out_dir, shard_name(split, index))
  skipped, count, key_counts = [], 0, {}
  with atomic.atomic_path(path) as tmp:
    writer = ArrayRecordWriter(tmp, "group_size:1")
    for offset, item in enumerate(items):
      try:
        # An item is written whole or not at all: a file that fails in its last clip leaves no examples behind.
        # `source_item`: which of this shard's "inputs" the example came from (its mesh, for PartField features).
        records = [(pipeline.encode_example(e), sorted(e))
                   for e in ({**e, "source_item": np.int32(offset)}
                             for e in examples_of_item(item, cfg, first_item_index + offset, renderer))]
      except render_mod.EGLUnavailableError:
        raise
      except Exception as e:  # noqa: BLE001  (whatever breaks on one input file must not stop the others)
        problem = str(e) if isinstance(e, UserError) else f"{type(e).__name__}: {e}"
        skipped.append({"input": item.label, "problem": problem})
        continue
      for record, keys in records:
        writer.write(record)
        for key in keys:
          key_counts[key] = key_counts.get(key, 0) + 1
      count += len(records)
    writer.close()
  meta = {"file": shard_name(split, index), "split": split, "num_examples": count, "sha256": _file_sha256(path),
          "inputs": [it.label for it in items], "skipped": skipped, "key_counts": key_counts,
          "config": dataclasses.asdict(cfg)}
  atomic.write_text(path + ".json", json.dumps(meta, indent=1))
  return meta


def write_manifest(out_dir: str, cfg: PrepareConfig) -> dict:
  shards, skipped, key_counts = [], [], {}
  for name in sorted(os.listdir(out_dir)):
    if name.endswith(".array_record.json"):
      with open(os.path.join(out_dir, name)) as f:
        meta = json.load(f)
      skipped += meta.get("skipped", [])
      if meta["num_examples"] > 0:
        shards.append({k: meta[k] for k in ("file", "split", "num_examples", "sha256")})
        for key, n in meta.get("key_counts", {}).items():
          key_counts[key] = key_counts.get(key, 0) + n
  manifest = {
      "num_examples": sum(s["num_examples"] for s in shards),
      "splits": {sp: sum(s["num_examples"] for s in shards if s["split"] == sp)
                 for sp in sorted({s["split"] for s in shards})},
      "config": dataclasses.asdict(cfg),
      "example_keys": ["frames", "points", "normals", "trajectories", "face_index", "barycentric", "source_item",
                       "part_labels (synthetic only)"],
      # How many examples hold each key: the pipeline completes keys that only some examples have.
      "key_counts": dict(sorted(key_counts.items())),
      "shards": shards,
      "skipped": skipped,
  }
  atomic.write_text(os.path.join(out_dir, pipeline.MANIFEST), json.dumps(manifest, indent=1))
  return manifest


def prepare(out_dir: str, items: list[Item], cfg: PrepareConfig, *, split: str = "train", items_per_shard: int = 16,
            workers: int = 1, progress: bool = True) -> dict:
  os.makedirs(out_dir, exist_ok=True)
  jobs = []
  for index, start in enumerate(range(0, len(items), items_per_shard)):
    shard_items = items[start:start + items_per_shard]
    if not shard_is_done(out_dir, split, index, [it.label for it in shard_items], cfg):
      jobs.append((out_dir, split, index, shard_items, start, cfg))
  skipped_shards = len(range(0, len(items), items_per_shard)) - len(jobs)
  bar = tqdm(total=len(jobs), desc=f"prepare {split}", unit="shard", disable=not progress, file=sys.stderr)
  results = []
  if workers > 1 and len(jobs) > 1:
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
      for meta in pool.imap_unordered(write_shard, jobs):
        results.append(meta)
        bar.update()
  else:
    for job in jobs:
      results.append(write_shard(job))
      bar.update()
  bar.close()
  manifest = write_manifest(out_dir, cfg)
  bad = [s for r in results for s in r["skipped"]]
  print(f"{split}: wrote {sum(r['num_examples'] for r in results)} examples in {len(results)} shard(s), "
        f"{skipped_shards} shard(s) already done; the folder holds {manifest['num_examples']} examples "
        f"({manifest['splits']})", file=sys.stderr)
  for s in bad:
    print(f"skipped {s['input']}: {s['problem']}", file=sys.stderr)
  return manifest


def main(argv: Seq[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m blarm_jax.data.prepare", description=__doc__.split("\n")[0])
  p.add_argument("inputs", nargs="*", help="glTF/.npz files or folders of them")
  p.add_argument("--out", required=True, help="dataset folder (shards + manifest.json)")
  p.add_argument("--split", default="train", help="split name of the shards written by this run (train, eval, ...)")
  p.add_argument("--synthetic", type=int, default=0, help="number of procedural articulated objects to add")
  p.add_argument("--synthetic-seed", type=int, default=0, help="seed of the first procedural object")
  p.add_argument("--frames", type=int, default=16)
  p.add_argument("--stride", type=int, default=8)
  p.add_argument("--resolution", type=int, default=128)
  p.add_argument("--points", type=int, default=2048)
  p.add_argument("--elevation", type=float, nargs=2, default=cam.DEFAULT_ELEVATION_BAND, metavar=("MIN", "MAX"))
  p.add_argument("--azimuth", type=float, nargs=2, default=cam.DEFAULT_AZIMUTH_BAND, metavar=("MIN", "MAX"),
                 help="band of camera azimuths in degrees (default all around)")
  p.add_argument("--fps", type=float, default=24.0)
  p.add_argument("--max-windows", type=int, default=8, help="windows per sequence at most")
  p.add_argument("--first-frame", type=int, default=0,
                 help="windows start at this frame or later (e.g. --first-frame 16 leaves out every clip's first "
                      "16-frame window)")
  p.add_argument("--views", type=int, default=1, help="examples of each window, each from its own camera")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--items-per-shard", type=int, default=16)
  p.add_argument("--workers", type=int, default=1)
  args = p.parse_args(argv)
  cam.check_band("--azimuth", args.azimuth, args.out)
  cam.check_band("--elevation", args.elevation, args.out)
  if args.first_frame < 0:
    raise UserError(f"--first-frame must be >= 0, got {args.first_frame}", args.out)
  if args.views < 1:
    raise UserError(f"--views must be >= 1, got {args.views}", args.out)
  cfg = PrepareConfig(num_frames=args.frames, stride=args.stride, resolution=args.resolution,
                      num_points=args.points, elevation_min=args.elevation[0], elevation_max=args.elevation[1],
                      azimuth_min=args.azimuth[0], azimuth_max=args.azimuth[1], fps=args.fps,
                      max_windows_per_sequence=args.max_windows, seed=args.seed, first_frame=args.first_frame,
                      views_per_window=args.views)
  items = discover(args.inputs, args.synthetic, args.synthetic_seed)
  if not items:
    raise UserError("nothing to prepare: give glTF/.npz inputs or --synthetic N", args.out)
  manifest = prepare(args.out, items, cfg, split=args.split, items_per_shard=args.items_per_shard,
                     workers=args.workers)
  return 0 if manifest["num_examples"] > 0 else 1


if __name__ == "__main__":
  run_cli(main)
