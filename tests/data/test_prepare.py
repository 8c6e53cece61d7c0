"""Data preparation: determinism, resume, bad inputs, geometry of the records against the source, framing."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import numpy as np
import pytest
from array_record.python.array_record_module import ArrayRecordReader

from blarm_jax.data import pipeline, prepare, synthetic
from blarm_jax.errors import UserError
from blarm_jax.render import camera as cam

SMALL = prepare.PrepareConfig(num_frames=4, stride=2, resolution=32, num_points=64, max_windows_per_sequence=2)


def _records(path: str) -> list[dict[str, np.ndarray]]:
  reader = ArrayRecordReader(path)
  try:
    return [pipeline.decode_example(r) for r in reader.read_all()]
  finally:
    reader.close()


def _sha256(path: str) -> str:
  with open(path, "rb") as f:
    return hashlib.sha256(f.read()).hexdigest()


def _shards(out_dir: str, split: str = "train") -> list[str]:
  return sorted(os.path.join(out_dir, n) for n in os.listdir(out_dir)
                if n.startswith(split + "-") and n.endswith(".array_record"))


def _mtimes(paths: list[str]) -> list[int]:
  return [os.stat(p).st_mtime_ns for p in paths]


def _point_triangle_distance(p_Nx3: np.ndarray, tri_Fx3x3: np.ndarray) -> np.ndarray:
  """Brute force: the distance of every point to every triangle `(N, F)` (plane inside, else nearest edge)."""
  p = np.asarray(p_Nx3, np.float64)[:, None, :]
  a, b, c = (np.asarray(tri_Fx3x3, np.float64)[None, :, k, :] for k in range(3))

  def segment(x0, x1):
    d = x1 - x0
    len2 = np.maximum((d * d).sum(-1), 1e-30)
    u = np.clip(((p - x0) * d).sum(-1) / len2, 0.0, 1.0)
    return np.linalg.norm(p - (x0 + u[..., None] * d), axis=-1)

  n = np.cross(b - a, c - a)
  n_len = np.linalg.norm(n, axis=-1)
  n_unit = n / np.maximum(n_len, 1e-30)[..., None]
  height = ((p - a) * n_unit).sum(-1)
  q = p - height[..., None] * n_unit
  inside = np.ones(height.shape, bool)
  for x0, x1 in ((a, b), (b, c), (c, a)):
    inside &= (np.cross(x1 - x0, q - x0) * n).sum(-1) >= 0
  inside &= n_len > 1e-12
  edges = np.minimum(np.minimum(segment(a, b), segment(b, c)), segment(c, a))
  return np.where(inside, np.abs(height), edges)


def test_point_triangle_distance_reference():
  """The brute-force distance used below, against points built at known distances from one triangle."""
  tri = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
  pts = np.array([[0.2, 0.2, 0.3], [0.2, 0.2, -0.5], [2.0, 0.0, 0.0], [-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]])
  want = np.array([0.3, 0.5, 1.0, np.sqrt(2.0), np.sqrt(2.0) / 2])
  np.testing.assert_allclose(_point_triangle_distance(pts, tri)[:, 0], want, atol=1e-12)


def test_same_seed_same_shards_any_worker_count(tmp_path):
  items = prepare.discover([], 3, 5)
  one = prepare.prepare(str(tmp_path / "one"), items, SMALL, items_per_shard=1, workers=1, progress=False)
  two = prepare.prepare(str(tmp_path / "two"), items, SMALL, items_per_shard=1, workers=2, progress=False)
  other = prepare.prepare(str(tmp_path / "other"), items, SMALL.__class__(**{**SMALL.__dict__, "seed": 1}),
                          items_per_shard=1, progress=False)
  files_one, files_two = _shards(str(tmp_path / "one")), _shards(str(tmp_path / "two"))
  assert [os.path.basename(p) for p in files_one] == [os.path.basename(p) for p in files_two]
  assert len(files_one) == 3
  for a, b in zip(files_one, files_two):
    with open(a, "rb") as fa, open(b, "rb") as fb:
      assert fa.read() == fb.read()
  # The manifest's checksums are those of the files, and its counts those of the records.
  for manifest, files in ((one, files_one), (two, files_two)):
    assert [s["sha256"] for s in manifest["shards"]] == [_sha256(p) for p in files]
    counts = [len(_records(p)) for p in files]
    assert [s["num_examples"] for s in manifest["shards"]] == counts
    assert manifest["num_examples"] == sum(counts) == 3 * 2  # 3 objects, 2 windows each
    assert manifest["config"]["resolution"] == SMALL.resolution
  with open(tmp_path / "one" / pipeline.MANIFEST, "rb") as fa, open(tmp_path / "two" / pipeline.MANIFEST, "rb") as fb:
    assert fa.read() == fb.read()
  # Another seed: other viewpoints and samples.
  assert all(a["sha256"] != b["sha256"] for a, b in zip(one["shards"], other["shards"]))


def test_rerun_skips_finished_shards_and_redoes_corrupted(tmp_path, capsys):
  out = str(tmp_path / "ds")
  items = prepare.discover([], 3, 0)
  prepare.prepare(out, items, SMALL, items_per_shard=1, progress=False)
  files = _shards(out)
  shas, mtimes = [_sha256(p) for p in files], _mtimes(files)
  capsys.readouterr()

  prepare.prepare(out, items, SMALL, items_per_shard=1, progress=False)
  assert _mtimes(files) == mtimes
  assert "wrote 0 examples in 0 shard(s), 3 shard(s) already done" in capsys.readouterr().err

  # Flip bytes in the middle of shard 1 (same size): its checksum fails, so it alone is written again.
  with open(files[1], "r+b") as f:
    f.seek(os.path.getsize(files[1]) // 2)
    chunk = f.read(16)
    f.seek(-len(chunk), os.SEEK_CUR)
    f.write(bytes(255 - x for x in chunk))
  assert _sha256(files[1]) != shas[1]
  prepare.prepare(out, items, SMALL, items_per_shard=1, progress=False)
  new_mtimes = _mtimes(files)
  assert new_mtimes[0] == mtimes[0] and new_mtimes[2] == mtimes[2] and new_mtimes[1] != mtimes[1]
  assert [_sha256(p) for p in files] == shas
  # A missing shard file is written again too; its sidecar alone does not count.
  os.remove(files[2])
  prepare.prepare(out, items, SMALL, items_per_shard=1, progress=False)
  assert _sha256(files[2]) == shas[2] and _mtimes(files)[:2] == new_mtimes[:2]

  # Other settings or other inputs make other shards: nothing stale is kept.
  reseeded = prepare.PrepareConfig(**{**SMALL.__dict__, "seed": 7})
  manifest = prepare.prepare(out, items, reseeded, items_per_shard=1, progress=False)
  assert all(a != b for a, b in zip([_sha256(p) for p in files], shas))
  assert manifest["config"]["seed"] == 7
  before = [_sha256(p) for p in files]
  prepare.prepare(out, prepare.discover([], 3, 100), reseeded, items_per_shard=1, progress=False)
  assert all(a != b for a, b in zip([_sha256(p) for p in files], before))


def test_bad_input_is_reported_and_skipped(tmp_path, gltf_dir, capsys):
  src = tmp_path / "inputs"
  src.mkdir()
  for name in ("BoxAnimated.glb", "AnimatedMorphCube.glb"):
    shutil.copy(gltf_dir / name, src / name)
  data = (gltf_dir / "BoxAnimated.glb").read_bytes()
  (src / "broken.glb").write_bytes(data[:len(data) // 2])
  (src / "empty.npz").write_bytes(b"")
  out = tmp_path / "ds"
  rc = prepare.main([str(src), "--out", str(out), "--frames", "4", "--resolution", "32", "--points", "32",
                     "--max-windows", "1", "--items-per-shard", "1", "--synthetic", "1"])
  err = capsys.readouterr().err
  assert rc == 0
  skipped_lines = [line for line in err.splitlines() if line.startswith("skipped ")]
  assert len(skipped_lines) == 2
  assert any(str(src / "broken.glb") in line for line in skipped_lines)
  assert any(str(src / "empty.npz") in line for line in skipped_lines)

  sidecars = {}
  for name in os.listdir(out):
    if name.endswith(".array_record.json"):
      with open(out / name) as f:
        meta = json.load(f)
      (label,) = meta["inputs"]
      sidecars[label] = meta
  for bad in ("broken.glb", "empty.npz"):
    meta = sidecars[str(src / bad)]
    assert meta["num_examples"] == 0 and [s["input"] for s in meta["skipped"]] == [str(src / bad)]
    assert len(_records(str(out / meta["file"]))) == 0
  for good in ("BoxAnimated.glb", "AnimatedMorphCube.glb", "synthetic:0"):
    label = good if good.startswith("synthetic") else str(src / good)
    meta = sidecars[label]
    assert meta["num_examples"] >= 1 and not meta["skipped"]
    assert len(_records(str(out / meta["file"]))) == meta["num_examples"]
  with open(out / pipeline.MANIFEST) as f:
    manifest = json.load(f)
  assert sorted(s["input"] for s in manifest["skipped"]) == sorted(str(src / b) for b in ("broken.glb", "empty.npz"))

  # glTF examples have no part labels, the synthetic ones do: batches of the mixed folder keep one structure.
  n = manifest["num_examples"]
  batch = next(pipeline.make_iterator(str(out), pipeline.PipelineConfig(batch_size=n, shuffle=False, num_epochs=1)))
  assert batch["part_labels"].shape == (n, 32) and batch["part_labels"].dtype == np.int32
  labelled = (batch["part_labels"] >= 0).all(axis=1)
  unknown = (batch["part_labels"] == -1).all(axis=1)
  assert labelled.sum() == sidecars["synthetic:0"]["num_examples"] == 1 and unknown.sum() == n - 1


def _reference_window(seed: int, start: int, cfg: prepare.PrepareConfig):
  """The source window of a synthetic item, normalized here by the unit box of its first frame."""
  # A longer sequence extends the same motion (time is in seconds): the window does not depend on its length.
  seq = synthetic.generate(seed, num_frames=start + cfg.num_frames + 5, fps=cfg.fps)
  verts = seq.vertices[start:start + cfg.num_frames].astype(np.float64)
  lo, hi = verts[0].min(axis=0), verts[0].max(axis=0)
  verts = (verts - (lo + hi) / 2) / (hi - lo).max()
  return verts, seq.faces, seq.part_labels


def test_trajectories_lie_on_every_frame_of_the_normalized_source(tmp_path):
  cfg = prepare.PrepareConfig(num_frames=4, stride=3, resolution=16, num_points=48, max_windows_per_sequence=2,
                              seed=3)
  seeds = (11, 12)
  out = str(tmp_path / "ds")
  prepare.prepare(out, prepare.discover([], len(seeds), seeds[0]), cfg, items_per_shard=1, progress=False)
  files = _shards(out)
  assert len(files) == len(seeds)
  for seed, path in zip(seeds, files):
    records = _records(path)
    assert len(records) == 2  # window starts 0 and 3
    for start, rec in zip((0, 3), records):
      verts_TxVx3, faces, part_labels = _reference_window(seed, start, cfg)
      traj, points, normals = rec["trajectories"], rec["points"], rec["normals"]
      assert traj.shape == (cfg.num_frames, cfg.num_points, 3) and traj.dtype == np.float32
      assert rec["frames"].shape == (cfg.num_frames, cfg.resolution, cfg.resolution, 3)
      np.testing.assert_allclose(traj[0], points, atol=1e-6)
      # The first frame is in the unit box: its samples fill [-1/2, 1/2] along its longest side at most.
      assert np.abs(points).max() <= 0.5 + 1e-5
      for t in range(cfg.num_frames):
        dist_NxF = _point_triangle_distance(traj[t], verts_TxVx3[t][faces])
        assert dist_NxF.min(axis=1).max() < 1e-5, (seed, start, t)
      if "face_index" in rec:  # where the samples lie, if stored: their corners carried through every frame
        corners = verts_TxVx3[:, faces[rec["face_index"]]]  # (T, N, 3 corners, 3)
        np.testing.assert_allclose(traj, np.einsum("tnkc,nk->tnc", corners, rec["barycentric"]), atol=1e-5)
      # The motion is real (the test would not notice a frozen copy of frame 0 otherwise).
      assert np.abs(traj[-1] - traj[0]).max() > 1e-3
      # Normals: unit, along the normal of the face the sample lies on; part label of one of its corners.
      closest_F = _point_triangle_distance(points, verts_TxVx3[0][faces]).argmin(axis=1)
      tri = verts_TxVx3[0][faces[closest_F]]
      face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
      face_n /= np.linalg.norm(face_n, axis=-1, keepdims=True)
      np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-5)
      assert np.abs((normals * face_n).sum(-1)).min() > 1 - 1e-4
      assert all(rec["part_labels"][i] in part_labels[faces[closest_F[i]]] for i in range(cfg.num_points))


def test_window_starts_and_padding():
  cfg = prepare.PrepareConfig(num_frames=4, stride=3, max_windows_per_sequence=3)
  assert prepare.window_starts(4, cfg) == [0]
  assert prepare.window_starts(2, cfg) == [0]
  assert prepare.window_starts(10, cfg) == [0, 3, 6]
  assert prepare.window_starts(20, cfg) == [0, 3, 6]


def test_rendered_object_stays_inside_every_frame(tmp_path):
  cfg = prepare.PrepareConfig(num_frames=8, stride=4, resolution=48, num_points=16, elevation_min=-80.0,
                              elevation_max=85.0, max_windows_per_sequence=1, seed=2)
  out = str(tmp_path / "ds")
  prepare.prepare(out, prepare.discover([], 5, 40), cfg, items_per_shard=5, progress=False)
  (path,) = _shards(out)
  records = _records(path)
  assert len(records) == 5
  for rec in records:
    frames = rec["frames"]
    assert frames.shape == (8, 48, 48, 3) and frames.dtype == np.uint8
    foreground = (frames != 255).any(axis=-1)  # the background is white
    border = np.concatenate([foreground[:, 0], foreground[:, -1], foreground[:, :, 0], foreground[:, :, -1]], 1)
    assert not border.any()
    assert foreground.any(axis=(1, 2)).all()
    # Framed tightly: over the window the object comes close to some border of the image.
    rows, cols = np.nonzero(foreground.any(axis=0))
    gap = min(rows.min(), cols.min(), 47 - rows.max(), 47 - cols.max())
    assert gap <= 0.15 * 48


def test_camera_follows_the_azimuth_and_elevation_bands(tmp_path):
  """With one-value bands the camera is known: the surface samples of every frame, projected through it, land on
  the rendered object; through the camera a quarter turn away, many do not."""
  azimuth, elevation = 30.0, 20.0
  cfg = prepare.PrepareConfig(num_frames=4, stride=4, resolution=64, num_points=256, azimuth_min=azimuth,
                              azimuth_max=azimuth, elevation_min=elevation, elevation_max=elevation,
                              max_windows_per_sequence=1, seed=5)
  out = str(tmp_path / "ds")
  seed = 21
  prepare.prepare(out, prepare.discover([], 1, seed), cfg, items_per_shard=1, progress=False)
  (rec,) = _records(_shards(out)[0])
  verts_TxVx3, _, _ = _reference_window(seed, 0, cfg)
  foreground = (rec["frames"] != 255).any(axis=-1)

  def hit_fraction(az: float) -> float:
    distance = cam.framing_distance(verts_TxVx3.reshape(-1, 3), az, elevation, cfg.fov_deg)
    camera = cam.orbit(az, elevation, distance, fov_deg=cfg.fov_deg)
    hits = []
    for t in range(cfg.num_frames):
      pixels, _ = camera.project(rec["trajectories"][t].astype(np.float64), 64, 64)
      cols, rows = np.clip(np.floor(pixels).astype(int), 0, 63).T
      hits.append(foreground[t, rows, cols])
    return float(np.mean(hits))

  assert hit_fraction(azimuth) > 0.97
  assert hit_fraction(azimuth + 90.0) < 0.9


def test_bad_bands_are_refused(tmp_path):
  with pytest.raises(UserError, match="--azimuth MIN MAX needs MIN <= MAX"):
    prepare.main(["--out", str(tmp_path / "ds"), "--synthetic", "1", "--azimuth", "40", "10"])
  assert not os.path.exists(tmp_path / "ds")


def test_window_starts_from_a_later_first_frame():
  cfg = prepare.PrepareConfig(num_frames=4, stride=3, max_windows_per_sequence=3, first_frame=5)
  assert prepare.window_starts(20, cfg) == [5, 8, 11]
  assert prepare.window_starts(9, cfg) == [5]  # frames 5-8: one whole window
  assert prepare.window_starts(8, cfg) == []  # no whole window from frame 5 on; nothing is padded
  assert prepare.window_starts(3, cfg) == []


def test_views_of_windows_from_the_first_frame(tmp_path):
  """`views_per_window` K: K examples of each window, all on the source window that starts at its frame (from
  `first_frame` on), each seen from its own camera and sampled anew; the first is the single-view example."""
  base = dict(num_frames=4, stride=3, resolution=24, num_points=32, max_windows_per_sequence=2, seed=4,
              first_frame=2)
  seed, views = 31, 3
  one, many = str(tmp_path / "one"), str(tmp_path / "many")
  prepare.prepare(one, prepare.discover([], 1, seed), prepare.PrepareConfig(**base), progress=False)
  cfg = prepare.PrepareConfig(**base, views_per_window=views)
  prepare.prepare(many, prepare.discover([], 1, seed), cfg, progress=False)
  single, multi = _records(_shards(one)[0]), _records(_shards(many)[0])
  assert len(single) == 2 and len(multi) == 2 * views
  for w, start in enumerate((2, 5)):
    verts_TxVx3, faces, _ = _reference_window(seed, start, cfg)
    group = multi[views * w:views * (w + 1)]
    assert sorted(group[0]) == sorted(single[w])
    for key in single[w]:
      np.testing.assert_array_equal(group[0][key], single[w][key])
    for rec in group:
      for t in range(cfg.num_frames):
        assert _point_triangle_distance(rec["trajectories"][t], verts_TxVx3[t][faces]).min(axis=1).max() < 1e-5
    for a, b in ((0, 1), (0, 2), (1, 2)):
      assert np.abs(group[a]["frames"].astype(int) - group[b]["frames"]).mean() > 1.0  # another camera
      assert not np.allclose(group[a]["points"], group[b]["points"])  # other samples


def test_a_shard_from_before_a_setting_existed_counts_as_made_with_its_default(tmp_path):
  out = str(tmp_path / "ds")
  items = prepare.discover([], 1, 3)
  prepare.prepare(out, items, SMALL, progress=False)
  sidecar = _shards(out)[0] + ".json"
  with open(sidecar) as f:
    meta = json.load(f)
  for name in ("first_frame", "views_per_window"):
    del meta["config"][name]
  with open(sidecar, "w") as f:
    json.dump(meta, f)
  labels = [it.label for it in items]
  assert prepare.shard_is_done(out, "train", 0, labels, SMALL)
  assert not prepare.shard_is_done(out, "train", 0, labels, prepare.PrepareConfig(**{**SMALL.__dict__,
                                                                                      "views_per_window": 2}))


@pytest.mark.parametrize("flag, value, problem", [("--views", "0", "--views must be >= 1, got 0"),
                                                  ("--first-frame", "-1", "--first-frame must be >= 0, got -1")])
def test_bad_views_or_first_frame_are_refused(tmp_path, flag, value, problem):
  out = str(tmp_path / "ds")
  with pytest.raises(UserError, match=f"^{out}: {problem}$"):
    prepare.main(["--out", out, "--synthetic", "1", flag, value])
  assert not os.path.exists(out)
