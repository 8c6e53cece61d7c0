"""`python -m blarm_jax.demo`: the bundled example, its rendering and the errors it reports, recomputed here from
the shared copy of the asset, an independent render and the files the demo wrote."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys

import infer_testing as it
import numpy as np
import pytest

from blarm_jax import compile_cache, demo, model_io
from blarm_jax.data.sequence import load_sequence
from blarm_jax.io import mesh as mesh_io, video as video_io
from blarm_jax.render import camera as cam, render_sequence


def test_bundled_example_is_the_fox_with_its_credits(gltf_dir):
  with open(demo.EXAMPLE, "rb") as a, open(gltf_dir / "Fox.glb", "rb") as b:
    assert hashlib.sha256(a.read()).digest() == hashlib.sha256(b.read()).digest()
  with open(os.path.join(os.path.dirname(demo.EXAMPLE), "ATTRIBUTION.md")) as f:
    text = f.read()
  for credit in ("PixelMannen", "CC0", "@tomkranis", "CC BY 4.0", "@AsoboStudio", "@scurest"):
    assert credit in text


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
  root = tmp_path_factory.mktemp("demo")
  bundle = it.make_tiny_bundle(str(root / "bundle"))
  out = str(root / "out")
  summary = demo.run_demo(out, checkpoint=bundle, preview_size=48, fit=False, video_size=it.TINY_SIZE,
                          log=lambda s: None)
  return out, summary


def test_demo_reports_errors_against_the_clip(tiny_demo, gltf_dir):
  out, summary = tiny_demo
  truth = load_sequence(gltf_dir / "Fox.glb", clip="Walk", fps=24.0).vertices.astype(np.float64)
  assert summary["num_frames"] == len(truth) == 18  # the whole Walk clip at 24 fps
  diag = np.linalg.norm(np.ptp(truth[0], axis=0))
  with np.load(os.path.join(out, "animation.npz")) as z:
    pred = z["vertices"].astype(np.float64)
  assert pred.shape == truth.shape
  model = 100 * np.mean(np.sqrt(np.sum((pred - truth) ** 2, axis=-1))) / diag
  static = 100 * np.mean(np.sqrt(np.sum((truth[:1] - truth) ** 2, axis=-1))) / diag
  assert summary["model_error_percent"] == pytest.approx(model, rel=1e-6)
  assert summary["static_error_percent"] == pytest.approx(static, rel=1e-6)
  assert 1.0 < static < 20.0  # the clip moves
  with open(os.path.join(out, "report.json")) as f:
    skinned = json.load(f)["outputs"]["skinned_report"]
  assert summary["skinned_topk_error_percent"] == pytest.approx(100 * skinned["topk_max_error"] / diag)
  with open(os.path.join(out, "demo.json")) as f:
    assert json.load(f)["model_error_percent"] == pytest.approx(model, rel=1e-6)
  # The static mesh handed to the inference is the clip's first frame, in the file's coordinates.
  verts, _, extras = mesh_io.load_mesh(os.path.join(out, "input_mesh.glb"))
  np.testing.assert_array_equal(verts, truth[0].astype(np.float32))
  assert extras["texture"].shape == (1024, 1024, 3)


def test_demo_video_is_rendered_like_the_training_windows(tiny_demo, gltf_dir):
  out, summary = tiny_demo
  view = summary["view"]
  assert 0 <= view["azimuth_deg"] < 360 and -10 <= view["elevation_deg"] <= 45
  seq = load_sequence(gltf_dir / "Fox.glb", clip="Walk", fps=24.0).normalized()
  distance = cam.framing_distance(seq.vertices.reshape(-1, 3), view["azimuth_deg"], view["elevation_deg"], 40.0)
  assert view["distance"] == pytest.approx(distance)
  camera = cam.orbit(view["azimuth_deg"], view["elevation_deg"], distance, fov_deg=40.0)
  expected, _ = render_sequence(seq.vertices, seq.faces, camera, width=it.TINY_SIZE, uv=seq.uv, texture=seq.texture)
  frames, fps = video_io.read_video(os.path.join(out, "input.mp4"))
  assert frames.shape == (18, it.TINY_SIZE, it.TINY_SIZE, 3) and fps == pytest.approx(24.0)
  assert np.abs(frames.astype(float) - expected).mean() < 4  # H.264 at crf 18
  assert (expected.min(axis=-1) < 200).mean() > 0.05  # the fox fills part of the frame
  for name in ("animated_skinned.glb", "animated_morph.glb", "mesh_17.glb", "preview.mp4", "viewer.html"):
    assert os.path.isfile(os.path.join(out, name))


def _model_card_demo_errors() -> tuple[float, float, float]:
  """(model alone, fitted, static) mean vertex errors in percent that the README's model card states for the demo."""
  with open(os.path.join(it.REPO, "README.md")) as f:
    text = " ".join(f.read().split())
  match = re.search(r"On the demo \(Fox, \"Walk\", 18 frames, 256 px\) its mean vertex error is ([0-9.]+)% of the "
                    r"bounding-box diagonal alone and ([0-9.]+)% fitted to the video, against ([0-9.]+)% for the "
                    r"static mesh", text)
  assert match, "the README's model card no longer states the demo's errors"
  return float(match.group(1)), float(match.group(2)), float(match.group(3))


@pytest.mark.skipif(not os.path.isfile(os.path.join(model_io.BUNDLED_MODEL, "params.msgpack")),
                    reason="the bundled model is not installed")
def test_demo_with_the_bundled_model_scores_what_the_model_card_says(tmp_path):
  # Run as `make demo` runs it the first time: one CPU device (the fit's floats, and so its figure in the last digit,
  # depend on the number of devices the backend is split into) and an empty compilation cache of its own.
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
  env[compile_cache.ENV] = str(tmp_path / "xla")
  env["PYTHONPATH"] = it.REPO + os.pathsep + env.get("PYTHONPATH", "")
  out = tmp_path / "out"
  proc = subprocess.run([sys.executable, "-m", "blarm_jax.demo", "--out", str(out)], env=env, capture_output=True,
                        text=True, timeout=1200)
  assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
  with open(out / "demo.json") as f:
    summary = json.load(f)
  assert summary["num_frames"] == 18
  model, fitted, static = _model_card_demo_errors()
  # The card rounds to two decimals, as the demo prints them.
  assert round(summary["model_error_percent"], 2) == model
  # The fitted figure depends on the CPU in its second decimal: the code before the fit's second start gave 3.81% on
  # one 2-core machine and 3.97% on another (docs/FITTING.md, which the card cites); the model alone and the static
  # mesh do not.
  assert abs(summary["fitted_error_percent"] - fitted) <= 0.2
  assert summary["fitted_error_percent"] < summary["static_error_percent"]
  assert round(summary["static_error_percent"], 2) == static
  assert np.isfinite(summary["skinned_topk_error_percent"])
