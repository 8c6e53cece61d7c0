"""Inference end to end on a tiny random model: windows, un-normalization, exports, and their readers.

The reference for every predicted frame is the system applied directly (`BLARMSystem.__call__` on all vertices at
once) to the window the module docstring of `blarm_jax.infer` defines; exported files are read back by our glTF
reader, three.js and the Khronos validator.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import cv2
import infer_testing as it
import jax
import numpy as np
import pytest

from blarm_jax import geometry, infer, model_io
from blarm_jax.errors import UserError
from blarm_jax.io import animation, gltf, mesh as mesh_io, video as video_io
from blarm_jax.io.inputs import model_frames, read_input_video
from blarm_jax.render.preview import component_palette
from blarm_jax.runner import Runner, SAMPLE_SEED
from blarm_jax.system import build_system

NODE = shutil.which("node")
TOOLS = os.path.join(it.REPO, "tests", "tools")
MAX_FRAMES = 8
# The key times as the files store them (float32): sampling between keys would blend neighbouring frames.
KEY_TIMES = (np.arange(40) / 24.0).astype(np.float32).astype(np.float64)


def _need_node(package: str) -> None:
  if NODE is None:
    pytest.skip("node is not installed")
  if not os.path.isdir(os.path.join(it.REPO, "node_modules", package)):
    pytest.skip(f"npm package {package} is not installed (make setup)")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
  bundle = it.make_tiny_bundle(str(tmp_path_factory.mktemp("bundle")), max_frames=MAX_FRAMES)
  cfg, params, _ = model_io.load_model(bundle)
  system = build_system(cfg)
  apply = jax.jit(lambda p, *args: system.apply({"params": p}, *args))
  # Small vertex chunks: the Fox's 1728 vertices take 4 skinning calls, the last one padded.
  return {"bundle": bundle, "cfg": cfg, "params": params, "apply": apply,
          "runner": Runner.from_checkpoint(bundle, vertex_chunk=512)}


@pytest.fixture(scope="module")
def fox(gltf_dir):
  return str(gltf_dir / "Fox.glb")


def _reference_window(model, frames_MxSxSx3, canonical_Vx3, faces_Fx3):
  """The system applied to one window, all vertices at once, mapped back to input coordinates: (verts, rot, trans
  as point maps)."""
  center, scale = geometry.unit_box_transform(canonical_Vx3)
  xn = ((canonical_Vx3 - center) * np.float32(scale)).astype(np.float32)
  points, normals, _, _ = mesh_io.sample_surface(xn, faces_Fx3, model["cfg"].num_points, seed=SAMPLE_SEED)
  pred = model["apply"](model["params"], frames_MxSxSx3[None], points[None], normals[None], xn[None],
                        geometry.vertex_normals(xn, faces_Fx3).astype(np.float32)[None])
  verts = np.asarray(pred.vertices[0], np.float64) / scale + center
  return (verts, np.asarray(pred.rotations[0], np.float64), np.asarray(pred.translations[0], np.float64), center,
          scale, np.asarray(pred.weights[0]))


def _model_input(path, size):
  """The video's frames as the model sees them (24 fps videos: no resampling), center-cropped and resized."""
  frames, fps = video_io.read_video(path)
  assert fps == pytest.approx(24.0)
  return video_io.center_square_crop(frames, size)


@pytest.fixture(scope="module")
def run40(model, fox, tmp_path_factory):
  root = tmp_path_factory.mktemp("run40")
  video = str(root / "v40.mp4")
  video_io.write_mp4(video, it.synthetic_frames(40, 48, 64, seed=1), 24.0)
  out = str(root / "out")
  report = infer.run(fox, video, out, runner=model["runner"], preview_size=48, fit=False, log=lambda s: None)
  with np.load(os.path.join(out, "animation.npz")) as z:
    npz = {k: z[k] for k in z.files}
  return {"out": out, "video": video, "report": report, "npz": npz}


