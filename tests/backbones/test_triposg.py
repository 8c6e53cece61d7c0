"""TripoSG encoder against outputs of the reference implementation (tests/fixtures/triposg_tiny, see its README)."""

from __future__ import annotations

import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from blarm_jax.backbones import triposg
from blarm_jax.backbones.shape import ShapeEncoder
from blarm_jax.errors import UserError

FIXTURE = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "triposg_tiny"
CASES = ("a", "b")


@pytest.fixture(scope="module")
def reference():
  return dict(np.load(FIXTURE / "reference.npz"))


@pytest.fixture(scope="module")
def loaded():
  return triposg.load_triposg_encoder(FIXTURE)


def _case(reference, tag):
  _, _, num_tokens, seed = (int(v) for v in reference[f"{tag}_meta"])
  return reference[f"{tag}_points"], reference[f"{tag}_normals"], num_tokens, seed


@pytest.mark.parametrize("tag", CASES)
def test_query_points_match_reference(reference, tag):
  points, _, num_tokens, seed = _case(reference, tag)
  indices = np.asarray(triposg.triposg_query_indices(jnp.asarray(points), num_tokens, seed))
  picked = np.take_along_axis(points, indices[..., None], axis=1)
  np.testing.assert_array_equal(picked, reference[f"{tag}_query_points"])


@pytest.mark.parametrize("tag", CASES)
def test_encoder_matches_reference(reference, loaded, tag):
  module, variables = loaded
  points, normals, num_tokens, seed = _case(reference, tag)
  indices = triposg.triposg_query_indices(jnp.asarray(points), num_tokens, seed)
  out = jax.jit(module.apply)(variables, jnp.asarray(points), jnp.asarray(normals), indices)
  np.testing.assert_allclose(np.asarray(out.mean_BxMxL), reference[f"{tag}_mean"], atol=1e-4, rtol=0)
  np.testing.assert_allclose(np.asarray(out.logvar_BxMxL), reference[f"{tag}_logvar"], atol=1e-4, rtol=0)
  np.testing.assert_allclose(np.asarray(out.tokens_BxMxW), reference[f"{tag}_tokens"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("features,key,width", [("latent_mean", "mean", 64), ("tokens", "tokens", 64)])
def test_shape_encoder_from_unit_box(reference, features, key, width):
  encoder, variables = triposg.load_triposg_shape_encoder(FIXTURE, features=features, num_tokens=32, seed=7)
  assert isinstance(encoder, ShapeEncoder) and encoder.embed_dim == width
  points, normals, _, _ = _case(reference, "a")
  # The fixture's points are in TripoSG's [-1, 1] frame; halved they are in BLARM's unit box, which the
  # encoder scales back by its input_scale of 2.
  tokens = jax.jit(encoder.apply)(variables, jnp.asarray(points / 2), jnp.asarray(normals))
  np.testing.assert_allclose(np.asarray(tokens), reference[f"a_{key}"], atol=1e-4, rtol=0)


def test_frequency_embedding_closed_form():
  x = np.array([[[0.3, -0.7, 1.1]]], np.float32)
  got = np.asarray(triposg.frequency_embedding(jnp.asarray(x), 8))
  angles = np.array([x[0, 0, c] * 2.0 ** i for c in range(3) for i in range(8)])
  want = np.concatenate([x[0, 0], np.sin(angles), np.cos(angles)])
  assert got.shape == (1, 1, 51)
  np.testing.assert_allclose(got[0, 0], want, atol=1e-6)
  with_pi = np.asarray(triposg.frequency_embedding(jnp.asarray(x), 2, include_pi=True))[0, 0]
  np.testing.assert_allclose(with_pi[3:5], np.sin(np.pi * x[0, 0, 0] * np.array([1, 2])), atol=1e-6)


def test_bfloat16_compute_is_close(reference, loaded):
  module, variables = loaded
  points, normals, num_tokens, seed = _case(reference, "a")
  indices = triposg.triposg_query_indices(jnp.asarray(points), num_tokens, seed)
  module16 = triposg.TripoSGEncoder(module.config, dtype=jnp.bfloat16)
  mean16 = np.asarray(jax.jit(module16.apply)(variables, jnp.asarray(points), jnp.asarray(normals), indices).mean_BxMxL)
  want = reference["a_mean"]
  assert np.abs(mean16 - want).max() < 0.1 * np.abs(want).max()


def test_config_fields_and_official_layout(loaded):
  module, variables = loaded
  config = module.config
  assert (config.width_encoder, config.num_attention_heads, config.num_layers_encoder) == (64, 4, 2)
  assert config.embed_dim == 51 and not config.embed_include_pi
  params = variables["params"]
  assert set(params) == {"proj_in", "blocks_0", "blocks_1", "blocks_2", "norm_out", "quant"}
  assert set(params["blocks_0"]) == {"norm2", "attn2", "norm3", "ff"}
  assert set(params["blocks_1"]) == {"norm1", "attn1", "norm3", "ff"}
  assert "bias" not in params["blocks_1"]["attn1"]["to_q"]
  # The vae folder itself loads too.
  module2, _ = triposg.load_triposg_encoder(FIXTURE / "vae")
  assert module2.config == config


def _copy_fixture(tmp_path: pathlib.Path) -> pathlib.Path:
  shutil.copytree(FIXTURE / "vae", tmp_path / "vae")
  return tmp_path / "vae"


def test_missing_key_is_refused(tmp_path):
  vae = _copy_fixture(tmp_path)
  weights = vae / "diffusion_pytorch_model.safetensors"
  state = load_file(weights)
  del state["encoder.blocks.0.attn2.norm_cross.weight"]
  save_file(state, weights)
  with pytest.raises(UserError) as err:
    triposg.load_triposg_encoder(tmp_path)
  assert "diffusion_pytorch_model.safetensors" in str(err.value)
  assert "encoder.blocks.0.attn2.norm_cross.weight" in str(err.value)


def test_mismatched_config_is_refused(tmp_path):
  vae = _copy_fixture(tmp_path)
  raw = json.loads((vae / "config.json").read_text())
  raw["num_layers_encoder"] = 1
  (vae / "config.json").write_text(json.dumps(raw))
  with pytest.raises(UserError, match="unexpected weight 'encoder.blocks.2"):
    triposg.load_triposg_encoder(tmp_path)
  raw["num_layers_encoder"], raw["latent_channels"] = 2, 32
  (vae / "config.json").write_text(json.dumps(raw))
  with pytest.raises(UserError, match=r"'quant\.(weight|bias)' has shape"):
    triposg.load_triposg_encoder(tmp_path)


def test_other_model_is_refused(tmp_path):
  vae = _copy_fixture(tmp_path)
  raw = json.loads((vae / "config.json").read_text())
  raw["_class_name"] = "AutoencoderKL"
  (vae / "config.json").write_text(json.dumps(raw))
  with pytest.raises(UserError, match="TripoSGVAEModel"):
    triposg.load_triposg_encoder(tmp_path)
  with pytest.raises(UserError, match="not a folder"):
    triposg.load_triposg_encoder(tmp_path / "nowhere")
