"""The camera band of a model's training renders: recorded in its bundle, used by the demo and the benchmark."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from blarm_jax import demo, model_io
from blarm_jax.data import prepare, synthetic
from blarm_jax.eval import benchmark
from blarm_jax.render import camera as cam


def test_training_views_reads_the_bundle_entry_and_falls_back_to_the_defaults():
  assert model_io.training_views({}) == model_io.DEFAULT_VIEWS
  views = model_io.training_views({"views": {"azimuth_deg": [-45, 45], "elevation_deg": [0.0, 30.0]}})
  assert views == {"azimuth_deg": (-45.0, 45.0), "elevation_deg": (0.0, 30.0)}
  # A malformed band is ignored, band by band.
  views = model_io.training_views({"views": {"azimuth_deg": [50, 10], "elevation_deg": [5, 6]}})
  assert views == {"azimuth_deg": (0.0, 360.0), "elevation_deg": (5.0, 6.0)}
  assert model_io.training_views({"views": {"azimuth_deg": ["a", 1]}}) == model_io.DEFAULT_VIEWS


def test_views_of_a_prepared_dataset(tmp_path):
  cfg = prepare.PrepareConfig(azimuth_min=-30.0, azimuth_max=60.0, elevation_min=5.0, elevation_max=25.0)
  prepare.write_manifest(str(tmp_path), cfg)
  assert model_io.views_of_dataset(str(tmp_path)) == {"azimuth_deg": (-30.0, 60.0), "elevation_deg": (5.0, 25.0)}
  # A manifest written before the azimuth band existed: all around.
  with open(tmp_path / "manifest.json") as f:
    manifest = json.load(f)
  for key in ("azimuth_min", "azimuth_max"):
    del manifest["config"][key]
  with open(tmp_path / "manifest.json", "w") as f:
    json.dump(manifest, f)
  assert model_io.views_of_dataset(str(tmp_path))["azimuth_deg"] == (0.0, 360.0)
  assert model_io.views_of_dataset(str(tmp_path / "missing")) is None


def test_demo_view_is_drawn_inside_the_band():
  views = {"azimuth_deg": (-45.0, 45.0), "elevation_deg": (0.0, 30.0)}
  draws = np.array([demo.demo_view(seed, views) for seed in range(200)])
  assert (draws[:, 0] >= -45).all() and (draws[:, 0] <= 45).all() and draws[:, 0].std() > 15
  assert (draws[:, 1] >= 0).all() and (draws[:, 1] <= 30).all()
  # The default band reproduces the draws of the training renders' default band.
  rng = np.random.default_rng(7)
  assert demo.demo_view(7) == (pytest.approx(rng.uniform(0.0, 360.0)), pytest.approx(rng.uniform(-10.0, 45.0)))


@pytest.mark.parametrize("azimuth", [20.0, 200.0])
def test_benchmark_renders_from_the_given_band(azimuth):
  """A one-value band fixes the camera: the object's vertices, projected through it, land on the rendered object."""
  from blarm_jax.render.renderer import Renderer

  seq = synthetic.generate(31, num_frames=4, fps=24.0)
  win = benchmark.Window(uid="s31", source="synthetic", clip=None, start=0, sequence=seq)
  views = {"azimuth_deg": (azimuth, azimuth), "elevation_deg": (15.0, 15.0)}
  frames = benchmark.render_window(win, 64, 0, Renderer(64, 64), views)
  foreground = (frames != 255).any(axis=-1)
  verts = seq.normalized().vertices.astype(np.float64)

  def hits(az):
    distance = cam.framing_distance(verts.reshape(-1, 3), az, 15.0, prepare.PrepareConfig().fov_deg)
    camera = cam.orbit(az, 15.0, distance, fov_deg=prepare.PrepareConfig().fov_deg)
    out = []
    for t in range(4):
      pixels, _ = camera.project(verts[t], 64, 64)
      cols, rows = np.clip(np.floor(pixels).astype(int), 0, 63).T
      out.append(foreground[t, rows, cols])
    return float(np.mean(out))

  assert hits(azimuth) > 0.97
  assert hits(azimuth + 90.0) < 0.9


def test_views_of_several_folders_are_the_band_that_holds_them_all(tmp_path):
  for name, az, el in (("a", (-30.0, 20.0), (5.0, 25.0)), ("b", (-10.0, 45.0), (0.0, 10.0))):
    os.makedirs(tmp_path / name)
    prepare.write_manifest(str(tmp_path / name), prepare.PrepareConfig(
        azimuth_min=az[0], azimuth_max=az[1], elevation_min=el[0], elevation_max=el[1]))
  assert model_io.views_of_dataset(f"{tmp_path / 'a'},{tmp_path / 'b'}") == {
      "azimuth_deg": (-30.0, 45.0), "elevation_deg": (0.0, 25.0)}
  assert model_io.views_of_dataset(f"{tmp_path / 'a'},{tmp_path / 'missing'}") is None
