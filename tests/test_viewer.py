"""viewer.html in a real headless Chromium: it loads offline, plays, scrubs in sync with animation.npz, toggles the
weight colours, looks as it did, and says what is missing; `python -m blarm_jax.view` serves it.

The result folder is the demo's kind (the bundled Fox, textured, with a root and four components), written by
`animation.export_all` from a known motion, so the tests know every frame and every bone independently of the page.
"""

from __future__ import annotations

import base64
import gzip
import json
import os
import re
import subprocess
import sys
import urllib.request

import cv2
import numpy as np
import pytest

import browser_testing as bt
from blarm_jax import geometry
from blarm_jax.io import animation, inputs
from blarm_jax.render.preview import component_palette
from blarm_jax.errors import UserError
from blarm_jax.io import viewer

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FOX = os.path.join(REPO, "blarm_jax", "assets", "examples", "Fox.glb")
REFERENCE = os.path.join(REPO, "tests", "fixtures", "viewer", "fox_frame5.png")
NUM_T, NUM_K, FPS, FRAME_SIZE = 12, 4, 12.0, 48
VIEWPORT = (900, 560)
READY = "window.viewerState.ready || window.viewerState.error"


def known_motion(verts_Vx3: np.ndarray) -> animation.Animation:
  """A root that turns and slides, and four components along the long axis that swing about their centroids."""
  lo, hi = verts_Vx3.min(axis=0), verts_Vx3.max(axis=0)
  axis = int(np.argmax(hi - lo))
  along_V = (verts_Vx3[:, axis] - lo[axis]) / (hi[axis] - lo[axis])
  logits = -((along_V[:, None] - (np.arange(NUM_K) + 0.5) / NUM_K) / 0.15) ** 2
  weights = np.exp(logits - logits.max(axis=1, keepdims=True))
  weights = (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)
  centroids_Kx3 = (weights.T @ verts_Vx3) / weights.sum(axis=0)[:, None]
  diagonal = float(np.linalg.norm(hi - lo))

  def turn(angle):  # about +y, glTF's up
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

  def swing(angle):  # about the horizontal axis across the long one
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) if axis != 0 else np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

  rot = np.zeros((NUM_T, NUM_K + 1, 3, 3))
  trans = np.zeros((NUM_T, NUM_K + 1, 3))
  for t in range(NUM_T):
    phase = 2 * np.pi * t / NUM_T
    rot[t, 0] = turn(0.6 * t / NUM_T)
    trans[t, 0] = [0.2 * diagonal * t / NUM_T, 0.0, 0.0]
    for k in range(NUM_K):
      r = swing(0.5 * np.sin(phase + k))
      rot[t, k + 1] = r
      trans[t, k + 1] = centroids_Kx3[k] - r @ centroids_Kx3[k]
  (_, _), (world_rot, world_trans) = geometry.world_from_relative(rot, trans)
  verts = geometry.blend_world(world_rot, world_trans, weights, verts_Vx3.astype(np.float64)).astype(np.float32)
  return animation.Animation(vertices=verts, rotations=rot, translations=trans, weights=weights,
                         window_starts=np.array([0]), window_weights=weights[None], fps=FPS)


def known_frames() -> np.ndarray:
  """Frames that differ everywhere from each other: a gradient, a disc moving across, and fixed noise."""
  rng = np.random.default_rng(7)
  yy, xx = np.mgrid[:FRAME_SIZE, :FRAME_SIZE]
  frames = np.empty((NUM_T, FRAME_SIZE, FRAME_SIZE, 3), np.uint8)
  for t in range(NUM_T):
    image = np.stack([xx * 4, yy * 4, np.full_like(xx, 20 * t)], axis=-1).astype(np.float64)
    disc = (xx - 6 - 3 * t) ** 2 + (yy - FRAME_SIZE / 2) ** 2 < 36
    image[disc] = (250, 200, 40)
    frames[t] = np.clip(image + rng.integers(0, 12, image.shape), 0, 255).astype(np.uint8)
  return frames


def write_result(folder: str, formats: tuple[str, ...], **viewer_kwargs) -> dict:
  mesh = inputs.load_input_mesh(FOX)
  anim = known_motion(mesh.verts)
  frames = known_frames()
  os.makedirs(folder)
  written = animation.export_all(folder, anim, mesh, formats, input_frames=frames, log=lambda line: None)
  if viewer_kwargs:
    viewer.write_viewer(folder, frames, anim.weights, component_palette(NUM_K), fps=FPS, **viewer_kwargs)
  return {"folder": folder, "anim": anim, "frames": frames, "mesh": mesh, "written": written}


