"""`viewer.html`: a page beside the results that plays the input video and the animated rig side by side.

The page is one self-contained file that works opened from disk (file://) and served (`python -m blarm_jax.view`),
with no network. Browsers refuse to read local files and to load ES modules from file:// pages, so everything it
needs is inside it:
- three.js (the npm package the project pins), as a gzip-compressed JSON map of module sources. At run time a
  small classic script unzips it (DecompressionStream), makes each module a blob: URL, installs an import map
  naming them and imports the page's own module (`assets/viewer/viewer.js`).
- the data, as JSON in a <script> element: `animated_skinned.glb` (base64), the input frames (PNG data URLs, frame
  k beside the rig's key k), one colour per vertex for its dominant component (the preview's palette), and, where
  the fitting stage ran, its silhouettes and per-frame IoU.

three.js is copied from `node_modules/three` into the package (`THREE_ASSET`) by `make setup`
(`python -m blarm_jax.io.viewer NODE_MODULES/three`); a checkout whose `node_modules` holds three works without
that step.
"""

from __future__ import annotations

import argparse
import base64
from collections.abc import Sequence
import gzip
import html
import json
import os
import re
import sys
from typing import Any

import cv2
import numpy as np

from blarm_jax.errors import UserError, run_cli
from blarm_jax.io import atomic

VIEWER_NAME = "viewer.html"
SKINNED_NAME = "animated_skinned.glb"
ASSET_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "viewer")
THREE_ASSET = os.path.join(ASSET_DIR, "three.modules.json.gz")
REPO_THREE = os.path.normpath(os.path.join(ASSET_DIR, os.pardir, os.pardir, os.pardir, "node_modules", "three"))
# The modules the page imports, by the names it imports them under, and their files in the three package.
THREE_ENTRIES = {
    "three": "build/three.module.js",
    "three/addons/loaders/GLTFLoader.js": "examples/jsm/loaders/GLTFLoader.js",
    "three/addons/controls/OrbitControls.js": "examples/jsm/controls/OrbitControls.js",
}
MAX_EMBEDDED_BYTES = 128 * 2**20  # a larger animated_skinned.glb stays out of the page (browsers choke on it)
SILHOUETTE_RGBA = (230, 30, 120, 120)  # the fitted silhouette drawn over the video frame
_SPECIFIER = re.compile(r"""(\bfrom\s*|\bimport\s*\(?\s*)(['"])([^'"\n]+)\2""")


# ----------------------------------------------------------------------------------------------- three.js


def _module_name(relative_path: str) -> str:
  """The import name of a file of the three package: `three` for its entry, `three/...` for the rest."""
  for name, path in THREE_ENTRIES.items():
    if path == relative_path:
      return name
  if relative_path.startswith("examples/jsm/"):
    return "three/addons/" + relative_path[len("examples/jsm/"):]
  return "three/" + relative_path


def vendor_three(three_dir: str) -> dict[str, Any]:
  """The modules the page needs from the three package at `three_dir`, their relative imports renamed to the
  names of the import map: `{"version", "license", "modules": {name: source}}`."""
  package_json = os.path.join(three_dir, "package.json")
  if not os.path.isfile(package_json):
    raise UserError("not the three npm package (no package.json)", three_dir)
  with open(package_json, encoding="utf-8") as f:
    version = json.load(f)["version"]
  modules: dict[str, str] = {}
  pending = list(THREE_ENTRIES.values())
  while pending:
    relative = pending.pop()
    name = _module_name(relative)
    if name in modules:
      continue
    path = os.path.join(three_dir, relative)
    if not os.path.isfile(path):
      raise UserError(f"three {version} has no {relative}", three_dir)
    with open(path, encoding="utf-8") as f:
      source = f.read()

    def rename(match: re.Match) -> str:
      spec = match.group(3)
      if spec.startswith("./") or spec.startswith("../"):
        target = os.path.normpath(os.path.join(os.path.dirname(relative), spec)).replace(os.sep, "/")
        if not os.path.isfile(os.path.join(three_dir, target)):
          return match.group(0)  # a path in a comment or string, not an import
        pending.append(target)
        spec = _module_name(target)
      return f"{match.group(1)}{match.group(2)}{spec}{match.group(2)}"

    modules[name] = _SPECIFIER.sub(rename, source)
  with open(os.path.join(three_dir, "LICENSE"), encoding="utf-8") as f:
    license_text = f.read()
  return {"version": version, "license": license_text, "modules": modules}


