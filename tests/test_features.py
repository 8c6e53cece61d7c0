"""Feature caching: cached tokens train exactly like encoders run in the step; tokens match the reference DINOv3;
PartField features land on the right faces; re-runs, refusals and the frozen-parameter bookkeeping of the loop."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import sys

import jax
import numpy as np
import pytest

from blarm_jax import features
from blarm_jax.data import pipeline, prepare
from blarm_jax.data.sequence import Sequence
from blarm_jax.errors import UserError
from blarm_jax.backbones import frozen as frozen_encoders
from blarm_jax.train import encoders, loop
from blarm_jax.train.config import TrainConfig
from blarm_jax.typed_config import from_config

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "train"))
import trainutil  # noqa: E402  (the training tests' tiny datasets)

TRIPOSG = HERE / "fixtures" / "triposg_tiny"
NUM_POINTS = 96
IMAGE = 32

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def dinov3_folder(tmp_path_factory):
  """A tiny random DINOv3 written by transformers, and the model itself (the reference)."""
  folder = tmp_path_factory.mktemp("dinov3")
  config = transformers.DINOv3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                        num_attention_heads=2, num_register_tokens=4, patch_size=16)
  torch.manual_seed(0)
  model = transformers.DINOv3ViTModel(config).eval()
  with torch.no_grad():  # no LayerScale or norm at its identity init: a dropped weight would show
    for name, p in model.named_parameters():
      p.copy_((1.0 if name.endswith("norm1.weight") else 0.0) + 0.3 * torch.randn_like(p))
  model.save_pretrained(folder)
  return folder, model


@pytest.fixture(scope="module")
def raw_data(tmp_path_factory):
  examples = [trainutil.two_part_example(i, num_frames=4, num_points=NUM_POINTS, image=IMAGE) for i in range(6)]
  return trainutil.write_dataset(str(tmp_path_factory.mktemp("raw")), {"train": examples[:4], "eval": examples[4:]})


def _cache(raw_data, dinov3_folder, out, token_dtype):
  # batch 3 over the 4 test devices: padded batches, and a shard (4 examples) that does not split evenly
  cfg = features.FeatureConfig(dinov3=str(dinov3_folder[0]), triposg=str(TRIPOSG), image_size=IMAGE, batch_size=3,
                               token_dtype=token_dtype)
  return str(out), features.cache_features(raw_data, str(out), cfg, progress=False)


@pytest.fixture(scope="module")
def cached_data(raw_data, dinov3_folder, tmp_path_factory):
  """The default cache: float16 tokens."""
  return _cache(raw_data, dinov3_folder, tmp_path_factory.mktemp("cached") / "features", "float16")


def _records(folder: str, split: str) -> list[dict[str, np.ndarray]]:
  return pipeline.load_split(folder, split)


def _train_config(train_dir: str, dinov3: str, cached: bool) -> TrainConfig:
  cfg = trainutil.tiny_config(train_dir, steps=3, batch_size=4)
  s = cfg.system
  s.video_encoder, s.dinov3_path, s.image_size, s.patch_size = "dinov3", dinov3, IMAGE, 16
  s.shape_encoder, s.triposg_path = "triposg", str(TRIPOSG)
  cfg.data.num_points = NUM_POINTS  # every stored point: the shape encoder sees what the cache encoded
  cfg.data.brightness = cfg.data.contrast = 0.0
  cfg.data.use_cached_features = cached
  cfg.optim.weight_decay = 0.1  # decays every parameter the optimizer touches: frozen ones must not be
  # The untrained rigid head outputs identities whatever the tokens, so the step-1 loss hardly sees them; the
  # step-2 loss does. A large epsilon keeps Adam's first update continuous in gradients near zero (which float16
  # tokens perturb), instead of a full +-lr step of either sign.
  cfg.optim.eps = 1e-3
  # Fewer programs to compile: no periodic evaluation, no contrastive mining (it does not see the encoders).
  cfg.data.eval_examples = 0
  cfg.loss.con_weight = 0.0
  cfg.system.model.skin_query_chunk = NUM_POINTS
  return from_config(TrainConfig, cfg)


def _losses(workdir: pathlib.Path) -> list[float]:
  """The logged training losses of steps 1 and 2 (metrics are read one step late: step 3's is not logged)."""
  rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  return [r["loss"] for r in sorted(rows, key=lambda r: r["step"]) if r["split"] == "train"]


def test_training_on_cached_features_gives_the_loss_of_encoding_in_the_step(raw_data, dinov3_folder, tmp_path):
  # float32 storage, so that the comparison is of the two paths and not of float16 rounding (which moves the
  # step-2 loss by ~5e-6 here; tokens off by 1% move it by ~1.4e-4).
  cached_dir, _ = _cache(raw_data, dinov3_folder, tmp_path / "features32", "float32")
  online = loop.train(_train_config(raw_data, str(dinov3_folder[0]), cached=False), str(tmp_path / "online"))
  cached = loop.train(_train_config(cached_dir, str(dinov3_folder[0]), cached=True), str(tmp_path / "cached"))
  loss_online, loss_cached = _losses(tmp_path / "online"), _losses(tmp_path / "cached")
  print(f"losses of steps 1, 2: encoders in the step {loss_online}, cached tokens {loss_cached}")
  assert len(loss_online) == len(loss_cached) == 2
  np.testing.assert_allclose(loss_cached, loss_online, rtol=0, atol=1e-5)

  # The cached run built no encoders; the online run holds the loaded ones, untouched by Adam's weight decay,
  # and the optimizer keeps moments for the trainable parameters only.
  assert set(cached.params) == {"network"}
  assert set(online.params) == {"network", "video_encoder", "shape_encoder"}
  _, video_params = frozen_encoders.open_dinov3(dinov3_folder[0], image_size=IMAGE)
  _, shape_params = frozen_encoders.open_triposg(TRIPOSG)
  for got, want in ((online.params["video_encoder"], video_params), (online.params["shape_encoder"], shape_params)):
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), got, want)
  size = lambda tree: sum(np.size(x) for x in jax.tree.leaves(tree))
  frozen, trainable = size(video_params) + size(shape_params), size(online.params["network"])
  assert frozen > 10_000
  assert 2 * trainable <= size(online.opt_state) < 2 * trainable + 100


