"""The grain pipeline: exact resume, per-process rows of one global batch, seeded shuffling, augmentation bounds."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from array_record.python.array_record_module import ArrayRecordWriter

from blarm_jax.data import pipeline, prepare
from blarm_jax.errors import UserError

NUM_EXAMPLES, T, N, IMAGE = 12, 3, 10, 8


def _example(i: int, with_labels: bool = True) -> dict[str, np.ndarray]:
  rng = np.random.default_rng(1000 + i)
  points = rng.uniform(-0.5, 0.5, size=(N, 3)).astype(np.float32)
  points[0, 0] = i  # identifies the example while all its points are kept (the pipeline never moves them)
  traj = points[None] + rng.normal(scale=0.1, size=(T, 1, 3)).astype(np.float32) * np.arange(T)[:, None, None]
  example = {
      # Mostly mid-range values, a few at the extremes where the jitter clips.
      "frames": rng.integers(10, 246, size=(T, IMAGE, IMAGE, 3), dtype=np.uint8),
      "points": points,
      "normals": rng.normal(size=(N, 3)).astype(np.float32),
      "trajectories": traj.astype(np.float32),
      "face_index": rng.permutation(50)[:N].astype(np.int32),
      "barycentric": rng.dirichlet(np.ones(3), size=N).astype(np.float32),
  }
  example["frames"][0, 0, :2] = np.array([[0, 0, 0], [255, 255, 255]], np.uint8)
  if with_labels:
    example["part_labels"] = rng.integers(0, 4, size=(N,), dtype=np.int32)
  return example


def _write(out_dir, examples_per_shard: list[list[dict[str, np.ndarray]]], split: str = "train") -> str:
  """Shards and sidecars in prepare's layout, then its manifest."""
  os.makedirs(out_dir, exist_ok=True)
  for index, examples in enumerate(examples_per_shard):
    name = prepare.shard_name(split, index)
    writer = ArrayRecordWriter(os.path.join(out_dir, name), "group_size:1")
    key_counts: dict[str, int] = {}
    for e in examples:
      writer.write(pipeline.encode_example(e))
      for k in e:
        key_counts[k] = key_counts.get(k, 0) + 1
    writer.close()
    meta = {"file": name, "split": split, "num_examples": len(examples), "inputs": [], "skipped": [],
            "sha256": prepare._file_sha256(os.path.join(out_dir, name)), "key_counts": key_counts}
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
      json.dump(meta, f)
  prepare.write_manifest(str(out_dir), prepare.PrepareConfig())
  return str(out_dir)


@pytest.fixture(scope="module")
def stored():
  return [_example(i) for i in range(NUM_EXAMPLES)]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory, stored):
  # Shards of unequal size: the global stream spans them.
  return _write(tmp_path_factory.mktemp("pipeline"), [stored[:5], stored[5:]])


def _take(it, k: int) -> list[dict[str, np.ndarray]]:
  return [next(it) for _ in range(k)]


def _ids(batch) -> list[int]:
  return [int(round(float(x))) for x in batch["points"][:, 0, 0]]


def _assert_batches_equal(a, b):
  assert len(a) == len(b)
  for x, y in zip(a, b):
    assert sorted(x) == sorted(y)
    for k in x:
      np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_fixed_shapes_and_dtypes(data_dir):
  cfg = pipeline.PipelineConfig(batch_size=4, num_points=6, seed=0)
  for batch in _take(pipeline.make_iterator(data_dir, cfg), 5):  # more than one epoch
    assert batch["frames"].shape == (4, T, IMAGE, IMAGE, 3) and batch["frames"].dtype == np.uint8
    assert batch["points"].shape == batch["normals"].shape == (4, 6, 3)
    assert batch["trajectories"].shape == (4, T, 6, 3)
    assert batch["part_labels"].shape == (4, 6) and batch["part_labels"].dtype == np.int32
    assert batch["example_index"].shape == (4,) and batch["example_index"].dtype == np.int64
    for k in ("points", "normals", "trajectories"):
      assert batch[k].dtype == np.float32


