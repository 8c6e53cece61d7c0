"""How the fitting stage's programs are compiled.

XLA's CPU backend hands elementwise fusions to the YNNPACK library by default. On the fit's arrays (thousands of
points of 2 or 3 coordinates, a few hundred vertices) that ran an articulation step about 1.6 times slower
(docs/FITTING.md, Speed), so on the CPU the fit's own programs are compiled without it. Other backends compile
them as `jax.jit` does.
"""

from __future__ import annotations

import functools

import jax

CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def jit(fun=None, **kwargs):
  """`jax.jit`, with `CPU_COMPILER_OPTIONS` where the default backend is the CPU; as a decorator, with or without
  keyword arguments."""
  if fun is None:
    return functools.partial(jit, **kwargs)
  plain = jax.jit(fun, **kwargs)
  tuned = jax.jit(fun, compiler_options=CPU_COMPILER_OPTIONS, **kwargs)

  @functools.wraps(fun)
  def call(*args, **kw):
    return (tuned if jax.default_backend() == "cpu" else plain)(*args, **kw)
  return call
