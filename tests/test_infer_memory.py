"""A 2-million-vertex mesh goes through `python -m blarm_jax.infer` in bounded memory.

The bound on the peak resident set of the inference process is
  BASE_MB + PER_VERTEX_BYTES * V,
- BASE_MB = 700: the interpreter, JAX/XLA and the compiled programs; the same command on a 900-vertex mesh peaks
  at ~450 MB on these machines.
- PER_VERTEX_BYTES = 600, what a streaming implementation needs per vertex: float32 copies of the positions
  (input, normalized), the normals and the weights (~60 B), the outputs (3 frames, ~36 B) and one window's
  predicted frames (8 x 12 B = 96 B), plus the per-face float64 transients of the vertex normals and of the surface
  sampling (two faces per vertex, ~200 B) and the mesh reader's own copies (~200 B). Measured: ~1.4 GB in all.
Anything that holds per-vertex, per-frame and per-component arrays at once (J x M x 12 B = 384 B per vertex for
this model), float64 copies of the predicted frames, or the skinning network's activations for all vertices
(width 32, several layers: >1 KB per vertex) goes past it.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

import infer_testing as it
from blarm_jax.io import video as video_io

BASE_MB = 700
PER_VERTEX_BYTES = 600

# The peak is read from VmHWM, the high-water mark of this process's own address space. `ru_maxrss` would not do:
# Linux carries it across fork and exec, so it starts at the RSS of the parent (the test runner, gigabytes after
# the other tests) at the moment of the fork.
_MEASURE = """
import runpy, sys
sys.argv = ["blarm_jax.infer"] + sys.argv[1:]
code = 0
try:
  runpy.run_module("blarm_jax.infer", run_name="__main__")
except SystemExit as e:
  code = e.code or 0
with open("/proc/self/status") as f:
  print("PEAK_RSS_KB", next(line.split()[1] for line in f if line.startswith("VmHWM:")))
sys.exit(code)
"""


def write_grid_ply(path: str, side: int) -> tuple[int, int]:
  """A wavy side x side grid as a binary PLY (written directly: 2M vertices in about a second)."""
  lin = np.linspace(0.0, 1.0, side, dtype=np.float32)
  yy, xx = np.meshgrid(lin, lin, indexing="ij")
  verts = np.stack([xx, yy, 0.2 * np.sin(6 * xx) * np.cos(4 * yy)], -1).reshape(-1, 3)
  idx = np.arange(side * side, dtype=np.int32).reshape(side, side)
  a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
  faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
  records = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
  records["n"], records["i"] = 3, faces
  header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\nproperty float x\n"
            f"property float y\nproperty float z\nelement face {len(faces)}\n"
            "property list uchar int vertex_indices\nend_header\n")
  with open(path, "wb") as f:
    f.write(header.encode())
    f.write(verts.astype("<f4").tobytes())
    f.write(records.tobytes())
  return len(verts), len(faces)


def test_two_million_vertices_in_bounded_memory(tmp_path):
  num_v, _ = write_grid_ply(str(tmp_path / "grid.ply"), 1415)
  assert num_v >= 2_000_000
  bundle = it.make_tiny_bundle(str(tmp_path / "bundle"))
  video = str(tmp_path / "v.mp4")
  video_io.write_mp4(video, it.synthetic_frames(3, 32, 32), 24.0)
  out = tmp_path / "out"
  env = dict(os.environ, PYTHONPATH=it.REPO, JAX_PLATFORMS="cpu")
  result = subprocess.run([sys.executable, "-c", _MEASURE, "--mesh", str(tmp_path / "grid.ply"), "--video", video,
                           "--out", str(out), "--checkpoint", bundle, "--formats", "npz", "--no-fit"],
                          capture_output=True, text=True, timeout=300, env=env, cwd=it.REPO)
  assert result.returncode == 0, result.stderr
  peak_mb = int(result.stdout.split("PEAK_RSS_KB")[-1].split()[0]) / 1024
  bound_mb = BASE_MB + PER_VERTEX_BYTES * num_v / 2**20
  assert peak_mb < bound_mb, (peak_mb, bound_mb)
  with np.load(out / "animation.npz") as z:
    assert z["vertices"].shape == (3, num_v, 3) and z["weights"].shape[0] == num_v
    assert np.all(np.isfinite(z["vertices"][:, ::9973]))