def test_restoring_the_state_resumes_the_same_batches(data_dir):
  cfg = pipeline.PipelineConfig(batch_size=4, num_points=6, seed=3)
  it = pipeline.make_iterator(data_dir, cfg)
  _take(it, 2)
  state = it.get_state()
  want = _take(it, 4)  # crosses into the second epoch
  resumed = pipeline.make_iterator(data_dir, cfg)
  resumed.set_state(state)
  _assert_batches_equal(_take(resumed, 4), want)
  # The state survives a round trip through JSON (as a checkpoint stores it) and rewinds a used iterator too.
  it.set_state(json.loads(json.dumps(state)))
  _assert_batches_equal(_take(it, 4), want)
  # A fresh iterator is not already at that position: the check above is not vacuous.
  assert not np.array_equal(next(pipeline.make_iterator(data_dir, cfg))["example_index"], want[0]["example_index"])


@pytest.mark.parametrize("process_count", [2, 4])
def test_processes_rows_concatenate_to_the_global_batch(data_dir, process_count):
  cfg = pipeline.PipelineConfig(batch_size=4, num_points=6, seed=5, brightness=0.2, contrast=0.2)
  single = _take(pipeline.make_iterator(data_dir, cfg), 5)
  per_process = [_take(pipeline.make_iterator(data_dir, cfg, process_index=p, process_count=process_count), 5)
                 for p in range(process_count)]
  for step, global_batch in enumerate(single):
    parts = [per_process[p][step] for p in range(process_count)]
    for part in parts:
      assert part["points"].shape[0] == 4 // process_count
    joined = {k: np.concatenate([part[k] for part in parts]) for k in global_batch}
    _assert_batches_equal([joined], [global_batch])


def test_bad_process_arguments(data_dir, tmp_path):
  with pytest.raises(ValueError):
    pipeline.make_dataset(data_dir, pipeline.PipelineConfig(batch_size=4), process_count=3)
  with pytest.raises(ValueError):
    pipeline.make_dataset(data_dir, pipeline.PipelineConfig(batch_size=4), process_index=2, process_count=2)
  with pytest.raises(UserError):
    pipeline.make_dataset(str(tmp_path), pipeline.PipelineConfig(batch_size=4))
  with pytest.raises(UserError):
    pipeline.make_dataset(data_dir, pipeline.PipelineConfig(batch_size=4), split="eval")


def _order(data_dir, **kwargs) -> list[int]:
  cfg = pipeline.PipelineConfig(batch_size=4, num_epochs=2, brightness=0.0, contrast=0.0, **kwargs)
  return [i for b in pipeline.make_iterator(data_dir, cfg) for i in _ids(b)]


def test_seeded_shuffling(data_dir):
  order = _order(data_dir, seed=1)
  assert len(order) == 2 * NUM_EXAMPLES
  first, second = order[:NUM_EXAMPLES], order[NUM_EXAMPLES:]
  # Each epoch is a permutation of all examples, re-shuffled from one epoch to the next.
  assert sorted(first) == sorted(second) == list(range(NUM_EXAMPLES))
  assert first != second and first != list(range(NUM_EXAMPLES))
  assert _order(data_dir, seed=1) == order
  assert _order(data_dir, seed=2) != order
  assert _order(data_dir, seed=1, shuffle=False) == list(range(NUM_EXAMPLES)) * 2


def _affine_fit(stored_frames: np.ndarray, out_frames: np.ndarray) -> tuple[float, float]:
  """(gain, shift) with out ~ (stored - mean) * gain + mean + shift, fitted on the pixels the clip left alone."""
  x, y = stored_frames.astype(np.float64).ravel(), out_frames.astype(np.float64).ravel()
  keep = (y > 0) & (y < 255)
  gain, offset = np.polyfit(x[keep], y[keep], 1)
  mean = x.mean()
  return float(gain), float(offset - mean * (1 - gain))


