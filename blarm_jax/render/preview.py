"""The preview video of an animation: the model's input frames | the animated mesh in its own appearance | the mesh
colored by its dominant component (fixed palette), seen from an orbit camera around its unit box."""

from __future__ import annotations

import cv2
import numpy as np

from blarm_jax.render import camera as cam
from blarm_jax.render.renderer import render_sequence

DEFAULT_PREVIEW_VIEW = (30.0, 15.0)  # (azimuth, elevation) in degrees of the preview's orbit camera
PREVIEW_FOV_DEG = 40.0

# A fixed palette for the dominant-component view (colors that stay apart from each other and from white).
_PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
    (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (70, 70, 70),
    (219, 219, 141), (158, 218, 229), (57, 59, 121), (99, 121, 57), (140, 109, 49), (132, 60, 57),
    (123, 65, 115), (82, 84, 163), (140, 162, 82), (189, 158, 57), (173, 73, 74), (165, 81, 148),
    (107, 110, 207), (206, 219, 156)], np.uint8)


def component_palette(num_components: int) -> np.ndarray:
  """`(num_components, 3) uint8` colors: the fixed palette, repeated when there are more components."""
  return _PALETTE[np.arange(num_components) % len(_PALETTE)]


def render_preview(verts_TxVx3: np.ndarray, faces_Fx3: np.ndarray, weights_VxK: np.ndarray,
                   input_frames: np.ndarray, size: int, view: tuple[float, float], *,
                   center_3: np.ndarray, scale: float, vertex_colors: np.ndarray | None = None,
                   uv: np.ndarray | None = None, texture: np.ndarray | None = None) -> np.ndarray:
  """`(T, size, 3 size, 3) uint8`: input frames | animation in its appearance | dominant components.

  The vertices are moved into the unit box `(x - center) * scale` (of the static mesh) before rendering."""
  verts_TxVx3 = ((verts_TxVx3 - center_3) * np.float32(scale)).astype(np.float32)
  azimuth, elevation = view
  distance = cam.framing_distance(verts_TxVx3.reshape(-1, 3), azimuth, elevation, PREVIEW_FOV_DEG)
  camera = cam.orbit(azimuth, elevation, distance, target=(0.0, 0.0, 0.0), fov_deg=PREVIEW_FOV_DEG)
  appearance, _ = render_sequence(verts_TxVx3, faces_Fx3, camera, width=size, vertex_colors=vertex_colors, uv=uv,
                                  texture=texture)
  dominant_V = np.argmax(weights_VxK, axis=1)
  components, _ = render_sequence(verts_TxVx3, faces_Fx3, camera, width=size,
                                  vertex_colors=component_palette(weights_VxK.shape[1])[dominant_V])
  interp = cv2.INTER_NEAREST if size >= input_frames.shape[1] else cv2.INTER_AREA
  inputs = np.stack([cv2.resize(f, (size, size), interpolation=interp) for f in input_frames])
  return np.concatenate([inputs, np.asarray(appearance, np.uint8), np.asarray(components, np.uint8)], axis=2)


def outline_overlay(frames_TxHxWx3: np.ndarray, masks_TxHxW: np.ndarray, color=(0, 200, 0)) -> np.ndarray:
  """The frames with the outline of each frame's mask drawn over them (one pixel wide)."""
  out = np.array(frames_TxHxWx3, np.uint8, copy=True)
  for frame, mask in zip(out, masks_TxHxW):
    contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(frame, contours, -1, color, 1)
  return out