def test_forty_frames_follow_the_windows_of_the_model(model, run40, fox):
  """40 frames in, 40 out; each window equals the system run on the mesh predicted at its first frame."""
  npz = run40["npz"]
  verts_in, faces, _ = mesh_io.load_mesh(fox)
  assert npz["vertices"].shape == (40, len(verts_in), 3)
  assert npz["window_starts"].tolist() == [0, 7, 14, 21, 28, 35]
  assert run40["report"]["outputs"]["frames"]["count"] == 40
  assert run40["report"]["input_size"] == [64, 48] and run40["report"]["input_fps"] == pytest.approx(24.0)
  assert run40["report"]["masks"] is None  # no masks given, none found without the fit
  assert sorted(f for f in os.listdir(run40["out"]) if f.startswith("mesh_")) == [f"mesh_{i:02d}.glb"
                                                                                  for i in range(40)]
  frames = _model_input(run40["video"], model["cfg"].image_size)
  assert len(frames) == 40
  diag = np.linalg.norm(np.ptp(verts_in, axis=0))
  for w, start in enumerate(npz["window_starts"]):
    clip = frames[start:start + MAX_FRAMES]
    valid = len(clip)
    clip = np.concatenate([clip, np.repeat(clip[-1:], MAX_FRAMES - valid, axis=0)])
    canonical = verts_in if w == 0 else npz["vertices"][start]
    ref, _, _, _, _, ref_weights = _reference_window(model, clip, canonical, faces)
    first = 0 if w == 0 else 1
    got = npz["vertices"][start + first:start + valid]
    np.testing.assert_allclose(got, ref[first:valid], atol=2e-5 * diag * (1 + w))
    np.testing.assert_allclose(npz["window_weights"][w], ref_weights, atol=1e-5)
  np.testing.assert_array_equal(npz["weights"], npz["window_weights"][0])
  # The model's output differs from the static mesh (the test would pass trivially otherwise).
  assert np.abs(npz["vertices"] - verts_in).max() > 0.05 * diag


def test_transforms_are_the_model_transforms_in_input_coordinates(model, run40, fox):
  """Window 0: the stored transforms move points as the model's transforms do in its frame, seen through the
  normalization; blending them (paper's root-relative equation) gives the stored vertices. Later windows: the
  stored transforms are the window's transforms composed onto those of its first frame (world bones)."""
  npz = run40["npz"]
  verts_in, faces, _ = mesh_io.load_mesh(fox)
  frames = _model_input(run40["video"], model["cfg"].image_size)
  rng = np.random.default_rng(0)
  probe = rng.normal(size=(5, 3)) + verts_in.mean(axis=0)

  def apply(rot, trans, x):
    return np.einsum("...ij,nj->...ni", rot, x) + trans[..., None, :]

  def world(rot_TxJ, trans_TxJ, x):  # component i >= 1 moved by root o rel_i, as in the paper's equation
    rel = apply(rot_TxJ[:, 1:], trans_TxJ[:, 1:], x)
    return np.einsum("tij,tknj->tkni", rot_TxJ[:, 0], rel) + trans_TxJ[:, 0, None, None]

  _, rot_n, trans_n, center, scale, _ = _reference_window(model, frames[:MAX_FRAMES], verts_in, faces)
  moved_n = apply(rot_n, trans_n, (probe - center) * scale)  # (M, J, 5, 3) in the model's frame
  np.testing.assert_allclose(apply(npz["rotations"][:MAX_FRAMES], npz["translations"][:MAX_FRAMES], probe),
                             moved_n / scale + center, atol=1e-4)
  # Root-relative blend in float64 numpy: x' = R0 (sum_i w_i (R_i x + t_i)) + t0.
  rot, trans, w = npz["rotations"].astype(np.float64), npz["translations"].astype(np.float64), npz["weights"]
  rel = np.einsum("tkij,vj->tkvi", rot[:MAX_FRAMES, 1:], verts_in) + trans[:MAX_FRAMES, 1:, None]
  blended = np.einsum("vk,tkvi->tvi", w, rel)
  blended = np.einsum("tij,tvj->tvi", rot[:MAX_FRAMES, 0], blended) + trans[:MAX_FRAMES, 0, None]
  np.testing.assert_allclose(blended, npz["vertices"][:MAX_FRAMES], atol=1e-4)
  # Window 1 starts at frame 7: its own transforms (relative to the mesh at frame 7) after those of frame 7.
  start = 7
  _, rot_n, trans_n, center, scale, _ = _reference_window(model, frames[start:start + MAX_FRAMES],
                                                       npz["vertices"][start], faces)
  at_start = world(rot[start:start + 1], trans[start:start + 1], probe)[0]  # (K, 5, 3)
  window = np.stack([world(rot_n, trans_n, (at_start[k] - center) * scale)[:, k] for k in range(len(at_start))],
                    axis=1) / scale + center
  np.testing.assert_allclose(world(rot[start + 1:start + MAX_FRAMES], trans[start + 1:start + MAX_FRAMES], probe),
                             window[1:], rtol=1e-5, atol=1e-4)


