"""Training: it learns, it is data parallel without changing the result, it resumes exactly, it checks configs."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import chex
import jax
import numpy as np
import pytest

import trainutil
from blarm_jax.data import pipeline
from blarm_jax.system import build_system
from blarm_jax.train import loop, parallel, step
from blarm_jax.train.config import TrainConfig
from blarm_jax.train.state import make_optimizer
from blarm_jax.typed_config import ConfigError, from_config

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
  examples = [trainutil.two_part_example(i) for i in range(8)]
  return trainutil.write_dataset(str(tmp_path_factory.mktemp("toy")), {"train": examples, "eval": examples[:2]})


def _fixed_batch(data_dir, batch_size):
  it = pipeline.make_iterator(data_dir, pipeline.PipelineConfig(batch_size=batch_size, num_points=64, seed=0))
  batch = next(it)
  batch.pop("example_index")
  return batch


def _setup(cfg_dict, devices):
  cfg = from_config(TrainConfig, cfg_dict)
  mesh = parallel.data_mesh(devices)
  system = build_system(cfg.system)
  optimizer = make_optimizer(cfg.optim, cfg.steps)
  return cfg, mesh, system, optimizer


def _train_fixed(cfg_dict, batch, devices, steps):
  cfg, mesh, system, optimizer = _setup(cfg_dict, devices)
  example = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch.items()}
  state = loop.init_state(system, optimizer, cfg, example, mesh)
  step_fn = loop.compile_train_step(system, optimizer, cfg, mesh)
  history = []
  for _ in range(steps):
    state, metrics = step_fn(state, parallel.global_batch(batch, mesh))
    history.append({k: float(v) for k, v in metrics.items()})
  return jax.device_get(state.params), history


def test_overfits_a_fixed_batch_better_than_the_static_mesh(toy_data):
  batch = _fixed_batch(toy_data, 4)
  cfg = trainutil.tiny_config(toy_data, steps=300, dropout=0.0)
  _, history = _train_fixed(cfg, batch, jax.devices()[:1], 300)
  first = np.mean([h["rec"] for h in history[:5]])
  last = np.mean([h["rec"] for h in history[-5:]])
  assert last < 0.5 * first, (first, last)
  # The learned animation tracks the trajectories better than holding the first frame.
  assert history[-1]["l2"] < 0.5 * history[-1]["l2_static"], history[-1]


def test_the_step_is_traced_once_over_steps(toy_data, monkeypatch):
  """Batches of one shape and the donated state of the previous step reuse one compiled step."""
  monkeypatch.setattr(loop, "train_step", chex.assert_max_traces(step.train_step, n=1))
  batch = _fixed_batch(toy_data, 4)
  _, history = _train_fixed(trainutil.tiny_config(toy_data, steps=3, dropout=0.0), batch, jax.devices()[:1], 3)
  assert len(history) == 3 and all(np.isfinite(h["rec"]) for h in history)


def test_one_device_and_four_devices_give_the_same_parameters(toy_data):
  assert len(jax.devices()) >= 4
  batch = _fixed_batch(toy_data, 4)
  cfg = trainutil.tiny_config(toy_data, steps=4)
  # Adam's first steps move every parameter by about +-lr whatever its gradient's size; a parameter whose gradient
  # is only rounding noise (different for another reduction order) would then differ by ~lr. A larger epsilon
  # keeps such parameters still without changing the updates of the others.
  cfg.optim.eps = 1e-6
  params_1, _ = _train_fixed(cfg, batch, jax.devices()[:1], 4)
  params_4, _ = _train_fixed(cfg, batch, jax.devices()[:4], 4)
  for a, b in zip(jax.tree.leaves(params_1), jax.tree.leaves(params_4)):
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)
  # Training moved the parameters (so the equality above is not that of two untouched inits).
  cfg0, mesh, system, optimizer = _setup(cfg, jax.devices()[:1])
  init = loop.init_state(system, optimizer, cfg0, {k: jax.ShapeDtypeStruct(v.shape, v.dtype)
                                                 for k, v in batch.items()}, mesh)
  moved = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(jax.device_get(init.params)),
                                                         jax.tree.leaves(params_1)))
  assert moved > 1e-4


def _env(num_devices=None):
  """The environment of a training subprocess: its number of CPU devices, and the lowest backend optimization
  level (these tests compare runs made with the same flags, and their few steps cost less than compiling)."""
  env = dict(os.environ)
  env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
  flags = ["--xla_backend_optimization_level=0"]
  if num_devices:
    flags.append(f"--xla_force_host_platform_device_count={num_devices}")
  env["XLA_FLAGS"] = " ".join(flags)
  return env


def _run(args, env, **kwargs):
  return subprocess.Popen([sys.executable, os.path.join(HERE, "run_train.py"), *map(str, args)], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs)


def _params(workdir):
  with np.load(os.path.join(workdir, "params.npz")) as z:
    return {k: z[k] for k in z.files}


def _free_port():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_two_processes_train_like_one(toy_data, tmp_path):
  steps = 3
  single = _run([toy_data, tmp_path / "one", steps, 100], _env(4))
  out, _ = single.communicate(timeout=1200)
  assert single.returncode == 0, out
  coordinator = f"127.0.0.1:{_free_port()}"
  procs = [_run([toy_data, tmp_path / "two", steps, 100, coordinator, 2, i], _env()) for i in range(2)]
  for p in procs:
    out, _ = p.communicate(timeout=1200)
    assert p.returncode == 0, out
  one, two = _params(tmp_path / "one"), _params(tmp_path / "two")
  assert one.keys() == two.keys()
  for k in one:
    np.testing.assert_allclose(one[k], two[k], atol=1e-5, rtol=0, err_msg=k)
  # Each process read its own half of every global batch.
  rows = [[json.loads(l)["examples"] for l in open(tmp_path / "two" / f"batches.{i}.jsonl")] for i in range(2)]
  single_rows = [json.loads(l)["examples"] for l in open(tmp_path / "one" / "batches.0.jsonl")]
  assert [a + b for a, b in zip(*rows)] == single_rows


def _batch_order(workdir):
  order = {}
  for line in open(os.path.join(workdir, "batches.0.jsonl")):
    rec = json.loads(line)
    order[rec["step"]] = rec["examples"]
  return order


def test_kill_and_resume_gives_identical_parameters_and_batch_order(toy_data, tmp_path):
  n, every = 12, 4
  straight = _run([toy_data, tmp_path / "straight", n, every], _env(1))
  out, _ = straight.communicate(timeout=1200)
  assert straight.returncode == 0, out

  killed_dir = tmp_path / "killed"
  victim = _run([toy_data, killed_dir, n, every], _env(1))
  deadline = time.time() + 1200
  while not (killed_dir / "checkpoints" / "8").is_dir():
    assert victim.poll() is None, victim.communicate()[0]
    assert time.time() < deadline
    time.sleep(0.05)
  victim.send_signal(signal.SIGKILL)
  victim.wait()
  assert not (killed_dir / "params.npz").exists()  # it really died before the end
  resumed = _run([toy_data, killed_dir, n, every], _env(1))
  out, _ = resumed.communicate(timeout=1200)
  assert resumed.returncode == 0, out
  assert "resumed from step" in out

  a, b = _params(tmp_path / "straight"), _params(killed_dir)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert _batch_order(tmp_path / "straight") == _batch_order(killed_dir)


def test_config_errors_name_the_field_before_any_compute(tmp_path):
  cfg = trainutil.tiny_config(str(tmp_path)).to_dict()
  del cfg["loss"]["tau"]
  with pytest.raises(ConfigError, match=r"loss\.tau.*missing"):
    from_config(TrainConfig, cfg)
  cfg = trainutil.tiny_config(str(tmp_path)).to_dict()
  cfg["data"]["batch_size"] = "eight"
  with pytest.raises(ConfigError, match=r"data\.batch_size.*int"):
    from_config(TrainConfig, cfg)
  cfg = trainutil.tiny_config(str(tmp_path)).to_dict()
  cfg["system"]["model"]["attention"] = "sparse"
  with pytest.raises(ConfigError, match="attention"):
    from_config(TrainConfig, cfg)
  cfg = trainutil.tiny_config(str(tmp_path)).to_dict()
  cfg["optim"]["learnig_rate"] = 1e-3
  with pytest.raises(ConfigError, match=r"optim\.learnig_rate"):
    from_config(TrainConfig, cfg)

  # Through the command line: a config file without a field fails at once, before a workdir exists.
  config_file = tmp_path / "broken.py"
  config_file.write_text(
      "import sys\nsys.path.insert(0, %r)\nimport trainutil\n"
      "def get_config():\n  c = trainutil.tiny_config('nowhere')\n  del c.system.model['width']\n  return c\n" % HERE)
  t0 = time.time()
  proc = subprocess.run([sys.executable, "-m", "blarm_jax.train", f"--config={config_file}",
                         f"--workdir={tmp_path / 'wd'}"], env=_env(1), capture_output=True, text=True, timeout=300)
  assert proc.returncode == 2
  assert "system.model.width" in proc.stderr and "missing" in proc.stderr
  assert "Traceback" not in proc.stderr
  assert not (tmp_path / "wd").exists()
