"""`infer.run` with the fit on the Fox (a triangle soup: 1,728 vertices at 290 positions): copies of a position
stay together in every frame of every export, read back by the glTF importer (checked against three.js
elsewhere) and trimesh; the report and the arrays hold the camera and the silhouettes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import infer_testing as it
from blarm_jax import infer
from blarm_jax.data.sequence import load_sequence
from blarm_jax.io import gltf, mesh as mesh_io, video as video_io
from blarm_jax.io.export import write_morph_glb
from blarm_jax.render import camera as cam
from blarm_jax.render import render_sequence
from blarm_jax.render.face_ids import render_face_ids

NUM_FRAMES = 6
SIZE = 128


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, gltf_dir):
  root = tmp_path_factory.mktemp("fit_infer")
  seq = load_sequence(gltf_dir / "Fox.glb", clip="Walk", fps=24.0).window(0, NUM_FRAMES)
  norm = seq.normalized()
  view = cam.orbit(60.0, 15.0, cam.framing_distance(norm.vertices.reshape(-1, 3), 60.0, 15.0, 40.0), fov_deg=40.0)
  frames, coverage = render_sequence(norm.vertices, norm.faces, view, width=SIZE, uv=norm.uv, texture=norm.texture)
  video = str(root / "fox.mp4")
  video_io.write_mp4(video, np.asarray(frames), 24.0)
  mesh = str(root / "fox.glb")
  write_morph_glb(mesh, seq.vertices[:1], seq.faces, 24.0, uv=seq.uv, texture=seq.texture)
  out = str(root / "out")
  report = infer.run(mesh, video, out, checkpoint=it.make_tiny_bundle(str(root / "bundle")), fit_steps=10,
                     formats=("skinned", "morph", "frames", "npz"), log=lambda s: None)
  return {"out": out, "report": report, "rest": seq.vertices[0].astype(np.float64), "faces": seq.faces,
          "truth_masks": np.asarray(coverage) > 0.5}


def _copy_groups(rest_Vx3: np.ndarray) -> list[np.ndarray]:
  _, inverse, counts = np.unique(rest_Vx3, axis=0, return_inverse=True, return_counts=True)
  inverse = inverse.reshape(-1)
  return [np.nonzero(inverse == g)[0] for g in np.nonzero(counts > 1)[0]]


def _max_copy_spread(verts_TxVx3: np.ndarray, groups: list[np.ndarray]) -> float:
  return max(float(np.abs(verts_TxVx3[:, g] - verts_TxVx3[:, g[:1]]).max()) for g in groups)


def test_coincident_vertices_stay_coincident_in_every_export(fitted):
  out, rest = fitted["out"], fitted["rest"]
  groups = _copy_groups(rest)
  assert len(groups) > 200  # the Fox is a triangle soup
  diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
  with np.load(os.path.join(out, "animation.npz")) as z:
    npz_verts, weights = z["vertices"].astype(np.float64), z["weights"]
  assert npz_verts.shape == (NUM_FRAMES, len(rest), 3)
  assert max(float(np.abs(weights[g] - weights[g[:1]]).max()) for g in groups) == 0.0
  assert _max_copy_spread(npz_verts, groups) <= 1e-6 * diag
  times = np.arange(NUM_FRAMES) / 24.0
  for name in ("animated_morph.glb", "animated_skinned.glb"):
    read = gltf.read_gltf(os.path.join(out, name), times=times).vertices_TxVx3.astype(np.float64)
    assert read.shape == npz_verts.shape
    assert _max_copy_spread(read, groups) <= 1e-5 * diag, name
  frames = np.stack([mesh_io.load_mesh(os.path.join(out, f"mesh_{t:02d}.glb"))[0] for t in range(NUM_FRAMES)])
  assert _max_copy_spread(frames.astype(np.float64), groups) <= 1e-5 * diag


def test_the_report_and_arrays_hold_the_camera_and_the_silhouettes(fitted):
  out, report = fitted["out"], fitted["report"]
  fit = report["fit"]
  assert fit["camera_source"] == "estimated" and fit["choice"] in ("static", "model", "rigid", "fitted",
                                                                   "fitted_from_static")
  assert len(fit["iou_model"]) == len(fit["iou_fitted"]) == NUM_FRAMES
  assert min(fit["iou_fitted"]) > 0.5  # the fit's result lies on the object it was fitted to
  with open(os.path.join(out, "report.json")) as f:
    assert json.load(f)["fit"]["choice"] == fit["choice"]
  with np.load(os.path.join(out, "animation.npz")) as z:
    assert z["camera_size"].tolist() == [SIZE, SIZE] and z["model_vertices"].shape == z["vertices"].shape
    camera = cam.Camera(z["camera_world_to_camera"].astype(np.float64), fov_deg=float(z["camera_fov_y_deg"]),
                        near=0.1, far=1e5)  # the Fox is some hundred units across
    # The exported vertices, drawn by the exported camera (both in the mesh's coordinates), against the render's
    # own coverage: the IoU the fit reports (against the masks it found in the video) is what they show.
    face, _ = render_face_ids(z["vertices"], fitted["faces"], camera, SIZE, SIZE)
    truth = fitted["truth_masks"]
    iou = (face >= 0) & truth
    iou = iou.reshape(NUM_FRAMES, -1).sum(1) / ((face >= 0) | truth).reshape(NUM_FRAMES, -1).sum(1)
    np.testing.assert_allclose(z["fit_iou"], iou, atol=0.05)
    # The choice and the fit's final losses: the kept candidate has the lowest total image terms (the stage's rule
    # with no margin), and the arrays hold what report.json says of every candidate and articulation.
    names, terms = z["fit_candidates"].tolist(), z["fit_image_terms"]
    assert str(z["fit_choice"]) == fit["choice"] == names[int(np.argmin(terms[:, -1]))]
    assert z["fit_image_term_names"][-1] == "total" and set(names) == set(fit["costs"])
    for name, row in zip(names, terms):
      np.testing.assert_allclose(row[:-1].sum(), row[-1], rtol=1e-5)
      np.testing.assert_allclose(row, [fit["costs"][name][t] for t in z["fit_image_term_names"]], atol=1e-3)
    assert set(z["fit_articulations"].tolist()) == set(fit["losses"]) and len(fit["losses"]) >= 2
    for name, row in zip(z["fit_articulations"], z["fit_losses"]):
      assert np.all(np.isfinite(row))
      np.testing.assert_allclose(row, [fit["losses"][name]["final"][t] for t in z["fit_loss_names"]], rtol=1e-6)
