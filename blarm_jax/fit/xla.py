"""How the fitting stage's programs are compiled.

XLA's CPU backend hands elementwise fusions to the YNNPACK library by default. On the fit's arrays (thousands of
points of 2 or 3 coordinates, a few hundred vertices) that ran an articulation step about 1.6 times slower and the
turns about 2 times (`experiments/bench/fit_speed.py`), so the fit's own programs are compiled without it. The
option is one of XLA's debug options, which every backend reads and only the CPU backend acts on.
"""

from __future__ import annotations

import functools

import jax

COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def jit(fun=None, **kwargs):
  """`jax.jit` with the fit's compiler options; as a decorator, with or without keyword arguments."""
  if fun is None:
    return functools.partial(jit, **kwargs)
  return jax.jit(fun, compiler_options=COMPILER_OPTIONS, **kwargs)