def test_cached_tokens_match_the_reference_models(raw_data, cached_data, dinov3_folder):
  cached_dir, manifest = cached_data
  _, model = dinov3_folder
  for split in ("train", "eval"):
    source, cached = _records(raw_data, split), _records(cached_dir, split)
    assert len(cached) == len(source) == manifest["splits"][split]
    for src, rec in zip(source, cached):
      assert "frames" not in rec
      assert rec["video_tokens"].dtype == np.float16 and rec["shape_tokens"].dtype == np.float16
      for key in ("points", "normals", "trajectories", "part_labels"):
        np.testing.assert_array_equal(rec[key], src[key])
      # transformers' DINOv3 on the frames, preprocessed by hand (no resize at this size): patch tokens only.
      pixels = (src["frames"].astype(np.float32) / 255.0 - np.float32([0.485, 0.456, 0.406])) / np.float32(
          [0.229, 0.224, 0.225])
      with torch.no_grad():
        want = model(pixel_values=torch.from_numpy(pixels.transpose(0, 3, 1, 2).copy())).last_hidden_state.numpy()
      want = want[:, 1 + 4:]
      assert rec["video_tokens"].shape == want.shape == (4, (IMAGE // 16) ** 2, 32)
      np.testing.assert_allclose(rec["video_tokens"].astype(np.float32), want, rtol=2e-3, atol=2e-3)
      # (The shape tokens are checked by the training test: they give the loss of encoding in the step.)
      assert rec["shape_tokens"].shape == (2048, 64)
  record = manifest["features"]
  assert record["video"]["path"] == os.path.abspath(dinov3_folder[0])
  assert record["shape"]["path"] == os.path.abspath(TRIPOSG)
  assert record["video"]["grid_hw"] == [IMAGE // 16, IMAGE // 16] and record["shape"]["num_tokens"] == 2048
  with open(dinov3_folder[0] / "config.json", "rb") as f:
    import hashlib
    assert record["video"]["config_sha256"] == hashlib.sha256(f.read()).hexdigest()


def test_rerun_skips_finished_shards_and_refuses_other_settings(raw_data, cached_data, dinov3_folder):
  cached_dir, _ = cached_data
  shards = sorted(p for p in os.listdir(cached_dir) if p.endswith(".array_record"))
  assert shards == sorted(p for p in os.listdir(raw_data) if p.endswith(".array_record"))
  stamps = [os.stat(os.path.join(cached_dir, p)).st_mtime_ns for p in shards]
  cfg = features.FeatureConfig(dinov3=str(dinov3_folder[0]), triposg=str(TRIPOSG), image_size=IMAGE, batch_size=3)
  features.cache_features(raw_data, cached_dir, cfg, progress=False)
  assert [os.stat(os.path.join(cached_dir, p)).st_mtime_ns for p in shards] == stamps
  assert not [p for p in os.listdir(cached_dir) if ".tmp" in p]
  with pytest.raises(UserError, match="other encoders or settings"):
    features.cache_features(raw_data, cached_dir, features.FeatureConfig(
        dinov3=str(dinov3_folder[0]), triposg=str(TRIPOSG), image_size=2 * IMAGE), progress=False)
  with pytest.raises(UserError, match="holds a TripoSG VAE, not a DINOv3"):
    features.cache_features(raw_data, cached_dir, features.FeatureConfig(dinov3=str(TRIPOSG)), progress=False)
  with pytest.raises(UserError, match="another folder"):
    features.cache_features(raw_data, raw_data, features.FeatureConfig(triposg=str(TRIPOSG)), progress=False)


def test_training_refuses_examples_that_do_not_fit_the_config(raw_data, cached_data, dinov3_folder, tmp_path):
  cached_dir, _ = cached_data
  batch = {k: np.stack([e[k] for e in _records(cached_dir, "train")]) for k in ("video_tokens", "shape_tokens",
                                                                               "points", "normals")}
  cfg = _train_config(cached_dir, str(dinov3_folder[0]), cached=True)
  video, shape, params = encoders.for_training(cfg, batch)
  assert video is None and shape is None and params == {}
  # A DINOv3 folder whose config differs from the one that made the tokens.
  other = tmp_path / "other_dinov3"
  shutil.copytree(dinov3_folder[0], other)
  raw = json.loads((other / "config.json").read_text())
  raw["layer_norm_eps"] = 1e-3
  (other / "config.json").write_text(json.dumps(raw))
  bad = _train_config(cached_dir, str(other), cached=True)
  with pytest.raises(UserError, match="were made by the DINOv3"):
    encoders.for_training(bad, batch)
  # Tokens on another grid than the config's.
  import dataclasses
  wrong_grid = dataclasses.replace(cfg, system=dataclasses.replace(cfg.system, image_size=64))
  with pytest.raises(UserError, match="needs 4x4 = 16"):
    encoders.for_training(wrong_grid, batch)
  # A trainable encoder would be bypassed by cached tokens; a precomputed one needs them.
  small = dataclasses.replace(cfg, system=dataclasses.replace(cfg.system, video_encoder="small"))
  with pytest.raises(UserError, match="bypass the trainable 'small' video encoder"):
    encoders.for_training(small, batch)
  precomputed = dataclasses.replace(cfg, system=dataclasses.replace(cfg.system, shape_encoder="precomputed"))
  no_shape_tokens = {k: v for k, v in batch.items() if k != "shape_tokens"}
  with pytest.raises(UserError, match="'precomputed' but the examples hold no shape_tokens"):
    encoders.for_training(precomputed, no_shape_tokens)
  parts = dataclasses.replace(cfg, system=dataclasses.replace(
      cfg.system, model=dataclasses.replace(cfg.system.model, use_part_features=True)))
  with pytest.raises(UserError, match="no part_features"):
    encoders.for_training(parts, batch)


# ----------------------------------------------------------------------------------------------------------------
# PartField features from a real preparation of a mesh file.


def _box_sequence() -> Sequence:
  corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32) * [2.0, 1.0, 0.5]
  faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                    [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
  moving = corners[:, 0] > 1
  frames = [corners + np.where(moving[:, None], [0.0, 0.1 * t, 0.0], 0.0).astype(np.float32) for t in range(3)]
  return Sequence(vertices=np.stack(frames).astype(np.float32), faces=faces, fps=24.0, name="boxy")


def _point_triangle_barycentric(p_Nx3: np.ndarray, tri_Fx3x3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Brute force: for each point, the triangle it lies on (smallest distance) and its barycentric coordinates."""
  a, b, c = (tri_Fx3x3[None, :, k].astype(np.float64) for k in range(3))
  p = p_Nx3[:, None].astype(np.float64)
  v0, v1, v2 = b - a, c - a, p - a
  d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
  d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
  den = d00 * d11 - d01 * d01
  w1, w2 = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
  bary = np.stack([1 - w1 - w2, w1, w2], -1)
  foot = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
  outside = np.clip(-bary, 0, None).sum(-1)  # how far outside the triangle the barycentrics say the foot is
  score = np.linalg.norm(p - foot, axis=-1) + outside
  face = np.argmin(score, axis=1)
  return face, bary[np.arange(len(face)), face]


@pytest.fixture(scope="module")
def box_data(tmp_path_factory):
  root = tmp_path_factory.mktemp("box")
  seq = _box_sequence()
  seq.save_npz(root / "boxy.npz")
  cfg = prepare.PrepareConfig(num_frames=2, stride=1, resolution=16, num_points=40, max_windows_per_sequence=2)
  prepare.prepare(str(root / "data"), prepare.discover([str(root / "boxy.npz")], 0, 0), cfg, progress=False)
  return root, seq


@pytest.mark.parametrize("per", ["face", "vertex"])
def test_partfield_features_are_read_at_the_sampled_points(box_data, per):
  root, seq = box_data
  rng = np.random.default_rng(3)
  rows = len(seq.faces) if per == "face" else seq.num_vertices
  table = rng.normal(size=(rows, 8)).astype(np.float32)
  parts = root / f"partfield_{per}"
  parts.mkdir()
  np.save(parts / "part_feat_boxy_0.npy", table)
  out = root / f"features_{per}"
  features.cache_features(str(root / "data"), str(out), features.FeatureConfig(partfield=str(parts)),
                          progress=False)
  records = _records(str(out), "train")
  assert len(records) == 2  # two windows of the 3-frame box
  for start, rec in enumerate(records):
    assert "frames" in rec and rec["part_features"].dtype == np.float16
    verts = seq.window(start, 2).normalized().vertices[0]
    face, bary = _point_triangle_barycentric(rec["points"], verts[seq.faces])
    if per == "face":
      want = table[face]
    else:
      want = np.einsum("nk,nkc->nc", bary, table[seq.faces[face]])
    np.testing.assert_allclose(rec["part_features"].astype(np.float32), want, rtol=2e-3, atol=2e-3)


def test_partfield_needs_a_file_for_every_mesh(box_data):
  root, _ = box_data
  empty = root / "no_partfield"
  empty.mkdir(exist_ok=True)
  with pytest.raises(UserError, match="part_feat_boxy_0.npy"):
    features.cache_features(str(root / "data"), str(root / "features_none"),
                            features.FeatureConfig(partfield=str(empty)), progress=False)
  np.save(empty / "boxy.npy", np.zeros((5, 8), np.float32))  # neither 12 faces nor 8 vertices
  with pytest.raises(UserError, match="expected F = 12"):
    features.cache_features(str(root / "data"), str(root / "features_none"),
                            features.FeatureConfig(partfield=str(empty)), progress=False)