def test_augmentation_keeps_geometry_and_jitters_within_bounds(data_dir, stored):
  brightness, contrast = 0.2, 0.3
  cfg = pipeline.PipelineConfig(batch_size=4, num_points=6, seed=9, brightness=brightness, contrast=contrast)
  gains, shifts = [], []
  for batch in _take(pipeline.make_iterator(data_dir, cfg), 6):
    for row in range(4):
      # The stored example that holds the row's first point (every stored point is distinct).
      (i,) = [j for j, e in enumerate(stored) if (e["points"] == batch["points"][row, 0]).all(axis=1).any()]
      src = stored[i]
      # Geometry: a subset of the stored rows, the same rows in every array, order kept.
      rows = [int(np.flatnonzero((src["points"] == p).all(axis=1))[0]) for p in batch["points"][row]]
      assert rows == sorted(set(rows)) and len(rows) == 6
      np.testing.assert_array_equal(batch["points"][row], src["points"][rows])
      np.testing.assert_array_equal(batch["normals"][row], src["normals"][rows])
      np.testing.assert_array_equal(batch["trajectories"][row], src["trajectories"][:, rows])
      np.testing.assert_array_equal(batch["part_labels"][row], src["part_labels"][rows])
      # Frames: one gain and one brightness shift per example, inside the configured bounds.
      gain, shift = _affine_fit(src["frames"], batch["frames"][row])
      assert 1 - contrast - 0.01 <= gain <= 1 + contrast + 0.01
      assert abs(shift) <= brightness * 255 + 1.0
      f = src["frames"].astype(np.float64)
      want = np.clip((f - f.mean()) * gain + f.mean() + shift, 0, 255)
      assert np.abs(batch["frames"][row].astype(np.float64) - want).max() <= 1.0
      gains.append(gain)
      shifts.append(shift)
  # The jitter is applied and spread over its range (not a constant, not the identity).
  assert min(gains) < 1 - contrast / 3 and max(gains) > 1 + contrast / 3
  assert min(shifts) < -brightness * 255 / 3 and max(shifts) > brightness * 255 / 3


def test_no_jitter_keeps_frames_exact(data_dir, stored):
  cfg = pipeline.PipelineConfig(batch_size=4, seed=0, brightness=0.0, contrast=0.0)
  for batch in _take(pipeline.make_iterator(data_dir, cfg), 3):
    for row, i in enumerate(_ids(batch)):
      for k in ("frames", "points", "normals", "trajectories", "part_labels"):
        np.testing.assert_array_equal(batch[k][row], stored[i][k], err_msg=k)
    assert not set(pipeline.PREPARATION_KEYS) & set(batch)  # bookkeeping of the preparation, not inputs


def test_cached_features_replace_frames(tmp_path):
  examples = []
  for i in range(4):
    e = _example(i)
    e["video_tokens"] = np.full((T, 5, 7), i, np.float16)
    e["shape_tokens"] = np.full((9, 7), -i, np.float16)
    examples.append(e)
  data_dir = _write(tmp_path / "ds", [examples])
  cached = next(pipeline.make_iterator(data_dir, pipeline.PipelineConfig(batch_size=4, use_cached_features=True)))
  assert "frames" not in cached
  assert cached["video_tokens"].shape == (4, T, 5, 7) and cached["video_tokens"].dtype == np.float32
  np.testing.assert_array_equal(cached["video_tokens"][:, 0, 0, 0], _ids(cached))
  np.testing.assert_array_equal(cached["shape_tokens"][:, 0, 0], -np.array(_ids(cached)))
  plain = next(pipeline.make_iterator(data_dir, pipeline.PipelineConfig(batch_size=4)))
  assert "video_tokens" not in plain and "shape_tokens" not in plain and "frames" in plain


def test_missing_part_labels_become_unknown(tmp_path):
  labelled = [_example(i) for i in range(3)]
  unlabelled = [_example(i, with_labels=False) for i in range(3, 6)]
  data_dir = _write(tmp_path / "mixed", [labelled, unlabelled])
  batch = next(pipeline.make_iterator(data_dir, pipeline.PipelineConfig(batch_size=6, shuffle=False)))
  np.testing.assert_array_equal(batch["part_labels"][:3], np.stack([e["part_labels"] for e in labelled]))
  np.testing.assert_array_equal(batch["part_labels"][3:], -1)
  held_out = pipeline.load_split(data_dir, "train")
  assert [int(e["points"][0, 0]) for e in held_out] == list(range(6))
  np.testing.assert_array_equal(np.stack([e["part_labels"] for e in held_out])[3:], -1)
  # A folder without labels anywhere gets none.
  data_dir = _write(tmp_path / "none", [unlabelled])
  assert "part_labels" not in next(pipeline.make_iterator(data_dir, pipeline.PipelineConfig(batch_size=3)))