def _validate(*paths):
  _need_node("gltf-validator")
  out = subprocess.run([NODE, os.path.join(TOOLS, "gltf_validate.mjs"), *paths], check=True, capture_output=True,
                       text=True, cwd=it.REPO, timeout=120)
  return json.loads(out.stdout)


def test_exported_glbs_pass_the_validator(run40):
  paths = [os.path.join(run40["out"], n) for n in ("animated_skinned.glb", "animated_morph.glb", "mesh_00.glb")]
  for report in _validate(*paths):
    assert report["numErrors"] == 0, report


def test_skinned_glb_matches_the_npz_in_our_reader_and_three_js(run40, fox, tmp_path):
  npz, out = run40["npz"], run40["out"]
  skinned = run40["report"]["outputs"]["skinned_report"]
  path = os.path.join(out, "animated_skinned.glb")
  times = KEY_TIMES
  diag = skinned["bbox_diagonal"]
  bound = skinned["max_error_bound"] + 1e-5 * diag
  ours = gltf.read_gltf(path, times=times).vertices_TxVx3
  err = np.linalg.norm(ours - npz["vertices"], axis=-1)
  assert err.max() <= bound
  # Within the first window the rig reproduces the model up to its top-k truncation alone.
  assert err[:MAX_FRAMES].max() <= skinned["topk_max_error"] + 1e-5 * diag
  # Later, its bones fit the predictions at least as well as blending the stored (composed) transforms with the
  # stored weights (root-relative blend in numpy), and better overall: they are refitted where that helps.
  verts_in, _, _ = mesh_io.load_mesh(fox)
  rot, trans = npz["rotations"].astype(np.float64), npz["translations"].astype(np.float64)
  rel = np.einsum("tkij,vj->tkvi", rot[:, 1:], verts_in) + trans[:, 1:, None]
  composed = np.einsum("tij,tvj->tvi", rot[:, 0], np.einsum("vk,tkvi->tvi", npz["weights"], rel)) + trans[:, 0, None]
  composed_err = np.linalg.norm(composed - npz["vertices"], axis=-1).max(axis=1)
  assert np.all(err.max(axis=1) <= composed_err + skinned["topk_max_error"] + 1e-5 * diag)
  assert err.max() < 0.9 * composed_err.max()
  # The bound is not vacuous: the animation moves far more than it.
  assert np.linalg.norm(npz["vertices"] - npz["vertices"][:1], axis=-1).max() > 20 * bound
  _need_node("three")
  three_json = str(tmp_path / "three.json")
  subprocess.run([NODE, os.path.join(TOOLS, "threejs_skinned.mjs"), path, json.dumps(times.tolist()), three_json],
                 check=True, capture_output=True, text=True, cwd=it.REPO, timeout=120)
  with open(three_json) as f:
    meshes = json.load(f)["meshes"]
  three = np.asarray(meshes[0]["frames"], np.float64).reshape(40, -1, 3)
  assert np.linalg.norm(three - npz["vertices"], axis=-1).max() <= bound


def test_morph_and_frame_meshes_hold_the_predicted_vertices_and_the_texture(run40, fox):
  npz, out = run40["npz"], run40["out"]
  source = gltf.read_gltf(fox, max_frames=1)
  morph = gltf.read_gltf(os.path.join(out, "animated_morph.glb"), times=KEY_TIMES)
  # Morph targets are float32 deltas from frame 0: exact up to two float32 roundings of the coordinates.
  np.testing.assert_allclose(morph.vertices_TxVx3, npz["vertices"], atol=4e-7 * np.abs(npz["vertices"]).max())
  for t in (0, 17, 39):
    frame = gltf.read_gltf(os.path.join(out, f"mesh_{t:02d}.glb"), max_frames=1)
    np.testing.assert_array_equal(frame.vertices_TxVx3[0], npz["vertices"][t])
  for baked in (morph, gltf.read_gltf(os.path.join(out, "animated_skinned.glb"), max_frames=1)):
    np.testing.assert_array_equal(baked.faces_Fx3, source.faces_Fx3)
    np.testing.assert_array_equal(baked.uv, source.uv)
    np.testing.assert_array_equal(baked.texture, source.texture)