def build_three_asset(three_dir: str, out_path: str = THREE_ASSET) -> str:
  payload = json.dumps(vendor_three(three_dir), separators=(",", ":")).encode("utf-8")
  atomic.write_bytes(out_path, gzip.compress(payload, compresslevel=9, mtime=0))
  return out_path


def three_asset() -> bytes:
  """The gzip-compressed three.js modules: the package's copy, else made from the checkout's node_modules."""
  if os.path.isfile(THREE_ASSET):
    with open(THREE_ASSET, "rb") as f:
      return f.read()
  if os.path.isdir(REPO_THREE):
    payload = json.dumps(vendor_three(REPO_THREE), separators=(",", ":")).encode("utf-8")
    return gzip.compress(payload, compresslevel=6, mtime=0)
  raise UserError("three.js for the viewer page is not installed (run `make setup`, which copies it from "
                  "node_modules/three)", THREE_ASSET)


# ----------------------------------------------------------------------------------------------- the page


def _png_data_url(image: np.ndarray) -> str:
  code = cv2.COLOR_RGBA2BGRA if image.shape[-1] == 4 else cv2.COLOR_RGB2BGR
  ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image), code))
  if not ok:
    raise UserError("could not PNG-encode a frame of the viewer page")
  return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")


def _script_json(value: Any) -> str:
  """JSON that can sit inside a <script> element ("</" would end it)."""
  return json.dumps(value, separators=(",", ":")).replace("</", "<\\/")


def _asset(name: str) -> str:
  with open(os.path.join(ASSET_DIR, name), encoding="utf-8") as f:
    return f.read()


def viewer_data(folder: str, frames_TxHxWx3: np.ndarray, weights_VxK: np.ndarray | None,
                palette_Kx3: np.ndarray | None, *, fps: float, fit_masks_TxHxW: np.ndarray | None = None,
                fit_iou_T: Sequence[float] | None = None, title: str = "") -> dict[str, Any]:
  """What the page shows, checked: the input frames, the rig of `folder`, its weight colours, the fit."""
  frames = np.asarray(frames_TxHxWx3)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1 or frames.dtype != np.uint8:
    raise UserError(f"viewer frames must be (T>=1, H, W, 3) uint8, got {frames.shape} {frames.dtype}", folder)
  if not (np.isfinite(fps) and fps > 0):
    raise UserError(f"viewer frame rate must be positive, got {fps}", folder)
  num_t, height, width = frames.shape[:3]
  data: dict[str, Any] = {"title": title, "fps": float(fps), "numFrames": int(num_t), "frameSize": [width, height],
                          "frames": [_png_data_url(f) for f in frames], "glb": None, "missing": [],
                          "weightColors": None, "components": [], "fit": None}
  skinned = os.path.join(folder, SKINNED_NAME)
  if os.path.isfile(skinned) and os.path.getsize(skinned) > MAX_EMBEDDED_BYTES:
    data["missing"].append({"file": SKINNED_NAME, "why": (
        f"the animated rig, but at {os.path.getsize(skinned) / 2**20:.0f} MiB it is too large to embed in this page "
        f"(at most {MAX_EMBEDDED_BYTES // 2**20} MiB); open it in Blender or another glTF viewer.")})
  elif os.path.isfile(skinned):
    with open(skinned, "rb") as f:
      data["glb"] = base64.b64encode(f.read()).decode("ascii")
  else:
    data["missing"].append({"file": SKINNED_NAME, "why": (
        "the animated rig: this folder was written without the skinned format. Run python -m blarm_jax.infer "
        "again with skinned among --formats (it is there by default) to see the rig here.")})
  if weights_VxK is not None:
    weights = np.asarray(weights_VxK, np.float64)
    palette = np.asarray(palette_Kx3)
    if weights.ndim != 2 or weights.shape[1] < 1 or palette.shape != (weights.shape[1], 3):
      raise UserError(f"viewer weights (V, K) and palette (K, 3) disagree: {weights.shape}, {palette.shape}",
                      folder)
    dominant_V = np.argmax(weights, axis=1)
    colors = np.ascontiguousarray(palette.astype(np.uint8)[dominant_V])
    data["weightColors"] = base64.b64encode(colors.tobytes()).decode("ascii")
    counts = np.bincount(dominant_V, minlength=weights.shape[1])
    data["components"] = [{"color": [int(c) for c in palette[k]], "vertices": int(counts[k])}
                          for k in range(weights.shape[1])]
  if (fit_masks_TxHxW is None) != (fit_iou_T is None):
    raise UserError("the viewer needs both the fitted silhouettes and their IoU, or neither", folder)
  if fit_masks_TxHxW is not None:
    masks = np.asarray(fit_masks_TxHxW, bool)
    iou = np.asarray(fit_iou_T, np.float64)
    if masks.shape != (num_t, height, width) or iou.shape != (num_t,):
      raise UserError(f"fitted silhouettes {masks.shape} and IoU {iou.shape} must match the frames "
                      f"({num_t}, {height}, {width})", folder)
    if not np.all(np.isfinite(iou)):
      raise UserError("the fitted IoU contains NaN or infinite values", folder)
    overlay = np.zeros((num_t, height, width, 4), np.uint8)
    overlay[masks] = SILHOUETTE_RGBA
    data["fit"] = {"masks": [_png_data_url(m) for m in overlay], "iou": [float(v) for v in iou]}
  return data


