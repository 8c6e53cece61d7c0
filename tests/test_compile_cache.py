"""The command line's persistent compilation cache (`blarm_jax.compile_cache`): where it lives, that a second
process loads what the first compiled, and that a folder it cannot use leaves it off without an error."""

from __future__ import annotations

import os
import subprocess
import sys

import infer_testing as it

from blarm_jax import compile_cache

# Compiles one small program with the cache on; prints the cache's folder and the compile seconds the cache saved.
_PROGRAM = """
import jax, jax.numpy as jnp
from jax import monitoring
saved = []
monitoring.register_event_duration_secs_listener(
    lambda event, secs, **kw: saved.append(secs) if event == "/jax/compilation_cache/compile_time_saved_sec" else None)
from blarm_jax import compile_cache
path = compile_cache.enable()
jax.block_until_ready(jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)(jnp.arange(7.0)))
print(path, len(saved))
"""


def _env(**extra) -> dict:
  env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", compile_cache.ENV)}
  env["PYTHONPATH"] = it.REPO + os.pathsep + env.get("PYTHONPATH", "")
  env.update(extra)
  return env


def test_a_second_process_loads_the_programs_the_first_compiled(tmp_path):
  env = _env(XDG_CACHE_HOME=str(tmp_path))
  folder = os.path.join(str(tmp_path), "blarm_jax", "xla")
  runs = [subprocess.run([sys.executable, "-c", _PROGRAM], env=env, capture_output=True, text=True, timeout=120)
          for _ in range(2)]
  for run in runs:
    assert run.returncode == 0, run.stderr[-2000:]
  (first_path, first_hits), (second_path, second_hits) = (r.stdout.split() for r in runs)
  assert first_path == second_path == folder
  assert os.listdir(folder)
  assert int(first_hits) == 0 and int(second_hits) >= 1


def test_jax_s_own_setting_wins_and_an_empty_setting_turns_it_off(tmp_path, monkeypatch):
  monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
  monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "ours"))
  assert compile_cache.cache_dir() == str(tmp_path / "jax")
  monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
  assert compile_cache.cache_dir() == str(tmp_path / "ours")
  monkeypatch.setenv(compile_cache.ENV, "")
  assert compile_cache.enable() is None
  monkeypatch.delenv(compile_cache.ENV)
  monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
  assert compile_cache.cache_dir() == str(tmp_path / "xdg" / "blarm_jax" / "xla")


def test_a_folder_that_cannot_be_made_leaves_the_cache_off(tmp_path, monkeypatch):
  monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
  blocker = tmp_path / "a_file"
  blocker.write_text("not a folder")
  monkeypatch.setenv(compile_cache.ENV, str(blocker / "xla"))
  assert compile_cache.enable() is None
  assert blocker.read_text() == "not a folder"
