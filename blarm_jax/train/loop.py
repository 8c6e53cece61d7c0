"""The training loop: sharded init, jitted step with donation, checkpoints, logging, evaluation, NaN guard.

Resume order: on start, the latest checkpoint in `<workdir>/checkpoints` (if any) restores the train state and the
data iterator's position; training continues from its step. A SIGTERM/SIGINT finishes the running step, saves, and
exits cleanly. A non-finite loss stops the run with a message before anything is saved, so the last good
checkpoint stays the latest.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from blarm_jax.data import pipeline
from blarm_jax.eval import metrics as eval_metrics
from blarm_jax.io import atomic
from blarm_jax.system import build_system
from blarm_jax.train import encoders, parallel
from blarm_jax.train.checkpoint import Checkpoints, abstract_like
from blarm_jax.train.config import TrainConfig
from blarm_jax.train.state import TrainState, make_optimizer, new_state
from blarm_jax.train.step import eval_step, model_inputs, train_step
from blarm_jax.typed_config import to_dict


class NonFiniteLoss(RuntimeError):
  pass


class _StopSignal:
  """Turns SIGTERM/SIGINT into a flag the loop checks between steps."""

  def __init__(self):
    self.received: int | None = None
    self._previous = {}

  def __enter__(self):
    for sig in (signal.SIGTERM, signal.SIGINT):
      try:
        self._previous[sig] = signal.signal(sig, self._handle)
      except ValueError:  # not the main thread
        pass
    return self

  def _handle(self, signum, frame):
    self.received = signum

  def __exit__(self, *exc):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)


class MetricsWriter:
  """JSONL + TensorBoard event files, written by process 0 only."""

  def __init__(self, workdir: str):
    self.enabled = jax.process_index() == 0
    if not self.enabled:
      return
    self.jsonl = open(os.path.join(workdir, "metrics.jsonl"), "a")
    from tensorboardX import SummaryWriter  # seconds to import; only process 0 writes TensorBoard files
    self.tb = SummaryWriter(os.path.join(workdir, "tensorboard"))

  def write(self, step: int, split: str, metrics: dict[str, float]) -> None:
    if not self.enabled:
      return
    self.jsonl.write(json.dumps({"step": step, "split": split, **metrics}) + "\n")
    self.jsonl.flush()
    for k, v in metrics.items():
      self.tb.add_scalar(f"{split}/{k}", v, step)
    self.tb.flush()

  def close(self):
    if self.enabled:
      self.jsonl.close()
      self.tb.close()


def _log(msg: str) -> None:
  if jax.process_index() == 0:
    print(msg, flush=True)


def pipeline_config(cfg: TrainConfig, *, shuffle: bool = True) -> pipeline.PipelineConfig:
  d = cfg.data
  return pipeline.PipelineConfig(
      batch_size=d.batch_size, num_points=d.num_points, seed=cfg.seed, shuffle=shuffle,
      brightness=d.brightness, contrast=d.contrast, num_workers=d.num_workers,
      use_cached_features=d.use_cached_features, use_part_features=cfg.system.model.use_part_features)


def _example_batch(local_batch: dict[str, np.ndarray], global_batch_size: int) -> dict[str, jax.ShapeDtypeStruct]:
  return {k: jax.ShapeDtypeStruct((global_batch_size,) + v.shape[1:], v.dtype) for k, v in local_batch.items()}


def init_state(system, optimizer, cfg: TrainConfig, example: dict[str, Any], mesh,
               frozen_params: dict[str, Any] | None = None) -> TrainState:
  """Initializes params directly into their (replicated) shardings: no host copy of a full model.

  `frozen_params` (loaded frozen encoders, `{"video_encoder": ..., "shape_encoder": ...}`) replace the random
  init of those subtrees (which XLA then never computes).
  """
  replicated = parallel.replicated(mesh)
  frozen = jax.tree.map(lambda x: _replicate(np.asarray(x), replicated), frozen_params or {})

  def init_fn(rng, frozen):
    k_params, k_dropout = jax.random.split(rng)
    dummy = {k: jnp.zeros(v.shape, v.dtype) for k, v in example.items()}
    params = system.init({"params": k_params, "dropout": k_dropout}, **model_inputs(dummy), deterministic=True)["params"]
    for name, subtree in frozen.items():
      if jax.tree.map(jnp.shape, subtree) != jax.tree.map(jnp.shape, params[name]):
        raise ValueError(f"the loaded {name} parameters do not fit the system's {name}")
    return new_state({**params, **frozen}, optimizer, cfg.seed)
  return jax.jit(init_fn, out_shardings=replicated)(jax.random.PRNGKey(cfg.seed), frozen)


def _replicate(array: np.ndarray, sharding) -> jax.Array:
  return jax.make_array_from_callback(array.shape, sharding, functools.partial(_index, array))


def compile_train_step(system, optimizer, cfg: TrainConfig, mesh):
  """The jitted step: replicated state (donated), batch split on `data`, replicated metrics."""
  return jax.jit(functools.partial(train_step, system=system, optimizer=optimizer, loss_cfg=cfg.loss),
                 in_shardings=(parallel.replicated(mesh), parallel.batch_sharding(mesh)),
                 out_shardings=(parallel.replicated(mesh), parallel.replicated(mesh)),
                 donate_argnums=(0,))


def evaluate(params, system, cfg: TrainConfig, mesh, examples: list[dict[str, np.ndarray]], eval_fn) -> dict[str, float]:
  """Means of the per-example statistics over the held-out examples (batched by the device count).

  Besides the device-side statistics of `eval_step` (l2, l2_static, lat_per_vtx, lat_per_shape), each example
  gets the evaluation protocol's chamfer scores on its N supervised points (`chamfer_scores`).
  """
  n_dev = mesh.devices.size
  totals: dict[str, list[np.ndarray]] = {}
  for start in range(0, len(examples), n_dev):
    chunk = examples[start:start + n_dev]
    pad = n_dev - len(chunk)
    chunk = chunk + [chunk[-1]] * pad
    batch = {k: np.stack([e[k] for e in chunk]) for k in chunk[0]}
    batch = {k: (v.astype(np.float32) if v.dtype == np.float16 else v) for k, v in batch.items()}
    sharding = parallel.batch_sharding(mesh)  # every process holds the whole eval batch
    batch = {k: jax.make_array_from_callback(v.shape, sharding, functools.partial(_index, v)) for k, v in batch.items()}
    out = {k: np.asarray(v)[:len(chunk) - pad] for k, v in eval_fn(params, batch).items()}
    vertices = out.pop("vertices")
    for example, verts_TxNx3 in zip(chunk, vertices):
      for k, v in chamfer_scores(verts_TxNx3, example["trajectories"]).items():
        out.setdefault(k, []).append(v)
    for k, v in out.items():
      totals.setdefault(k, []).append(np.asarray(v))
  return {k: float(np.concatenate(v).mean()) for k, v in totals.items()}


def chamfer_scores(pred_TxNx3: np.ndarray, gt_TxNx3: np.ndarray) -> dict[str, float]:
  """The chamfer metrics of `blarm_jax.eval.metrics` on one example's supervised points, in unit-box units.

  No ICP: prediction and ground truth are already in the same (normalized) frame. `chamfer` is the per-frame
  chamfer score averaged over frames (CD-4D without its alignment), `cd_motion` the tracked error of frame-0
  nearest-neighbour correspondences (CD-Motion without its alignment), `cd_motion_static` the same for the first
  frame held still: the static-mesh baseline that a model must beat.
  """
  pred = np.asarray(pred_TxNx3, np.float64)
  gt = np.asarray(gt_TxNx3, np.float64)
  static = np.broadcast_to(gt[:1], gt.shape)
  return {
      "chamfer": float(np.mean([eval_metrics.chamfer(p, g, num_queries=0) for p, g in zip(pred, gt)])),
      "cd_motion": eval_metrics.motion_chamfer(pred, gt),
      "cd_motion_static": eval_metrics.motion_chamfer(static, gt),
  }


def _index(array, index):
  return array[index]


def _eval_examples(cfg: TrainConfig) -> list[dict[str, np.ndarray]]:
  eval_dir = cfg.data.eval_dir or cfg.data.train_dir
  try:
    examples = pipeline.load_split(eval_dir, "eval", limit=cfg.data.eval_examples)
  except Exception as e:  # a dataset without an eval split trains without periodic evaluation
    _log(f"no periodic evaluation: {e}")
    return []
  return [pipeline.evaluation_view(e, cfg.data.num_points, cfg.data.use_cached_features,
                                   cfg.system.model.use_part_features) for e in examples]


def train(cfg: TrainConfig, workdir: str, config_json: dict | None = None) -> TrainState:
  """Trains `cfg.steps` steps (resuming from `workdir` when it holds checkpoints) and returns the final state."""
  os.makedirs(workdir, exist_ok=True)
  if jax.process_index() == 0:
    atomic.write_text(os.path.join(workdir, "config.json"),
                      json.dumps(config_json if config_json is not None else to_dict(cfg), indent=2))
  mesh = parallel.data_mesh()
  parallel.check_batch_size(cfg.data.batch_size, mesh)
  encoders.check_weight_paths(cfg.system, cfg.data.use_cached_features)

  data_cfg = pipeline_config(cfg)
  iterator = pipeline.make_iterator(cfg.data.train_dir, data_cfg, process_index=jax.process_index(),
                                    process_count=jax.process_count())
  first_state = iterator.get_state()
  first_batch = next(iterator)
  first_batch.pop("example_index")
  # Frozen encoders are loaded only for inputs the examples do not hold cached tokens of.
  video_encoder, shape_encoder, frozen_params = encoders.for_training(cfg, first_batch)
  system = build_system(cfg.system, video_encoder=video_encoder, shape_encoder=shape_encoder)
  optimizer = make_optimizer(cfg.optim, cfg.steps, trainable_mask=system.trainable_mask if frozen_params else None)
  example = _example_batch(first_batch, cfg.data.batch_size)
  state = init_state(system, optimizer, cfg, example, mesh, frozen_params=frozen_params)
  n_params = sum(x.size for x in jax.tree.leaves(state.params))

  ckpt = Checkpoints(workdir, keep=cfg.keep_checkpoints)
  if ckpt.latest_step() is not None:
    state, data_state = ckpt.restore(abstract_like(state))
    iterator.set_state(data_state)
    _log(f"resumed from step {int(state.step)} in {ckpt.directory}")
  else:
    iterator.set_state(first_state)

  step_fn = compile_train_step(system, optimizer, cfg, mesh)
  eval_fn = jax.jit(functools.partial(eval_step, system=system), out_shardings=parallel.replicated(mesh))
  eval_examples = _eval_examples(cfg)
  writer = MetricsWriter(workdir)
  # The stream positions of every step's examples (this process's rows): the record of the batch order.
  batch_log = open(os.path.join(workdir, f"batches.{jax.process_index()}.jsonl"), "a", buffering=1)
  _log(f"training {n_params / 1e6:.2f}M parameters on {mesh.devices.size} device(s) x {jax.process_count()} "
       f"process(es), global batch {cfg.data.batch_size}, {cfg.steps} steps -> {workdir}")

  step = int(state.step)
  start_step, t0 = step, time.time()
  window_t, window_steps, pending = time.time(), 0, None

  def check(metrics, at_step):
    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
    if not all(math.isfinite(v) for v in values.values()):
      bad = [k for k, v in values.items() if not math.isfinite(v)]
      raise NonFiniteLoss(f"non-finite {', '.join(bad)} at step {at_step}; stopping without saving "
                          f"(last good checkpoint: step {ckpt.latest_step()})")
    return values

  try:
    with _StopSignal() as stop:
      while step < cfg.steps:
        local = next(iterator)
        batch_log.write(json.dumps({"step": step + 1, "examples": local.pop("example_index").tolist()}) + "\n")
        batch = parallel.global_batch(local, mesh)
        data_state = iterator.get_state()
        state, metrics = step_fn(state, batch)
        step += 1
        window_steps += 1
        if pending is not None:  # read one step late so the host never waits on the device
          values = check(*pending)
          if pending[1] % cfg.log_every == 0 or pending[1] == 1:
            rate = window_steps * cfg.data.batch_size / max(time.time() - window_t, 1e-9)
            eta = (cfg.steps - step) * (time.time() - t0) / max(step - start_step, 1)
            _log(f"step {pending[1]:>7d}  " + "  ".join(f"{k} {v:.4g}" for k, v in sorted(values.items()))
                 + f"  {rate:.1f} ex/s  eta {eta / 60:.1f} min")
            writer.write(pending[1], "train", {**values, "examples_per_s": rate})
            window_t, window_steps = time.time(), 0
        pending = (metrics, step)
        must_save = step % cfg.checkpoint_every == 0 or step == cfg.steps or stop.received is not None
        if must_save:
          check(metrics, step)
          ckpt.save(step, state, data_state)
        if eval_examples and (step % cfg.eval_every == 0 or step == cfg.steps):
          ev = evaluate(state.params, system, cfg, mesh, eval_examples, eval_fn)
          _log(f"eval {step:>7d}  " + "  ".join(f"{k} {v:.4g}" for k, v in sorted(ev.items())))
          writer.write(step, "eval", ev)
        if stop.received is not None:
          _log(f"stopped by signal {stop.received} at step {step}; checkpoint saved")
          break
    if pending is not None:
      check(*pending)
  finally:
    batch_log.close()
    writer.close()
    ckpt.close()
  return state
