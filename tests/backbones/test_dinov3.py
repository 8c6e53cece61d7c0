"""DINOv3 in Flax against transformers' DINOv3ViTModel (torch, CPU) on small random checkpoints."""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blarm_jax.backbones import dinov3
from blarm_jax.backbones.video import VideoEncoder, VideoFeatures
from blarm_jax.errors import UserError

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")


def _random_checkpoint(folder: pathlib.Path, gated: bool) -> "transformers.DINOv3ViTModel":
  config = transformers.DINOv3ViTConfig(
      hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4, num_register_tokens=4,
      patch_size=16, use_gated_mlp=gated, hidden_act="silu" if gated else "gelu", layer_norm_eps=1e-6)
  torch.manual_seed(1 if gated else 0)
  model = transformers.DINOv3ViTModel(config).eval()
  # Redraw every parameter so no LayerScale, LayerNorm or bias sits at its identity initialisation, where a
  # swapped or dropped weight would go unnoticed.
  with torch.no_grad():
    for name, p in model.named_parameters():
      scale = 1.0 / np.sqrt(p[0].numel()) if p.ndim >= 2 and "token" not in name else 0.3
      offset = 1.0 if name.endswith(("norm1.weight", "norm2.weight")) or name == "norm.weight" else 0.0
      p.copy_(offset + scale * torch.randn_like(p))
  model.save_pretrained(folder)
  return model


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
  return {gated: (folder, _random_checkpoint(folder, gated))
          for gated in (False, True) for folder in [tmp_path_factory.mktemp("gated" if gated else "plain")]}


@pytest.fixture(params=[False, True], ids=["plain_mlp", "gated_mlp"])
def checkpoint(request, checkpoints):
  """Each MLP variant in turn."""
  return checkpoints[request.param]


@pytest.fixture
def plain(checkpoints):
  """The plain-MLP checkpoint, for tests that do not depend on the MLP."""
  return checkpoints[False]


def _reference(model, pixels_BxHxWx3: np.ndarray) -> np.ndarray:
  with torch.no_grad():
    out = model(pixel_values=torch.from_numpy(pixels_BxHxWx3.transpose(0, 3, 1, 2).copy()))
  return out.last_hidden_state.numpy()