def test_preview_shows_input_animation_and_components(run40, model):
  frames, fps = video_io.read_video(os.path.join(run40["out"], "preview.mp4"))
  assert frames.shape == (40, 48, 144, 3) and fps == pytest.approx(24.0)
  # Left panel: the model's input frames (upscaled), up to compression.
  inputs = _model_input(run40["video"], model["cfg"].image_size)
  expected = np.stack([cv2.resize(f, (48, 48), interpolation=cv2.INTER_NEAREST) for f in inputs])
  assert np.abs(frames[:, :, :48].astype(float) - expected).mean() < 6
  # Right panel: the palette colors (shaded) of the dominant components, each in proportion to its vertices.
  right = frames[:, :, 96:].reshape(-1, 3).astype(float)
  drawn = right[right.min(axis=1) < 200]
  assert len(drawn) > 0.005 * len(right)  # the random model moves the mesh around: the camera frames it all
  dominant = np.bincount(np.argmax(run40["npz"]["weights"], axis=1), minlength=3)
  palette = component_palette(3).astype(float)
  unit = lambda c: c / np.linalg.norm(c, axis=-1, keepdims=True)
  nearest = np.argmax(unit(drawn) @ unit(palette).T, axis=1)
  seen = np.bincount(nearest, minlength=3) / len(drawn)
  for k in range(3):
    if dominant[k] > 0.2 * dominant.sum():
      assert seen[k] > 0.05, (dominant, seen)
    if dominant[k] == 0:
      assert seen[k] < 0.02, (dominant, seen)


def _run_small(model, mesh_path, video, out, **kwargs):
  infer.run(mesh_path, video, out, runner=model["runner"], formats=("npz", "morph", "frames"), fit=False,
            log=lambda s: None, **kwargs)
  with np.load(os.path.join(out, "animation.npz")) as z:
    return {k: z[k] for k in z.files}


def test_short_video_at_another_rate_is_resampled_padded_and_repeatable(model, fox, tmp_path):
  """10 frames at 48 fps -> 5 frames at the model's 24 fps -> one padded window; a rerun gives the same files."""
  video = str(tmp_path / "v.mp4")
  video_io.write_mp4(video, it.synthetic_frames(10, 40, 40, seed=2), 48.0)
  a = _run_small(model, fox, video, str(tmp_path / "a"))
  b = _run_small(model, fox, video, str(tmp_path / "b"))
  assert a["vertices"].shape[0] == 5
  for key in a:
    np.testing.assert_array_equal(a[key], b[key])
  for name in ("animated_morph.glb", "mesh_04.glb"):
    with open(tmp_path / "a" / name, "rb") as fa, open(tmp_path / "b" / name, "rb") as fb:
      assert fa.read() == fb.read()
  frames, _ = video_io.read_video(video)
  clip = video_io.center_square_crop(frames[::2], model["cfg"].image_size)
  assert len(clip) == 5
  clip = np.concatenate([clip, np.repeat(clip[-1:], MAX_FRAMES - 5, axis=0)])
  verts_in, faces, _ = mesh_io.load_mesh(fox)
  ref, _, _, _, _, _ = _reference_window(model, clip, verts_in, faces)
  np.testing.assert_allclose(a["vertices"], ref[:5], atol=2e-5 * np.linalg.norm(np.ptp(verts_in, axis=0)))


def test_a_similar_mesh_gives_similar_outputs(model, tmp_path):
  """Mesh a x + b (same video) -> vertices a v + b, same rotations, translations a t + b - R b (12 frames: two
  windows)."""
  verts, faces = it.box_mesh()
  a, b = 3.7, np.array([-2.0, 5.0, 0.5])
  it.write_obj(str(tmp_path / "m.obj"), verts, faces)
  it.write_obj(str(tmp_path / "m2.obj"), verts * a + b, faces)
  video = str(tmp_path / "v.mp4")
  video_io.write_mp4(video, it.synthetic_frames(12, 40, 40, seed=3), 24.0)
  one = _run_small(model, str(tmp_path / "m.obj"), video, str(tmp_path / "o1"))
  two = _run_small(model, str(tmp_path / "m2.obj"), video, str(tmp_path / "o2"))
  assert one["vertices"].shape[0] == 12 and one["window_starts"].tolist() == [0, 7]
  assert np.abs(one["vertices"] - verts).max() > 0.05
  np.testing.assert_allclose(two["vertices"], a * one["vertices"] + b, atol=2e-4 * a)
  np.testing.assert_allclose(two["rotations"], one["rotations"], atol=2e-4)
  expected = a * one["translations"] + b - np.einsum("tjab,b->tja", one["rotations"], b)
  np.testing.assert_allclose(two["translations"], expected, atol=3e-4 * a)
  np.testing.assert_allclose(two["weights"], one["weights"], atol=1e-4)


