"""Seeded fuzzing of the glTF import: thousands of mutants of the shared assets, in child processes under an
address-space cap, each ending as a loaded sequence (or first-frame mesh) or a one-line UserError.

The mutations (see `gltf_fuzz_worker.py`): members of the JSON (counts, offsets, lengths, strides, indices, types,
the node graph, morph weights), deleted members, lists repeated up to 20,000 times, hostile URIs (`../`, absolute,
schemes, NUL, links out of the folder, malformed data: URIs), key times in the binary buffers (1e9 s, NaN,
infinite, decreasing), JSON nested up to 100,000 deep, and bytes of the serialized file (flips, cuts, insertions,
GLB header and chunk lengths). A case fails on any other exception, a MemoryError under the cap, more than 10 s, or
an open of a file outside the case's folder (an audit hook watches every open).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

WORKER = pathlib.Path(__file__).with_name("gltf_fuzz_worker.py")
REPO = pathlib.Path(__file__).resolve().parents[2]
ADDRESS_SPACE_CAP = 4 << 30  # bytes: what the budgets of blarm_jax.io.limits must fit in
CASES_PER_WORKER = 1500
SEEDS = (17, 18)  # one worker per seed, run side by side


def test_fuzzed_gltf_files_load_or_fail_with_one_line(gltf_dir, tmp_path):
  env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
             MKL_NUM_THREADS="1")
  workers = []
  for seed in SEEDS:
    work = tmp_path / f"seed{seed}"
    work.mkdir()
    report = work / "report.json"
    cmd = [sys.executable, str(WORKER), str(gltf_dir), str(work), str(report), "--seed", str(seed),
           "--cases", str(CASES_PER_WORKER), "--address-space", str(ADDRESS_SPACE_CAP)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    workers.append((proc, report))
  reports = []
  for proc, report in workers:
    out, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, out.decode()[-3000:]
    reports.append(json.loads(report.read_text()))
  assert all(r["address_space"] == ADDRESS_SPACE_CAP for r in reports)
  failures = [f for r in reports for f in r["failures"]]
  assert not failures, json.dumps(failures[:10], indent=1)
  loaded = sum(r["loaded"] for r in reports)
  refused = sum(r["user_error"] for r in reports)
  assert loaded + refused == CASES_PER_WORKER * len(SEEDS)
  # Both ends are reached: the mutants are neither all harmless nor all broken.
  assert loaded > 0.1 * CASES_PER_WORKER and refused > 0.5 * CASES_PER_WORKER, (loaded, refused)
