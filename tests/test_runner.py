"""The runner: a long video on a mesh of several skinning chunks compiles each stage once."""

from __future__ import annotations

import chex
import jax
import numpy as np

import infer_testing as it
from blarm_jax import runner as runner_mod
from blarm_jax.io import mesh as mesh_io


def test_every_window_and_chunk_reuses_one_compiled_stage(tmp_path, monkeypatch, gltf_dir):
  bundle = it.make_tiny_bundle(str(tmp_path / "bundle"), max_frames=4)
  real_jit = jax.jit
  # Each stage is traced at most once: the padded last window and the padded last vertex chunk keep their sizes.
  monkeypatch.setattr(runner_mod.jax, "jit", lambda fn: real_jit(chex.assert_max_traces(fn, n=1)))
  runner = runner_mod.Runner.from_checkpoint(bundle, vertex_chunk=512)
  monkeypatch.undo()
  verts, faces, _ = mesh_io.load_mesh(str(gltf_dir / "Fox.glb"))  # 1728 vertices: 4 chunks, the last one padded
  frames = it.synthetic_frames(11, it.TINY_SIZE, it.TINY_SIZE, seed=3)  # windows 0-3, 3-6, 6-9, 9-10 (padded)
  anim = runner.predict(frames, verts, faces)
  assert anim.vertices.shape == (11, len(verts), 3) and anim.window_starts.tolist() == [0, 3, 6, 9]
  assert np.isfinite(anim.vertices).all()