@pytest.mark.parametrize("height,width", [(32, 32), (48, 80)], ids=["square", "non_square"])
def test_last_hidden_state_matches_transformers(checkpoint, height, width):
  folder, model = checkpoint
  module, variables = dinov3.load_dinov3(folder)
  pixels = np.random.default_rng(height + width).normal(size=(2, height, width, 3)).astype(np.float32)
  want = _reference(model, pixels)
  got = np.asarray(jax.jit(module.apply)(variables, jnp.asarray(pixels)))
  assert got.shape == want.shape == (2, 1 + 4 + (height // 16) * (width // 16), 64)
  np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


def test_config_from_hf_json(checkpoint):
  folder, model = checkpoint
  config = dinov3.DINOv3Config.from_hf_json(folder / "config.json")
  assert config.use_gated_mlp == model.config.use_gated_mlp
  assert (config.hidden_size, config.num_hidden_layers, config.num_register_tokens) == (64, 2, 4)
  assert config.layer_norm_eps == 1e-6 and config.rope_theta == 100.0 and not config.key_bias


def test_video_encoder_returns_patch_tokens(checkpoint):
  folder, model = checkpoint
  encoder, variables = dinov3.load_dinov3_video_encoder(folder, image_size=(32, 48), frames_per_batch=2)
  assert isinstance(encoder, VideoEncoder)
  assert (encoder.embed_dim, encoder.patch_size) == (64, 16)
  frames = np.random.default_rng(0).integers(0, 256, size=(1, 3, 32, 48, 3), dtype=np.uint8)
  features = jax.jit(encoder.apply)(variables, jnp.asarray(frames))
  assert isinstance(features, VideoFeatures) and features.grid_hw == (2, 3)
  # The checkpoints' preprocessing, written out: scale to [0, 1], then ImageNet mean and std.
  pixels = (frames[0] / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
  want = _reference(model, pixels.astype(np.float32))[:, 5:]
  assert features.tokens.shape == (1, 3, 6, 64)
  np.testing.assert_allclose(np.asarray(features.tokens[0]), want, atol=1e-4, rtol=0)


def test_video_encoder_resizes_to_multiple_of_patch(plain):
  folder, _ = plain
  encoder, variables = dinov3.load_dinov3_video_encoder(folder, image_size=None, frames_per_batch=None)
  frames = np.full((2, 1, 40, 70, 3), 200, np.uint8)
  features = jax.jit(encoder.apply)(variables, jnp.asarray(frames))
  assert features.grid_hw == (3, 4) and features.tokens.shape == (2, 1, 12, 64)


def test_preprocess_constant_frame_closed_form():
  frames = np.zeros((1, 30, 50, 3), np.uint8) + np.array([10, 128, 250], np.uint8)
  got = np.asarray(dinov3.preprocess_frames(jnp.asarray(frames), (32, 48)))
  want = (np.array([10, 128, 250]) / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
  assert got.shape == (1, 32, 48, 3)
  np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), atol=1e-5)


def test_target_size_rounds_to_patches():
  assert dinov3.target_size(480, 640, 16, 512) == (512, 512)
  assert dinov3.target_size(480, 650, 16, None) == (480, 656)
  assert dinov3.target_size(5, 5, 16, None) == (16, 16)
  assert dinov3.target_size(100, 100, 16, (200, 300)) == (208, 304)


def test_rope_tables_closed_form():
  # Head dim 8: two inverse frequencies 1 and 1/10 for theta 100; grid 1 x 2 has centres (y, x) = (0, -1/2), (0, 1/2).
  cos, sin = dinov3.rope_cos_sin(1, 2, 8, 100.0)
  angles = 2 * np.pi * np.array([[0, 0, -0.5, -0.05], [0, 0, 0.5, 0.05]])
  angles = np.concatenate([angles, angles], axis=1)
  np.testing.assert_allclose(np.asarray(cos), np.cos(angles), atol=1e-6)
  np.testing.assert_allclose(np.asarray(sin), np.sin(angles), atol=1e-6)


def test_bfloat16_compute_is_close(plain):
  folder, _ = plain
  module32, variables = dinov3.load_dinov3(folder)
  module16 = dinov3.DINOv3ViT(module32.config, dtype=jnp.bfloat16)
  pixels = jnp.asarray(np.random.default_rng(5).normal(size=(1, 32, 48, 3)).astype(np.float32))
  out32 = np.asarray(jax.jit(module32.apply)(variables, pixels))
  out16 = jax.jit(module16.apply)(variables, pixels)
  assert out16.dtype == jnp.bfloat16
  assert jax.tree.leaves(variables)[0].dtype == jnp.float32
  err = np.abs(np.asarray(out16, np.float32) - out32).max()
  assert err < 0.1 * np.abs(out32).max()


def test_wrong_model_type_is_refused(plain, tmp_path):
  folder, _ = plain
  raw = json.loads((folder / "config.json").read_text())
  raw["model_type"] = "dinov2"
  (tmp_path / "config.json").write_text(json.dumps(raw))
  (tmp_path / "model.safetensors").write_bytes((folder / "model.safetensors").read_bytes())
  with pytest.raises(UserError) as err:
    dinov3.load_dinov3(tmp_path)
  assert "config.json" in str(err.value) and "dinov3_vit" in str(err.value) and "'dinov2'" in str(err.value)


def test_missing_key_is_refused(plain, tmp_path):
  from safetensors.numpy import load_file, save_file
  folder, _ = plain
  state = load_file(folder / "model.safetensors")
  del state["layer.1.layer_scale2.lambda1"]
  save_file(state, tmp_path / "model.safetensors")
  (tmp_path / "config.json").write_text((folder / "config.json").read_text())
  with pytest.raises(UserError) as err:
    dinov3.load_dinov3(tmp_path)
  assert "model.safetensors" in str(err.value) and "layer.1.layer_scale2.lambda1" in str(err.value)


def test_mismatched_config_is_refused(plain, tmp_path):
  folder, _ = plain
  raw = json.loads((folder / "config.json").read_text())
  raw["intermediate_size"] = 128
  (tmp_path / "config.json").write_text(json.dumps(raw))
  (tmp_path / "model.safetensors").write_bytes((folder / "model.safetensors").read_bytes())
  with pytest.raises(UserError) as err:
    dinov3.load_dinov3(tmp_path)
  assert "model.safetensors" in str(err.value) and "mlp" in str(err.value)


def test_missing_folder_is_refused(tmp_path):
  with pytest.raises(UserError, match="config.json"):
    dinov3.load_dinov3(tmp_path)


def test_sharded_checkpoint_loads(plain, tmp_path):
  from safetensors.numpy import load_file, save_file
  folder, model = plain
  state = load_file(folder / "model.safetensors")
  keys = sorted(state)
  shards = {"model-00001-of-00002.safetensors": keys[::2], "model-00002-of-00002.safetensors": keys[1::2]}
  for name, shard_keys in shards.items():
    save_file({k: state[k] for k in shard_keys}, tmp_path / name)
  weight_map = {k: name for name, shard_keys in shards.items() for k in shard_keys}
  (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
  (tmp_path / "config.json").write_text((folder / "config.json").read_text())
  module, variables = dinov3.load_dinov3(tmp_path)
  pixels = np.random.default_rng(9).normal(size=(1, 16, 32, 3)).astype(np.float32)
  got = np.asarray(jax.jit(module.apply)(variables, jnp.asarray(pixels)))
  np.testing.assert_allclose(got, _reference(model, pixels), atol=1e-4, rtol=0)