def test_masked_frames_are_cropped_to_the_object_on_white(tmp_path):
  """An RGBA frame folder: the square crop centers the object (the alpha's box) and whitens the background."""
  frames = np.zeros((3, 60, 90, 4), np.uint8)
  frames[..., :3] = 30  # a dark background that must not survive
  frames[:, 20:40, 55:75] = (200, 40, 40, 255)  # the object, off center
  folder = tmp_path / "frames"
  folder.mkdir()
  for i, f in enumerate(frames):
    cv2.imwrite(str(folder / f"f_{i}.png"), cv2.cvtColor(f, cv2.COLOR_RGBA2BGRA))
  video = read_input_video(str(folder))
  out = model_frames(video, 32)
  assert out.shape == (3, 32, 32, 3)
  red = (out[..., 0] > 150) & (out[..., 1] < 100)
  assert np.all(red == red[0])  # one box for all frames
  red = red[0]
  rows, cols = np.flatnonzero(red.any(axis=1)), np.flatnonzero(red.any(axis=0))
  # 20 px object + 10% margin each side = 24 px square -> the object spans 20/24 of the crop, centered.
  assert abs(rows.mean() - 15.5) <= 1 and abs(cols.mean() - 15.5) <= 1
  assert 24 <= len(rows) <= 28
  assert np.all(out.max(axis=-1) > 150)  # no dark background pixel survives: it became white
  assert np.all(out[:, 0] == 255) and np.all(out[:, -1] == 255)


class _ModelInput(Exception):
  """Raised by `_StopAtTheModel` with the frames the model was given."""


class _StopAtTheModel:
  """The runner, stopped where the command hands it the video."""

  def __init__(self, runner):
    self.runner = runner

  def __getattr__(self, name):
    return getattr(self.runner, name)

  def predict(self, frames, *args, **kwargs):
    raise _ModelInput(frames)