def render_page(data: dict[str, Any]) -> str:
  three = base64.b64encode(three_asset()).decode("ascii")
  missing = "".join(f"<p><b>{html.escape(m['file'])} is missing.</b> It holds {html.escape(m['why'])}</p>"
                    for m in data["missing"])
  page = _asset("viewer.html")
  for key, value in (("TITLE", html.escape(data["title"] or "blarm_jax result")), ("CSS", _asset("viewer.css")),
                     ("MISSING", missing), ("DATA", _script_json(data)), ("THREE", three),
                     ("APP", _asset("viewer.js").replace("</", "<\\/"))):
    page = page.replace("{{" + key + "}}", value)
  return page


def write_viewer(folder: str, frames_TxHxWx3: np.ndarray, weights_VxK: np.ndarray | None = None,
                 palette_Kx3: np.ndarray | None = None, *, fps: float, fit_masks_TxHxW: np.ndarray | None = None,
                 fit_iou_T: Sequence[float] | None = None, title: str = "") -> str:
  """Writes `folder/viewer.html` (atomically) for the results already in `folder`; returns its name.

  `frames_TxHxWx3` are the input frames (the model's, or the fit's at its resolution), frame k beside the rig's
  key k; `weights_VxK` the skinning weights of `animated_skinned.glb`'s components in its vertex order and
  `palette_Kx3` their colours.
  Without `animated_skinned.glb` in `folder` the page shows the video and says what is missing.
  """
  data = viewer_data(folder, frames_TxHxWx3, weights_VxK, palette_Kx3, fps=fps, fit_masks_TxHxW=fit_masks_TxHxW,
                     fit_iou_T=fit_iou_T, title=title)
  atomic.write_text(os.path.join(folder, VIEWER_NAME), render_page(data))
  return VIEWER_NAME


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m blarm_jax.io.viewer",
                              description="Copies three.js from its npm package into the package's assets, where "
                                          "the viewer page takes it from.")
  p.add_argument("three_dir", help="the three npm package (node_modules/three)")
  p.add_argument("--out", default=THREE_ASSET, help=f"output file (default {THREE_ASSET})")
  args = p.parse_args(argv)
  print(f"wrote {build_three_asset(args.three_dir, args.out)}", file=sys.stderr)
  return 0


if __name__ == "__main__":
  run_cli(main)