@pytest.fixture(scope="module")
def chromium():
  path = bt.find_chromium()
  if path is None:
    pytest.skip("Chromium is not installed (make system-deps installs Debian's chromium)")
  browser = bt.Chromium(path)
  yield browser
  browser.close()


@pytest.fixture(scope="module")
def result(tmp_path_factory):
  return write_result(str(tmp_path_factory.mktemp("viewer") / "fox"), ("skinned", "npz", "viewer"))


@pytest.fixture(scope="module")
def server(result):
  """`python -m blarm_jax.view` on the result folder, on a free port; yields the page's address."""
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
  process = subprocess.Popen([sys.executable, "-m", "blarm_jax.view", result["folder"], "--port", "0"],
                             stdout=subprocess.PIPE, text=True, env=env)
  line = process.stdout.readline()
  match = re.search(r"http://127\.0\.0\.1:\d+/viewer\.html", line)
  assert match, line
  yield match.group(0)
  process.terminate()
  process.wait(timeout=10)


def open_page(chromium, url: str) -> bt.Page:
  page = chromium.page(*VIEWPORT)
  page.goto(url)
  page.wait_for(READY)
  assert page.evaluate("window.viewerState.error") is None
  return page


def canvas_pixels(page: bt.Page, canvas_id: str) -> np.ndarray:
  """The rendered pixels of a canvas, (H, W, 4) uint8, as the page holds them."""
  url = page.evaluate(f"document.getElementById('{canvas_id}').toDataURL('image/png')")
  png = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
  return cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)


def rendered_view(page: bt.Page) -> np.ndarray:
  page.evaluate("window.viewerState.renderNow()")
  return canvas_pixels(page, "view")[..., :3]


def npz_skin_matrices(npz_path: str, k: int) -> np.ndarray:
  """(J, 4, 4): the root's transform and each component's world transform (root o relative) at frame k."""
  with np.load(npz_path) as z:
    rot, trans = z["rotations"][k].astype(np.float64), z["translations"][k].astype(np.float64)
  (root_rot, root_trans), (world_rot, world_trans) = geometry.world_from_relative(rot, trans)
  mats = np.tile(np.eye(4), (rot.shape[0], 1, 1))
  mats[0, :3, :3], mats[0, :3, 3] = root_rot, root_trans
  mats[1:, :3, :3], mats[1:, :3, 3] = world_rot, world_trans
  return mats


def page_skin_matrices(page: bt.Page) -> np.ndarray:
  columns = np.asarray(page.evaluate("window.viewerState.skinMatrices()"), np.float64)
  return np.swapaxes(columns.reshape(-1, 4, 4), -1, -2)  # three.js arrays are column-major


def test_page_loads_offline_under_the_server_and_from_disk(chromium, server, result):
  file_url = "file://" + os.path.join(result["folder"], "viewer.html")
  for url, allowed in ((server, "http://127.0.0.1:"), (file_url, "file://" + result["folder"] + "/")):
    page = open_page(chromium, url)
    assert page.evaluate("window.viewerState.hasRig") and page.evaluate("window.viewerState.numFrames") == NUM_T
    assert page.errors() == []
    requested = page.requested_urls()
    assert requested[0] == url
    outside = [u for u in requested if not u.startswith((allowed, "data:", "blob:"))]
    assert outside == []


def test_play_moves_the_bones(chromium, server):
  page = open_page(chromium, server)
  page.evaluate("document.getElementById('play').click()")
  assert page.evaluate("window.viewerState.playing")
  page.wait_for("window.viewerState.frame >= 2", timeout=20)
  first = page_skin_matrices(page), page.evaluate("window.viewerState.frame")
  page.wait_for(f"window.viewerState.frame != {first[1]}", timeout=20)
  second = page_skin_matrices(page)
  assert np.abs(second - first[0]).max() > 1e-3
  page.evaluate("document.getElementById('play').click()")
  assert not page.evaluate("window.viewerState.playing")


