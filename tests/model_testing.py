"""Helpers shared by the model tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Tests check numbers, not speed: the lowest backend optimization level compiles several times faster on CPU.
FAST = {"xla_backend_optimization_level": 0}


def fast_jit(fn, **kwargs):
  return jax.jit(fn, compiler_options=FAST, **kwargs)


def random_like(tree, seed: int, scale: float = 0.3):
  """A pytree of the same shapes filled with N(0, scale^2) float32 values (every leaf nonzero)."""
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, scale, s.shape).astype(np.float32)), tree)


def perturb(tree, seed: int, scale: float = 0.1):
  """`tree` plus N(0, scale^2) noise on every leaf: moves zero-initialized layers away from zero."""
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda x: x + jnp.asarray(rng.normal(0.0, scale, x.shape).astype(np.float32)), tree)


def init_shapes(module, *args, **kwargs):
  """Parameter shapes of `module.init(key, *args, **kwargs)`, traced only (nothing compiled)."""
  return jax.eval_shape(lambda key: module.init(key, *args, **kwargs), jax.random.PRNGKey(0))


def random_params(module, *args, seed: int = 0, scale: float = 0.3, **kwargs):
  """Random parameters for `module` without compiling its initializer."""
  return random_like(init_shapes(module, *args, **kwargs), seed, scale)
