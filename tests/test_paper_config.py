"""The paper's configuration and its ablations: the paper's numbers, one intended change per ablation, and clear
errors for missing or wrong encoder weights before anything is computed."""

from __future__ import annotations

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import pytest

from blarm_jax.errors import UserError
from blarm_jax.model.config import ModelConfig
from blarm_jax.train import loop
from blarm_jax.train.config import TrainConfig
from blarm_jax.typed_config import from_config, to_dict

REPO = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = REPO / "experiments" / "configs"
TRIPOSG = REPO / "tests" / "fixtures" / "triposg_tiny"


def _config(name: str, arg: str = ""):
  spec = importlib.util.spec_from_file_location(f"config_{name}", CONFIGS / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg)


def _flat(tree, prefix=""):
  out = {}
  for key, value in tree.items():
    if isinstance(value, dict):
      out.update(_flat(value, f"{prefix}{key}."))
    else:
      out[prefix + key] = value
  return out


def test_paper_config_has_the_papers_settings():
  cfg = from_config(TrainConfig, _config("paper"))
  m, s = cfg.system.model, cfg.system
  # Appendix C and sec. 3.3 of the paper.
  assert (m.num_components, m.width, m.num_motion_blocks, m.head_dim, m.dropout) == (32, 512, 16, 64, 0.05)
  assert m.use_part_features and m.part_feature_dim == 448  # PartField's feature width
  assert m.skinning_temperature == 1.0 and m.attention == "factorized" and m.representation == "lbs"
  assert m.max_frames == 16
  assert (s.video_encoder, s.shape_encoder) == ("dinov3", "triposg")
  assert s.image_size == 512 and s.patch_size == 16 and s.video_grid_hw == (32, 32)  # 1024 tokens per frame
  assert s.dinov3_variant == "vitl16" and "vitl16" in s.dinov3_path
  assert s.num_points == 10_000 and cfg.data.num_points == 10_000
  assert cfg.optim.learning_rate == 2e-3 and cfg.optim.clip_norm > 0 and cfg.optim.weight_decay == 0
  l = cfg.loss
  assert (l.rec_weight, l.ent_weight, l.con_weight) == (3.0, 0.001, 0.3)
  assert (l.theta_pos, l.theta_neg, l.tau) == (0.9, 0.5, 1.0)
  assert cfg.data.use_cached_features
  assert m == ModelConfig.paper(use_part_features=True)
  online = from_config(TrainConfig, _config("paper", "online"))
  assert not online.data.use_cached_features and online.data.train_dir != cfg.data.train_dir
  assert from_config(TrainConfig, _config("paper", "quick")).steps < 100
  with pytest.raises(ValueError, match="unknown paper config variant"):
    _config("paper", "onlin")


ABLATIONS = {
    "paper_no_contrastive": {"loss.con_weight": 0.0},
    "paper_no_entropy": {"loss.ent_weight": 0.0},
    "paper_no_partfield": {"system.model.use_part_features": False},
    "paper_vertex_offsets": {"system.model.representation": "vertex_offsets"},
    "paper_j16": {"system.model.num_components": 16},
    "paper_j64": {"system.model.num_components": 64},
    "paper_j128": {"system.model.num_components": 128},
    "paper_full_attention": {"system.model.attention": "full"},
}
DEMO_ABLATIONS = {
    "demo_no_contrastive": {"loss.con_weight": 0.0},
    "demo_vertex_offsets": {"system.model.representation": "vertex_offsets"},
}


@pytest.mark.parametrize("name,change", list(ABLATIONS.items()) + list(DEMO_ABLATIONS.items()),
                         ids=list(ABLATIONS) + list(DEMO_ABLATIONS))
def test_ablation_differs_from_its_base_in_exactly_the_intended_fields(name, change):
  base = _flat(to_dict(from_config(TrainConfig, _config("demo" if name.startswith("demo") else "paper"))))
  ablation = _flat(to_dict(from_config(TrainConfig, _config(name))))
  assert set(ablation) == set(base)
  differs = {k: ablation[k] for k in base if ablation[k] != base[k]}
  assert differs == change
  assert f"experiments/configs/{name}.py" in (CONFIGS / f"{name}.py").read_text()  # its launch command


def test_every_config_file_is_covered():
  names = {p.stem for p in CONFIGS.glob("*.py")}
  assert names == {"demo", "paper"} | set(ABLATIONS) | set(DEMO_ABLATIONS)


