"""Train state and optimizer: optax Adam with global-norm clipping and an optional warmup/cosine schedule."""

from __future__ import annotations

from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax

from blarm_jax.train.config import OptimConfig


@flax.struct.dataclass
class TrainState:
  step: jax.Array  # int32 scalar: number of updates applied
  params: Any
  opt_state: Any
  rng: jax.Array  # uint32[2]: the root key; each step folds in its step number


def learning_rate_schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
  if cfg.schedule == "constant":
    if cfg.warmup_steps:
      return optax.join_schedules(
          [optax.linear_schedule(0.0, cfg.learning_rate, cfg.warmup_steps), optax.constant_schedule(cfg.learning_rate)],
          [cfg.warmup_steps])
    return optax.constant_schedule(cfg.learning_rate)
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0 if cfg.warmup_steps else cfg.learning_rate,
      peak_value=cfg.learning_rate,
      warmup_steps=cfg.warmup_steps,
      decay_steps=max(total_steps, cfg.warmup_steps + 1),
      end_value=cfg.learning_rate * cfg.end_learning_rate_factor)


def make_optimizer(cfg: OptimConfig, total_steps: int,
                   trainable_mask: Callable[[Any], Any] | None = None) -> optax.GradientTransformation:
  """Adam with clipping; with `trainable_mask` (params -> pytree of bools), parameters marked False (frozen
  encoders) get zero updates and no optimizer state, and stay out of the clipping norm."""
  schedule = learning_rate_schedule(cfg, total_steps)
  if cfg.weight_decay > 0:
    adam = optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)
  else:
    adam = optax.adam(schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps)
  optimizer = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adam)
  if trainable_mask is None:
    return optimizer

  def labels(params):
    return jax.tree.map(lambda keep: "trainable" if keep else "frozen", trainable_mask(params))

  return optax.multi_transform({"trainable": optimizer, "frozen": optax.set_to_zero()}, labels)


def new_state(params: Any, optimizer: optax.GradientTransformation, seed: int) -> TrainState:
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params),
                    rng=jax.random.PRNGKey(seed))