@pytest.mark.parametrize("k", [0, 5, NUM_T - 1])
def test_slider_shows_video_frame_k_and_rig_pose_k(chromium, server, result, k):
  page = open_page(chromium, server)
  page.evaluate(f"(() => {{ const s = document.getElementById('slider'); s.value = '{k}';"
                "s.dispatchEvent(new Event('input')); })()")
  assert page.evaluate("[viewerState.frame, viewerState.videoFrame, viewerState.rigFrame]") == [k, k, k]
  shown = canvas_pixels(page, "video")
  assert shown.shape == (FRAME_SIZE, FRAME_SIZE, 4)
  np.testing.assert_array_equal(shown[..., :3], result["frames"][k])
  expected = npz_skin_matrices(os.path.join(result["folder"], "animation.npz"), k)
  got = page_skin_matrices(page)
  scale = float(np.abs(result["mesh"].verts).max())
  assert got.shape == expected.shape
  np.testing.assert_allclose(got[:, :3, :3], expected[:, :3, :3], atol=2e-5)
  np.testing.assert_allclose(got[:, :3, 3], expected[:, :3, 3], atol=2e-5 * scale)
  assert f"frame {k} /" in page.evaluate("document.getElementById('frame-label').textContent")


def test_weight_colours_change_the_pixels(chromium, server):
  page = open_page(chromium, server)
  textured = rendered_view(page)
  page.evaluate("document.getElementById('toggle-weights').click()")
  painted = rendered_view(page)
  object_px = np.any(textured < 250, axis=-1) | np.any(painted < 250, axis=-1)
  changed = np.any(np.abs(painted.astype(int) - textured) > 30, axis=-1)
  assert object_px.mean() > 0.05
  assert changed[object_px].mean() > 0.5
  # The painted pixels carry the palette's hues (white light keeps a hue), and every component shows.
  def hues(rgb_Nx3):
    return cv2.cvtColor(rgb_Nx3.reshape(-1, 1, 3).astype(np.uint8), cv2.COLOR_RGB2HSV)[:, 0, 0].astype(int) * 2
  palette_hues = hues(component_palette(NUM_K))
  shown = painted[changed & object_px]
  saturated = shown.max(axis=1).astype(int) - shown.min(axis=1) > 40
  gap = np.abs(hues(shown[saturated])[:, None] - palette_hues[None])
  gap = np.minimum(gap, 360 - gap)
  assert np.mean(gap.min(axis=1) < 12) > 0.8  # the rest: triangles across two components blend them
  assert set(np.argmin(gap, axis=1)) == set(range(NUM_K))
  page.evaluate("document.getElementById('toggle-weights').click()")
  np.testing.assert_array_equal(rendered_view(page), textured)


