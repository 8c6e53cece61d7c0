"""The benchmark CLI: `score` on folders written here, `run --quick` end to end, the benchmark windows, CLI errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree
import trimesh

from blarm_jax import geometry, model_io
from blarm_jax.data.sequence import Sequence, load_sequence
from blarm_jax.errors import run_cli
from blarm_jax.eval import benchmark, metrics
from blarm_jax.eval.__main__ import main
from blarm_jax.io import gltf, mesh as mesh_io
from blarm_jax.model.config import ModelConfig
from blarm_jax.model_io import save_bundle
from blarm_jax.runner import SAMPLE_SEED
from blarm_jax.system import SystemConfig, build_system
from blarm_jax.typed_config import to_dict

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCORE_FLAGS = ["--points", "3000", "--icp-points", "256", "--icp-iters", "20", "--queries", "1000"]
SCORE_PROTOCOL = metrics.Protocol(num_samples=3000, icp_points=256, num_queries=1000, icp_iters=20)


# ----------------------------------------------------------------------------------------------- helpers


def _bending_box(num_frames: int, twist: bool) -> tuple[np.ndarray, np.ndarray]:
  """A warped slab (no rotational symmetry, so the ICP's 24 starts have one clear winner) whose right part bends
  or twists progressively: (T,V,3), faces."""
  box = trimesh.creation.box(extents=(2.0, 0.6, 0.4)).subdivide().subdivide()
  x, y, z = np.asarray(box.vertices, np.float64).T
  rest = np.stack([x, y * (1 + 0.3 * x) + 0.15 * x * x, z * (1 + 0.8 * (y + 0.3)) + 0.1 * x], axis=1)
  frames = []
  for t in range(num_frames):
    c, s = np.cos(0.5 * t), np.sin(0.5 * t)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) if twist else np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    weight = np.clip(rest[:, :1] / 0.5, 0.0, 1.0)  # 0 on the left half, 1 beyond x = 0.5
    frames.append((1 - weight) * rest + weight * (rest @ rot.T) + [0.2 * t, 0.0, 0.0])
  return np.stack(frames).astype(np.float32), np.asarray(box.faces, np.int32)


def _unit_box_gt(verts_TxVx3, faces, num_points: int) -> tuple[np.ndarray, np.ndarray]:
  """Ground-truth surfaces and vertices moved so that the surfaces' frame 0 fills the unit box: the paper
  convention then equals the raw one x100 and `score_sequence` runs the protocol once (half the test's time)."""
  surfaces = metrics.surfaces_from_mesh(verts_TxVx3, faces, num_points, seed=0)
  lo, hi = surfaces[0, :, :3].min(0).astype(np.float64), surfaces[0, :, :3].max(0).astype(np.float64)
  center, scale = (lo + hi) / 2, 1.0 / (hi - lo).max()
  surfaces[..., :3] = (surfaces[..., :3] - center) * scale
  return surfaces, ((verts_TxVx3 - center) * scale).astype(np.float32)


def _write_frames(folder, verts_TxVx3, faces) -> None:
  os.makedirs(folder, exist_ok=True)
  for t, verts in enumerate(verts_TxVx3):
    trimesh.Trimesh(verts, faces, process=False).export(os.path.join(folder, f"mesh_{t:02d}.glb"))


def _cli_error(argv, capsys) -> str:
  """Runs the CLI in-process as `python -m` would; returns its stderr after checking exit status 2."""
  with pytest.raises(SystemExit) as exit_info:
    run_cli(main, argv)
  assert exit_info.value.code == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: ") and "\n" not in err, err
  return err


def _random_params(system_cfg, seed: int):
  """Random parameters of the system's shapes drawn in numpy (no compiled init): kernels N(0, 1/fan_in)."""
  system = build_system(system_cfg)
  s = system_cfg.image_size
  shapes = jax.eval_shape(lambda key: system.init(key, frames=np.zeros((1, 2, s, s, 3), np.uint8),
                                                  points=np.zeros((1, 16, 3), np.float32),
                                                  normals=np.zeros((1, 16, 3), np.float32))["params"],
                          jax.random.PRNGKey(0))
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = path[-1].key
    if name == "kernel":
      return rng.normal(0.0, 1.0 / np.sqrt(np.prod(leaf.shape[:-1])), leaf.shape).astype(np.float32)
    if name == "scale":
      return (1.0 + rng.normal(0.0, 0.05, leaf.shape)).astype(np.float32)
    return rng.normal(0.0, 0.05 if name == "bias" else 0.5, leaf.shape).astype(np.float32)

  return jax.tree_util.tree_map_with_path(draw, shapes)


@pytest.fixture(scope="module")
def tiny_bundles(tmp_path_factory):
  """Tiny random models in the bundle format: one 'lbs' (J = 4) and one 'vertex_offsets'."""
  folder = tmp_path_factory.mktemp("bundles")
  paths = {}
  for seed, representation in enumerate(("lbs", "vertex_offsets")):
    cfg = SystemConfig(model=ModelConfig.tiny(dropout=0.0, max_frames=8, skin_query_chunk=256,
                                              representation=representation),
                       video_width=32, video_depth=1, video_heads=4, patch_size=8, shape_width=32, shape_depth=1,
                       shape_heads=4, shape_num_latents=16, image_size=32, num_points=128)
    paths[representation] = str(folder / representation)
    save_bundle(paths[representation], to_dict(cfg), _random_params(cfg, seed), extra={"fps": 24.0})
  return paths


# ----------------------------------------------------------------------------------------------- score


def test_score_same_meshes_near_zero_and_static_equals_direct_scoring(tmp_path):
  gt_dir, same_dir, static_dir = tmp_path / "gt", tmp_path / "same", tmp_path / "static"
  sequences = {}
  for uid, twist in (("bend", False), ("twist", True)):
    verts, faces = _bending_box(3, twist)
    surfaces, verts = _unit_box_gt(verts, faces, 3000)
    sequences[uid] = (verts, faces, surfaces)
    os.makedirs(gt_dir / uid)
    np.save(gt_dir / uid / "surfaces.npy", surfaces)
    _write_frames(same_dir / uid, verts, faces)
    _write_frames(static_dir / uid, np.repeat(verts[:1], len(verts), axis=0), faces)
  for name in ("same", "static"):
    assert main(["score", "--gt", str(gt_dir), "--pred", str(tmp_path / name), "--out",
                 str(tmp_path / f"{name}.json"), *SCORE_FLAGS]) == 0
  same = json.loads((tmp_path / "same.json").read_text())
  static = json.loads((tmp_path / "static.json").read_text())
  assert sorted(same["per_uid"]) == sorted(static["per_uid"]) == ["bend", "twist"]

  for uid, (verts, faces, gt) in sequences.items():
    # Static: exactly what the metric gives on the static sequence computed here.
    direct = metrics.score_sequence(np.repeat(verts[:1], len(verts), axis=0), faces, gt, protocol=SCORE_PROTOCOL)
    assert static["per_uid"][uid] == pytest.approx(direct, rel=1e-6)
    # Same meshes: at the sampling noise floor (the identity-aligned chamfer of an independent sampling, brute
    # force), well below the static baseline.
    floor = []
    for t in range(len(verts)):
      samples = trimesh.sample.sample_surface(trimesh.Trimesh(verts[t], faces, process=False), 3000, seed=7)[0]
      floor.append(cKDTree(samples).query(gt[t, :, :3])[0].mean() + cKDTree(gt[t, :, :3]).query(samples)[0].mean())
    floor = float(np.mean(floor))
    scores = same["per_uid"][uid]
    assert scores["cd_3d"] < 1.6 * floor and scores["cd_4d"] < 1.6 * floor and scores["cd_motion"] < 2 * floor, (
        scores, floor)
    for key in benchmark.SCORE_KEYS:
      assert 1.5 * scores[key] < static["per_uid"][uid][key], (uid, key)
    assert scores["paper_cd_3d"] == pytest.approx(100 * scores["cd_3d"])
  for key in benchmark.SCORE_KEYS:
    assert static["mean"][key] == pytest.approx(np.mean([static["per_uid"][u][key] for u in sequences]))


def test_score_errors_are_one_line(tmp_path, capsys):
  verts, faces = _bending_box(3, twist=False)
  gt_dir = tmp_path / "gt"
  os.makedirs(gt_dir / "a")
  np.save(gt_dir / "a" / "surfaces.npy", metrics.surfaces_from_mesh(verts, faces, 200, seed=0))
  assert "no such ground-truth folder" in _cli_error(["score", "--gt", str(tmp_path / "nope"), "--pred",
                                                      str(tmp_path)], capsys)
  os.makedirs(tmp_path / "empty" / "a")
  assert "no mesh_* files" in _cli_error(["score", "--gt", str(gt_dir), "--pred", str(tmp_path / "empty")], capsys)
  os.makedirs(tmp_path / "other" / "b")
  assert "no prediction folder for this uid" in _cli_error(
      ["score", "--gt", str(gt_dir), "--pred", str(tmp_path / "other")], capsys)
  _write_frames(tmp_path / "short" / "a", verts[:2], faces)
  assert "2 mesh frames, but the ground truth has 3" in _cli_error(
      ["score", "--gt", str(gt_dir), "--pred", str(tmp_path / "short")], capsys)
  _write_frames(tmp_path / "topo" / "a", verts, faces)
  trimesh.Trimesh(verts[2], faces[::-1], process=False).export(tmp_path / "topo" / "a" / "mesh_02.glb")
  assert "faces differ" in _cli_error(["score", "--gt", str(gt_dir), "--pred", str(tmp_path / "topo")], capsys)
  np.save(gt_dir / "a" / "surfaces.npy", np.zeros((3, 5)))
  assert "expected (T, V, 6)" in _cli_error(["score", "--gt", str(gt_dir), "--pred", str(tmp_path / "topo")], capsys)


def test_cli_module_exits_with_one_line(tmp_path):
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu")
  proc = subprocess.run([sys.executable, "-m", "blarm_jax.eval", "score", "--gt", str(tmp_path / "missing"),
                         "--pred", str(tmp_path)], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
  assert proc.returncode == 2
  assert proc.stderr.strip().count("\n") == 0 and "no such ground-truth folder" in proc.stderr


# ----------------------------------------------------------------------------------------------- windows


def test_windows_skip_static_clips_and_files_without_animation(gltf_dir):
  windows, skipped = benchmark.collect_windows(
      [str(gltf_dir / "MorphPrimitivesTest"), str(gltf_dir / "greenman.glb")], 1, 2_000_000, num_frames=16,
      fps=24.0, all_windows=True, max_windows=2)
  reasons = {s["input"]: s["reason"] for s in skipped}
  assert any("MorphPrimitivesTest" in k and v == "no animation" for k, v in reasons.items()), reasons
  assert any("0_pose" in k and v == "fewer than 2 distinct frames" for k, v in reasons.items()), reasons
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    clips = {c.name: load_sequence(gltf_dir / "greenman.glb", clip=i, fps=24.0)
             for i, c in enumerate(gltf.list_clips(gltf_dir / "greenman.glb"))}
  got = {(w.clip, w.start): w for w in windows if w.clip is not None}
  # Stride 16 at most 2 windows: idle (60 frames) 0, 16; move (30) 0; attack (20) 0; pose: skipped.
  assert sorted(got) == [("1_idle", 0), ("1_idle", 16), ("2_move", 0), ("3_attack", 0)]
  for (clip, start), w in got.items():
    np.testing.assert_array_equal(w.sequence.vertices, clips[clip].vertices[start:start + 16])
  synthetic = [w for w in windows if w.clip is None]
  assert len(synthetic) == 1 and synthetic[0].source == "synthetic:2000000"
  assert len({w.uid for w in windows}) == len(windows)


def test_short_clip_is_padded_by_holding_its_last_frame():
  verts, faces = _bending_box(5, twist=False)
  windows, skipped = benchmark.windows_of(Sequence(verts, faces), "x.npz", None, 8, False, 4)
  assert not skipped and windows[0].padded_frames == 3
  np.testing.assert_array_equal(windows[0].sequence.vertices[5:], np.repeat(verts[-1:], 3, axis=0))


# ----------------------------------------------------------------------------------------------- run


def test_model_method_matches_the_system_applied_directly(tiny_bundles):
  verts, faces = _bending_box(1, twist=False)  # 386 vertices: padded to 512 queries
  frames = np.random.default_rng(0).integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
  method = benchmark.ModelMethod(tiny_bundles["lbs"])
  out = method.predict(frames, verts[0], faces)
  cfg, params, _ = model_io.load_model(tiny_bundles["lbs"])
  points, normals, _, _ = mesh_io.sample_surface(verts[0], faces, cfg.num_points, seed=SAMPLE_SEED)
  pred = jax.jit(lambda p: build_system(cfg).apply(
      {"params": p}, frames[None], points[None], normals[None], verts[0][None],
      geometry.vertex_normals(verts[0], faces).astype(np.float32)[None]))(params)
  np.testing.assert_allclose(out.vertices, np.asarray(pred.vertices[0]), atol=1e-5)
  np.testing.assert_allclose(out.weights, np.asarray(pred.weights[0]), atol=1e-6)
  assert out.vertices.shape == (8, len(verts[0]), 3)


def test_run_quick_writes_tables_with_all_methods(tmp_path, gltf_dir, tiny_bundles, capsys):
  results_dir, export_dir = tmp_path / "results", tmp_path / "export"
  argv = ["run", "--inputs", str(gltf_dir / "CesiumMan.glb"), "--synthetic", "1", "--quick", "--frames", "8",
          "--checkpoint", tiny_bundles["lbs"], "--offsets-checkpoint", tiny_bundles["vertex_offsets"],
          "--name", "quick", "--results-dir", str(results_dir), "--export", str(export_dir)]
  assert main(argv) == 0
  results = json.loads((results_dir / "quick.json").read_text())
  markdown = (results_dir / "quick.md").read_text()
  methods = ["static", "oracle", "model", "offsets"]
  assert results["methods"] == methods
  uids = [x["uid"] for x in results["inputs"]]
  assert len(uids) == 2 and uids[1] == "synthetic-2000000"
  assert results["settings"]["oracle"]["num_components"] == 4  # J of the checkpoint
  mean_table = markdown.split("## Mean over")[1].split("## Per input")[0]
  assert mean_table.count("| s / window |") == 1
  for name in methods:
    assert sorted(results["per_input"][name]) == sorted(uids)
    assert f"| {name} |" in markdown
    # The mean table's last column: the method's seconds per window, as the results hold them.
    row = next(line for line in mean_table.splitlines() if line.startswith(f"| {name} |"))
    assert row.split("|")[-2].strip() == f"{results['seconds_per_window'][name]:.2f}"
  for uid in uids:
    static, oracle = results["per_input"]["static"][uid], results["per_input"]["oracle"][uid]
    for key in ("cd_motion", "paper_cd_motion"):
      assert static[key] > 0 and oracle[key] < static[key], (uid, key, static[key], oracle[key])
    assert "lat_per_vertex" in oracle and "lat_per_vertex" in results["per_input"]["model"][uid]
    assert "lat_per_vertex" not in static and "lat_per_vertex" not in results["per_input"]["offsets"][uid]
    assert 1 <= results["per_input"]["model"][uid]["lat_per_shape"] <= 3
  # The static baseline's vertex error, from the asset read here: mean |v_t - v_0| in frame 0's unit box.
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    cesium = load_sequence(gltf_dir / "CesiumMan.glb", fps=24.0).vertices[:8].astype(np.float64)
  extent = (cesium[0].max(0) - cesium[0].min(0)).max()
  expected = np.linalg.norm(cesium - cesium[:1], axis=-1).mean() / extent
  assert results["per_input"]["static"][uids[0]]["vertex_l2"] == pytest.approx(expected, rel=1e-4)
  # The markdown names its conventions, the command and the machine.
  for text in ("CD-Motion raw", "CD-Motion x100 box", "ActionBench", "python -m blarm_jax.eval run",
               results["date"], "## Mean over 2 inputs", "## Per input", results["machine"]["cpu"]):
    assert text in markdown
  # The exported layout scores to the run's own numbers.
  capsys.readouterr()
  assert main(["score", "--gt", str(export_dir / "gt"), "--pred", str(export_dir / "static"), "--out",
               str(tmp_path / "rescore.json"), "--quick"]) == 0
  rescored = json.loads((tmp_path / "rescore.json").read_text())
  for uid in uids:
    for key in benchmark.SCORE_KEYS:
      assert rescored["per_uid"][uid][key] == pytest.approx(results["per_input"]["static"][uid][key], rel=1e-6)
  assert (export_dir / "inputs" / uids[0] / "video_32.mp4").is_file()


def test_run_errors_are_one_line(tmp_path, capsys):
  assert "no benchmark windows" in _cli_error(["run", "--no-model", "--results-dir", str(tmp_path)], capsys)
  assert "no such file or folder" in _cli_error(["run", "--no-model", "--inputs", str(tmp_path / "nope")], capsys)
  assert "no such model folder" in _cli_error(["run", "--synthetic", "1", "--checkpoint", str(tmp_path / "m")],
                                              capsys)
  assert "--name must be a plain file name" in _cli_error(
      ["run", "--no-model", "--synthetic", "1", "--name", "../x"], capsys)
  assert "--fit-sequential needs --fit" in _cli_error(["run", "--synthetic", "1", "--fit-sequential"], capsys)
  assert "--fit-turns-margin needs --fit" in _cli_error(["run", "--synthetic", "1", "--fit-turns-margin", "0"],
                                                        capsys)
  assert "--fit-restarts needs --fit" in _cli_error(["run", "--synthetic", "1", "--fit-restarts", "1"], capsys)
  assert "--fit-second-start needs --fit" in _cli_error(
      ["run", "--synthetic", "1", "--fit-second-start", "static"], capsys)
  assert "--fit-proxy needs --fit" in _cli_error(["run", "--synthetic", "1", "--fit-proxy", "2500:1200"], capsys)
  assert "--fit-proxy must be MAX:SIZE" in _cli_error(["run", "--synthetic", "1", "--fit", "--fit-proxy", "12"],
                                                      capsys)
  assert "--fit-shading-crease needs --fit" in _cli_error(
      ["run", "--synthetic", "1", "--fit-shading-crease", "10"], capsys)
  assert "--fit-shading-crease must be in [0, 90)" in _cli_error(
      ["run", "--synthetic", "1", "--fit", "--fit-shading-crease", "90"], capsys)
  assert "--fit-steps needs --fit" in _cli_error(["run", "--synthetic", "1", "--fit-steps", "600"], capsys)
  assert "--fit-steps must lie in [0, 100000]" in _cli_error(
      ["run", "--synthetic", "1", "--fit", "--fit-steps", "-1"], capsys)
  assert "--fit-turns-margin must be >= 0" in _cli_error(
      ["run", "--synthetic", "1", "--fit", "--fit-turns-margin", "-1"], capsys)
