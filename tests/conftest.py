"""Test-wide settings: rank promotion raises, so a silent broadcast is a bug the tests catch; compiled programs are
kept in a persistent cache made fresh for each session, so the many processes the tests start (training runs,
the command line) compile each program once between them."""

import atexit
import os
import pathlib
import shutil
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  _CACHE = tempfile.mkdtemp(prefix="blarm-jax-test-cache-")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # read by jax here and by every subprocess
  atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

SHARED_GLTF = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "gltf"
REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def gltf_dir() -> pathlib.Path:
  if not SHARED_GLTF.is_dir():
    pytest.skip(f"shared glTF assets not found at {SHARED_GLTF}")
  return SHARED_GLTF