def test_screenshot_matches_the_stored_one(chromium, server):
  page = open_page(chromium, server)
  page.evaluate("viewerState.showFrame(5); viewerState.setToggle('bones', true)")
  shot = rendered_view(page)
  if os.environ.get("BLARM_UPDATE_REFERENCE") or not os.path.exists(REFERENCE):
    os.makedirs(os.path.dirname(REFERENCE), exist_ok=True)
    cv2.imwrite(REFERENCE, cv2.cvtColor(shot, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not os.environ.get("BLARM_UPDATE_REFERENCE"):
      pytest.fail(f"no stored screenshot; wrote {REFERENCE} (check it, then commit it)")
  reference = cv2.cvtColor(cv2.imread(REFERENCE), cv2.COLOR_BGR2RGB)
  assert shot.shape == reference.shape
  diff = np.abs(shot.astype(int) - reference).max(axis=-1)
  assert diff.mean() < 2.0 and np.mean(diff > 40) < 0.01, (diff.mean(), np.mean(diff > 40))


def test_folder_without_the_rig_says_what_is_missing(chromium, tmp_path):
  folder = write_result(str(tmp_path / "no_rig"), ("npz", "viewer"))["folder"]
  assert not os.path.exists(os.path.join(folder, "animated_skinned.glb"))
  page = open_page(chromium, "file://" + os.path.join(folder, "viewer.html"))
  assert page.evaluate("window.viewerState.missing") == ["animated_skinned.glb"]
  message = page.evaluate("document.getElementById('message').innerText")
  assert "animated_skinned.glb is missing" in message and "--formats" in message
  assert not page.evaluate("window.viewerState.hasRig")
  page.evaluate("viewerState.showFrame(3)")  # the video still plays
  np.testing.assert_array_equal(canvas_pixels(page, "video")[..., :3], known_frames()[3])
  assert page.errors() == []


def test_fitted_silhouette_and_iou(chromium, tmp_path):
  frames = known_frames()
  masks = np.zeros(frames.shape[:3], bool)
  for t in range(NUM_T):
    masks[t, 10:20, 5 + 2 * t:15 + 2 * t] = True
  iou = np.linspace(0.5, 0.95, NUM_T)
  folder = write_result(str(tmp_path / "fit"), ("skinned", "viewer"), fit_masks_TxHxW=masks, fit_iou_T=iou)["folder"]
  page = open_page(chromium, "file://" + os.path.join(folder, "viewer.html"))
  page.evaluate("viewerState.showFrame(4)")
  shown = canvas_pixels(page, "video")[..., :3].astype(int)
  moved = np.any(np.abs(shown - frames[4]) > 3, axis=-1)
  np.testing.assert_array_equal(moved, masks[4])
  assert f"{iou[4]:.3f}" in page.evaluate("document.getElementById('iou-label').textContent")
  page.evaluate("viewerState.setToggle('silhouette', false)")
  np.testing.assert_array_equal(canvas_pixels(page, "video")[..., :3], frames[4])
  assert page.errors() == []


def test_write_viewer_rejects_bad_input(tmp_path):
  frames = known_frames()
  with pytest.raises(UserError, match="uint8"):
    viewer.write_viewer(str(tmp_path), frames.astype(np.float32), fps=FPS)
  with pytest.raises(UserError, match="disagree"):
    viewer.write_viewer(str(tmp_path), frames, np.ones((5, 3)), np.zeros((4, 3)), fps=FPS)
  with pytest.raises(UserError, match="must match"):
    viewer.write_viewer(str(tmp_path), frames, fps=FPS, fit_masks_TxHxW=np.zeros((2, 4, 4)), fit_iou_T=[0.5, 0.5])
  assert os.listdir(tmp_path) == []


def test_three_is_vendored_from_the_pinned_package():
  with open(os.path.join(REPO, "package-lock.json")) as f:
    pinned = json.load(f)["packages"]["node_modules/three"]["version"]
  if os.path.isfile(viewer.THREE_ASSET):  # the package's copy (make setup) is of the pinned version
    with gzip.open(viewer.THREE_ASSET) as f:
      assert json.load(f)["version"] == pinned
  if not os.path.isdir(viewer.REPO_THREE):
    pytest.skip("node_modules/three is not installed")
  three = viewer.vendor_three(viewer.REPO_THREE)
  assert three["version"] == pinned and "MIT" in three["license"]
  assert set(viewer.THREE_ENTRIES) <= set(three["modules"])
  for name, source in three["modules"].items():  # every import names a module of the map
    for spec in re.findall(r"""^\s*(?:import|export)[^'"]*?from\s*['"]([^'"]+)['"]""", source, re.M):
      assert spec in three["modules"], (name, spec)


def test_view_cli_errors_are_one_line(tmp_path):
  env = dict(os.environ, PYTHONPATH=REPO)
  for folder in (tmp_path / "absent", tmp_path):
    done = subprocess.run([sys.executable, "-m", "blarm_jax.view", str(folder)], capture_output=True, text=True,
                          env=env, timeout=60)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and done.stderr.startswith("error: ")


def test_a_rig_too_large_to_embed_is_named_not_embedded(result, monkeypatch):
  size = os.path.getsize(os.path.join(result["folder"], "animated_skinned.glb"))
  monkeypatch.setattr(viewer, "MAX_EMBEDDED_BYTES", size - 1)
  data = viewer.viewer_data(result["folder"], result["frames"], None, None, fps=FPS)
  assert data["glb"] is None and [m["file"] for m in data["missing"]] == ["animated_skinned.glb"]
  assert "too large" in data["missing"][0]["why"]
  monkeypatch.setattr(viewer, "MAX_EMBEDDED_BYTES", size)
  data = viewer.viewer_data(result["folder"], result["frames"], None, None, fps=FPS)
  assert data["missing"] == []
  with open(os.path.join(result["folder"], "animated_skinned.glb"), "rb") as f:
    assert base64.b64decode(data["glb"]) == f.read()