def test_evaluation_view_is_the_first_points_with_exact_frames(stored):
  src = dict(stored[3], video_tokens=np.ones((T, 4, 2), np.float16))
  view = pipeline.evaluation_view(src, 4, use_cached_features=False)
  assert "video_tokens" not in view
  np.testing.assert_array_equal(view["frames"], src["frames"])
  for k in ("points", "normals", "part_labels"):
    np.testing.assert_array_equal(view[k], src[k][:4], err_msg=k)
  assert not set(pipeline.PREPARATION_KEYS) & set(view)
  np.testing.assert_array_equal(view["trajectories"], src["trajectories"][:, :4])
  cached = pipeline.evaluation_view(src, None, use_cached_features=True)
  assert "frames" not in cached and cached["video_tokens"].dtype == np.float32
  assert cached["points"].shape == src["points"].shape
  with pytest.raises(ValueError, match="exceeds the 10 points"):
    pipeline.evaluation_view(src, N + 1, use_cached_features=False)


def test_part_features_are_kept_only_for_a_model_that_reads_them(stored):
  src = dict(stored[3], part_features=np.arange(2 * N, dtype=np.float16).reshape(N, 2), source_item=np.int64(7))
  kept = pipeline.evaluation_view(src, 4, use_cached_features=False)
  np.testing.assert_array_equal(kept["part_features"], src["part_features"][:4])
  assert kept["part_features"].dtype == np.float32 and "source_item" not in kept
  dropped = pipeline.evaluation_view(src, 4, use_cached_features=False, use_part_features=False)
  assert set(dropped) == set(kept) - {"part_features"}
  cfg = pipeline.PipelineConfig(num_points=4, use_part_features=False)
  assert set(pipeline.augment(src, cfg, np.random.default_rng(0))) == set(dropped)


def test_several_folders_read_as_one_dataset(tmp_path):
  """"a,b": the examples of a's shards then b's, in order; labels completed across folders; eval splits likewise."""
  labelled = [_example(i) for i in range(4)]
  unlabelled = [_example(i, with_labels=False) for i in range(4, 7)]
  a = _write(tmp_path / "a", [labelled[:2], labelled[2:]])
  b = _write(tmp_path / "b", [unlabelled])
  cfg = pipeline.PipelineConfig(batch_size=7, shuffle=False, brightness=0.0, contrast=0.0)
  batch = next(pipeline.make_iterator(f"{a}, {b}", cfg))
  assert _ids(batch) == list(range(7))
  stored = labelled + unlabelled
  for row, e in enumerate(stored):
    for k in ("frames", "points", "trajectories"):
      np.testing.assert_array_equal(batch[k][row], e[k], err_msg=k)
  np.testing.assert_array_equal(batch["part_labels"][:4], np.stack([e["part_labels"] for e in labelled]))
  np.testing.assert_array_equal(batch["part_labels"][4:], -1)
  # Shuffled, one epoch still holds every example of both folders once.
  shuffled = pipeline.PipelineConfig(batch_size=7, num_epochs=1, seed=3)
  assert sorted(_ids(next(pipeline.make_iterator(f"{b},{a}", shuffled)))) == list(range(7))
  a_eval = _write(tmp_path / "a", [labelled[:1]], split="eval")
  b_eval = _write(tmp_path / "b", [unlabelled[:2]], split="eval")
  assert [int(e["points"][0, 0]) for e in pipeline.load_split(f"{b_eval},{a_eval}", "eval")] == [4, 5, 0]
  with pytest.raises(UserError, match="not a prepared dataset"):
    pipeline.make_iterator(f"{a},{tmp_path / 'missing'}", cfg)
  with pytest.raises(UserError, match="no dataset folder given"):
    pipeline.make_iterator(" , ", cfg)