@pytest.mark.parametrize("framed, fit", [(False, True), (False, False), (True, True)])
def test_with_the_fit_an_object_the_centered_square_does_not_frame_is_cropped_around(model, tmp_path, framed, fit):
  """A video with no masks. With the fit, an object small in the frame's centered square is cropped around from
  the masks the fit finds (as given masks are: the object's box plus 10% a side, the background white); one that
  square frames as the training renders do (holding it, at least half its side) and a video without the fit give
  the model the centered square."""
  frames = np.full((3, 60, 90, 3), 60, np.uint8)  # a plain dark background
  if framed:
    frames[:, 10:50, 25:65] = (200, 40, 40)  # 40 px, inside the centered square (columns 15-74)
  else:
    frames[:, 20:40, 55:75] = (200, 40, 40)  # 20 px, off center
  video = tmp_path / "frames"  # lossless: an mp4's chroma would widen the object by a pixel
  video.mkdir()
  for i, f in enumerate(frames):
    cv2.imwrite(str(video / f"f_{i}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
  verts, faces = it.box_mesh()
  mesh = str(tmp_path / "box.obj")
  it.write_obj(mesh, verts, faces)
  with pytest.raises(_ModelInput) as seen:
    infer.run(mesh, str(video), str(tmp_path / "out"), runner=_StopAtTheModel(model["runner"]), fit=fit,
              log=lambda _: None)
  out = np.asarray(seen.value.args[0])
  assert out.shape == (3, 32, 32, 3)
  red = (out[..., 0] > 150) & (out[..., 1] < 100)
  rows, cols = np.flatnonzero(red[0].any(axis=1)), np.flatnonzero(red[0].any(axis=0))
  if fit and not framed:
    # 20 px object + 10% margin each side = 24 px square: the object spans 20/24 of the crop, centered.
    assert abs(rows.mean() - 15.5) <= 1 and abs(cols.mean() - 15.5) <= 1 and 25 <= len(rows) <= 28
    assert np.all(out[:, 0] == 255) and np.all(out[:, -1] == 255)  # the dark background became white
  else:
    # The centered 60 px square (columns 15-74), the background as it was: the object centred on column 64.5
    # (framed: 44.5) spans 20/60 (40/60) of its side.
    centre, span = (44.5, 40) if framed else (64.5, 20)
    assert abs(cols.mean() - ((centre - 15 + 0.5) * 32 / 60 - 0.5)) <= 1
    assert abs(len(rows) - span * 32 / 60) <= 1.5
    assert np.all(out[:, 0].max(axis=-1) < 100)


def test_a_clean_plate_finds_the_object_over_clutter_for_the_model(model, tmp_path):
  """`--background`: over rectangles that no border colour model describes, the object found where the frames
  differ from the plate frames the model's input as given masks do (its box plus 10% a side, on white), with the
  fit or without."""
  rng = np.random.default_rng(2)
  plate = np.full((60, 90, 3), 90, np.uint8)
  for _ in range(40):  # no red in them
    top, left = rng.integers(-10, 60), rng.integers(-10, 90)
    plate[max(top, 0):top + rng.integers(8, 30), max(left, 0):left + rng.integers(8, 30)] = (
        rng.integers(0, 90), *rng.integers(100, 256, 2))
  frames = np.repeat(plate[None], 3, axis=0)
  frames[:, 20:40, 55:75] = (200, 40, 40)  # 20 px, off center
  video = tmp_path / "frames"
  video.mkdir()
  for i, f in enumerate(frames):
    cv2.imwrite(str(video / f"f_{i}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
  cv2.imwrite(str(tmp_path / "plate.png"), cv2.cvtColor(plate, cv2.COLOR_RGB2BGR))
  verts, faces = it.box_mesh()
  mesh = it.write_obj(str(tmp_path / "box.obj"), verts, faces)
  with pytest.raises(UserError, match="not plain enough"):  # without the plate
    infer.run(mesh, str(video), str(tmp_path / "out"), runner=_StopAtTheModel(model["runner"]), log=lambda _: None)
  with pytest.raises(_ModelInput) as seen:
    infer.run(mesh, str(video), str(tmp_path / "out"), runner=_StopAtTheModel(model["runner"]), fit=False,
              background=str(tmp_path / "plate.png"), log=lambda _: None)
  out = np.asarray(seen.value.args[0])
  red = (out[..., 0] > 150) & (out[..., 1] < 100)
  rows, cols = np.flatnonzero(red[0].any(axis=1)), np.flatnonzero(red[0].any(axis=0))
  assert abs(rows.mean() - 15.5) <= 1 and abs(cols.mean() - 15.5) <= 1 and 25 <= len(rows) <= 28
  near = np.stack([cv2.dilate(r.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for r in red])
  assert np.all(out[~near] == 255)  # the clutter became white (the object's resized edge aside)


def test_replacing_an_output_folder_happens_only_after_success(model, tmp_path, monkeypatch):
  verts, faces = it.box_mesh()
  mesh_path = it.write_obj(str(tmp_path / "m.obj"), verts, faces)
  video = str(tmp_path / "v.mp4")
  video_io.write_mp4(video, it.synthetic_frames(3, 32, 32), 24.0)
  out = tmp_path / "out"
  out.mkdir()
  (out / "old.txt").write_text("keep me")
  def broken(*args, **kwargs):
    raise RuntimeError("disk full")
  monkeypatch.setattr(animation, "render_preview", broken)
  with pytest.raises(RuntimeError):
    infer.run(mesh_path, video, str(out), runner=model["runner"], formats=("npz", "preview"), fit=False,
              overwrite=True, log=lambda s: None)
  assert sorted(os.listdir(tmp_path)) == ["m.obj", "out", "v.mp4"]
  assert os.listdir(out) == ["old.txt"]
  monkeypatch.undo()
  infer.run(mesh_path, video, str(out), runner=model["runner"], formats=("npz",), overwrite=True, fit=False,
            log=lambda s: None)
  assert sorted(os.listdir(out)) == ["animation.npz", "report.json"]
  assert sorted(os.listdir(tmp_path)) == ["m.obj", "out", "v.mp4"]
