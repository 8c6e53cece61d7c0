"""How the fitting stage's programs are compiled, and the sizes its arrays are padded to.

XLA's CPU backend hands elementwise fusions to the YNNPACK library by default. On the fit's arrays (thousands of
points of 2 or 3 coordinates, a few hundred vertices) that ran an articulation step about 1.6 times slower
(docs/FITTING.md, Speed), so on the CPU the fit's own programs are compiled without it. Other backends compile
them as `jax.jit` does.

Arrays whose length varies with the mesh or the video are padded to a few sizes (`bucket`), so that one compiled
program serves many inputs (in one process, and across runs through `blarm_jax.compile_cache`).
"""

from __future__ import annotations

import functools

import jax
import numpy as np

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


def bucket(n: int, at_least: int = 8, per_octave: int = 4) -> int:
  """`n` rounded up to one of `per_octave` sizes per octave (1, 2 or 4: multiples of that fraction of the power of
  two at or below it), and to `at_least`: padded to it, inputs of similar sizes share the compiled programs, for at
  most 1 / `per_octave` more work."""
  if n <= at_least:
    return at_least
  step = max(1, (1 << (int(n).bit_length() - 1)) // per_octave)
  return -(-int(n) // step) * step


def pad_rows(array, size: int, fill=None) -> np.ndarray:
  """`array` (N, ...) padded to `size` rows along its first axis: copies of its first row, or `fill`."""
  array = np.asarray(array)
  extra = size - len(array)
  if extra <= 0:
    return array
  rows = np.repeat(array[:1], extra, axis=0) if fill is None else np.full((extra,) + array.shape[1:], fill,
                                                                          array.dtype)
  return np.concatenate([array, rows], axis=0)
