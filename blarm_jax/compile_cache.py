"""The command line's persistent compilation cache: the programs one run compiles serve the next.

Most of a first `python -m blarm_jax.infer` run on the CPU is compilation: every mesh has its own vertex, face and
edge counts, and the fit's programs are compiled for them. The CLIs (`infer`, `demo`, `eval`) keep the compiled
programs in JAX's persistent compilation cache, so a second run on the same mesh (another video, other settings)
loads them instead (docs/INFERENCE.md, Speed). A loaded program is the one compiled: results are the same floats.

Where the cache lives:
- `JAX_COMPILATION_CACHE_DIR` set: JAX's own setting is kept;
- otherwise `BLARM_JAX_CACHE_DIR`, set to an empty string to turn the cache off;
- otherwise `$XDG_CACHE_HOME/blarm_jax/xla` (`~/.cache/blarm_jax/xla`).
Every program is kept, however fast it compiled (the fit runs about 150, most of them small), and the oldest are
dropped once the folder holds `MAX_BYTES`. A folder that cannot be made or written leaves the cache off.
"""

from __future__ import annotations

import os

import jax

ENV = "BLARM_JAX_CACHE_DIR"
MAX_BYTES = 512 * 1024 * 1024


def default_dir() -> str:
  base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "blarm_jax", "xla")


def cache_dir() -> str | None:
  """The folder the cache would use (module docstring), or None where it is turned off."""
  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return os.environ["JAX_COMPILATION_CACHE_DIR"]
  path = os.environ.get(ENV, default_dir())
  return path or None


def enable() -> str | None:
  """Turns the cache on for this process; returns its folder, or None where it stays off."""
  path = cache_dir()
  if path is None:
    return None
  try:
    os.makedirs(path, exist_ok=True)
  except OSError:
    return None
  if not os.access(path, os.W_OK | os.X_OK):
    return None
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
  return path
