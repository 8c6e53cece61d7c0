"""Test-wide settings: rank promotion raises, so a silent broadcast is a bug the tests catch."""

import os
import pathlib

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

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
