"""Blender's own glTF importer reads the tree rig as written: the vertices it evaluates are the file's.

Runs only where `blender` is on PATH (Blender 3.4 or later, in background mode); skipped otherwise."""

from __future__ import annotations

import importlib.util
import pathlib
import shutil
import subprocess

import numpy as np
import pytest

from blarm_jax.data import synthetic
from blarm_jax.io import rig_export



def _blender_has_numpy() -> bool:
  """Blender's glTF importer needs NumPy in Blender's Python (bundled with blender.org's builds; a distribution's
  Blender on the system Python has it only with the system's NumPy package)."""
  done = subprocess.run(["blender", "--factory-startup", "-b", "--python-expr",
                         "import sys, numpy; sys.stdout.write('numpy ok\\n')"], capture_output=True, text=True,
                        timeout=120)
  return "numpy ok" in done.stdout


pytestmark = [pytest.mark.skipif(shutil.which("blender") is None, reason="blender is not on PATH"),
              pytest.mark.skipif(shutil.which("blender") is not None and not _blender_has_numpy(),
                                 reason="Blender's Python has no NumPy, which its glTF importer needs")]

MOVING = synthetic.SyntheticConfig(static_joint_prob=0.0, root_static_prob=0.0, static_sequence_prob=0.0)
SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "experiments" / "blender_outliner.py"


def _script():
  spec = importlib.util.spec_from_file_location("blender_outliner", SCRIPT)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_blender_evaluates_the_tree_glb_as_exported(tmp_path):
  num_t, fps = 10, 20.0
  seq, truth = synthetic.generate_with_rig(2, num_frames=num_t, fps=fps, config=MOVING)  # slides and hinges
  world = truth.transforms @ np.linalg.inv(truth.transforms[0])[None]
  path = tmp_path / "tree.glb"
  report, rig = rig_export.write_rig_glb(path, seq.vertices[0], seq.faces, truth.weights, world[..., :3, :3],
                                         world[..., :3, 3], fps)
  rest = seq.vertices[0].astype(np.float64)
  exact = (np.einsum("vk,tkij,vj->tvi", truth.weights, world[..., :3, :3], rest)
           + np.einsum("vk,tki->tvi", truth.weights, world[..., :3, 3]))
  blender = _script()
  npz = tmp_path / "blender.npz"
  blender.run_blender(str(path), str(npz), [0, 4, num_t - 1])
  result = blender.compare(str(path), str(npz), exact)
  assert [name for name, _ in result["bones"]] == list(rig.names)
  assert all(parent == ("" if p < 0 else rig.names[p]) for (_, parent), p in zip(result["bones"], rig.parents))
  assert result["rest_match_max"] < 1e-6
  assert result["max_error"] < 1e-5  # the file's skinning, to float32 rounding
  # And the exact blend within the error the export reports (`compare` divides by the rest pose's diagonal).
  diag = np.linalg.norm(rest.max(0) - rest.min(0))
  assert result["max_error_reference"] * diag <= report.topk_max_error + 1e-5 * diag