# ----------------------------------------------------------------------------------------------------------------
# Weights: errors before compute.


@pytest.fixture
def no_compute(monkeypatch):
  """Anything past the checks (reading data, building or initializing the system) fails the test."""
  def refuse(*args, **kwargs):
    raise AssertionError("compute started before the weight paths were checked")
  monkeypatch.setattr(loop.pipeline, "make_iterator", refuse)
  monkeypatch.setattr(loop, "build_system", refuse)
  monkeypatch.setattr(loop, "init_state", refuse)


def _paper(arg="", **system):
  cfg = _config("paper", arg)
  cfg.system.update(system)
  return from_config(TrainConfig, cfg)


def _hf_folder(root: pathlib.Path, name: str, config: dict) -> pathlib.Path:
  folder = root / name
  folder.mkdir()
  (folder / "config.json").write_text(json.dumps(config))
  return folder


def _dinov3_config(hidden: int, layers: int) -> dict:
  return {"model_type": "dinov3_vit", "hidden_size": hidden, "num_hidden_layers": layers, "patch_size": 16,
          "num_attention_heads": hidden // 64, "intermediate_size": 4 * hidden}


def test_missing_weight_path_is_a_clear_error(no_compute, tmp_path):
  with pytest.raises(UserError, match=r"system\.dinov3_path is empty.*DINOv3"):
    loop.train(_paper("online", dinov3_path=""), str(tmp_path / "w1"))
  vitl = _hf_folder(tmp_path, "vitl", _dinov3_config(1024, 24))
  with pytest.raises(UserError, match=r"system\.triposg_path is empty.*TripoSG"):
    loop.train(_paper("online", triposg_path="", dinov3_path=str(vitl)), str(tmp_path / "w2"))
  missing = tmp_path / "weights" / "dinov3-vitl16-pretrain-lvd1689m"
  with pytest.raises(UserError, match="not a folder") as err:
    loop.train(_paper(dinov3_path=str(missing)), str(tmp_path / "w3"))
  assert str(missing) in str(err.value)
  assert not (tmp_path / "w3" / "checkpoints").exists()


def test_folder_holding_the_wrong_model_is_a_clear_error(no_compute, tmp_path):
  vitl = _hf_folder(tmp_path, "vitl", _dinov3_config(1024, 24))
  with pytest.raises(UserError, match="holds a TripoSG VAE, not a DINOv3 ViT checkpoint") as err:
    loop.train(_paper(dinov3_path=str(TRIPOSG), triposg_path=str(TRIPOSG)), str(tmp_path / "w1"))
  assert str(TRIPOSG) in str(err.value)
  with pytest.raises(UserError, match="holds a DINOv3 ViT checkpoint, not a TripoSG VAE"):
    loop.train(_paper(dinov3_path=str(vitl), triposg_path=str(vitl)), str(tmp_path / "w2"))
  vitb = _hf_folder(tmp_path, "vitb", _dinov3_config(768, 12))
  with pytest.raises(UserError, match=r"hidden_size 768 and 12 layers.*'vitl16' needs 1024 and 24"):
    loop.train(_paper(dinov3_path=str(vitb), triposg_path=str(TRIPOSG)), str(tmp_path / "w3"))
  other = _hf_folder(tmp_path, "vit", {"model_type": "vit", "hidden_size": 1024})
  with pytest.raises(UserError, match="holds a transformers model of type 'vit'"):
    loop.train(_paper(dinov3_path=str(other), triposg_path=str(TRIPOSG)), str(tmp_path / "w4"))
  with pytest.raises(UserError, match="no model config"):
    loop.train(_paper(dinov3_path=str(tmp_path), triposg_path=str(TRIPOSG)), str(tmp_path / "w5"))


def test_command_line_reports_a_missing_weight_folder_in_one_line(tmp_path):
  missing = tmp_path / "no_such_weights"
  proc = subprocess.run(
      [sys.executable, "-m", "blarm_jax.train", "--config", str(CONFIGS / "paper.py"), "--workdir",
       str(tmp_path / "run"), f"--config.system.dinov3_path={missing}"],
      capture_output=True, text=True, cwd=REPO, timeout=300,
      env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert proc.returncode == 2, proc.stderr
  errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
  assert len(errors) == 1 and str(missing) in errors[0] and "system.dinov3_path" in errors[0], proc.stderr
  assert "Traceback" not in proc.stderr
  assert not (tmp_path / "run" / "checkpoints").exists()
