"""What the fitting stage reads off the video, at the video's own resolution: object masks, dense flow, tracks.

- Masks come from the user (RGBA frames, `--mask-dir`) or, where the background is plain, from a colour model of
  the frame's border: pixels far from every border colour are the object, cleaned by OpenCV morphology, the
  largest connected parts kept and their holes filled; that outline is then refined by OpenCV's GrabCut (Rother
  et al. 2004: colour mixtures of object and background, cut along the image's edges) within `GRABCUT_REACH` of
  it, which moves it to where an anti-aliased edge is about half covered and drops the blobs of a textured or
  compressed background that the colour model keeps along the object. A frame whose border is not plain (no
  colour holds most of it) has no usable model: the stage stops with one line naming the frame.
- Over a busy background, from a camera on a tripod or held by hand, an image of the scene without the object
  (`--background`, a clean plate) takes the place of the colour model: the object is the pixels far from the
  plate's colour at the same place, once the plate is brought to the frame's exposure (a gain per channel) and
  aligned to it (an affine motion, for a hand's shake), cleaned and refined the same way.
- Dense flow is OpenCV's DIS (Kroeger et al. 2016) between consecutive frames, forward and backward; a pixel's
  flow counts only where the backward flow brings it back within `FB_TOLERANCE_PX` (forward-backward check).
- `signed_distance` turns a mask into the distance to its outline (positive outside, negative inside), the field
  the silhouette terms are sampled in.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
from typing import Callable

import cv2
import numpy as np

from blarm_jax.errors import UserError
from blarm_jax.io import video as video_io

FB_TOLERANCE_PX = 1.0  # forward-backward disagreement (pixels, per 256 px of image height) beyond which flow is dropped
BORDER_PX = 2  # width of the frame border the background colour model is built from
PLAIN_FRACTION = 0.9  # share of border pixels the background colours must explain for a background to be "plain"
# The colour model's outline is refined by GrabCut within this fraction of the frame's longer side of it (0: not
# refined), in this many iterations. Measured (`experiments/masks.py`, docs/FITTING.md "Masks"): the demo's fox
# over five plain backgrounds, through an mp4, IoU with the render's mask 0.90-0.96 before, 0.96-0.99 refined;
# the demo over a room, its camera's IoU 0.885 before and 0.970 refined.
GRABCUT_REACH = 0.04
GRABCUT_ITERATIONS = 2
# Pixels this far inside the colour model's outline are the object for certain (`experiments/masks.py --sure-px
# 0,1,2,3`, docs/FITTING.md "Masks": with 1 the masks gained most IoU on average and lost at most 0.001; with 2
# and 3, GrabCut took thin dark legs for a near-black background).
SURE_PX = 1
# A frame whose border matches the clean plate (`plate_mask`) on less than this share is not of the plate's scene
# (the camera moved, or the plate is of another view); the object may touch the border, not hold most of it.
PLATE_BORDER_FRACTION = 0.5
# A camera held by hand is not quite still: the plate is aligned to each frame (`aligned_plate`) by the affine
# motion that best matches their grey levels (ECC), outside the pixels that differ from it grown by this fraction
# of the frame's longer side (the object and its edge); an alignment that moves a corner of the frame farther than
# `PLATE_MAX_SHIFT` of that side is not a shake. Measured (`experiments/plate.py --shake`, docs/FITTING.md "A clean
# plate"): shaken by up to 6 px and 1.5 degrees at 256 px, the clutter's masks from 0.41 to 0.91 IoU aligned.
PLATE_ALIGN_MARGIN = 0.03
PLATE_MAX_SHIFT = 0.1
# An aligned plate is kept only where it differs from the frame in at least this share fewer pixels than the plate
# as it is: a still camera's plate stays exactly as it is (ECC finds it a motion of a small fraction of a pixel,
# which moved the masks by under 0.001 IoU and the fit's result, which follows its masks' every pixel, by up to
# 0.46% of the box diagonal on one view of `experiments/plate.py`).
PLATE_ALIGN_GAIN = 0.02
# A third start of the alignment (`_matched_motion`): SIFT matches passing Lowe's ratio test at this, at least this
# many of them RANSAC's inliers. On a 96-pixel test scene of clutter (`tests/fit/test_observe.py`) the scene's edges
# differed from the unaligned plate over 44% of the frame; outside them grown, ECC had 18% of it and did not
# converge, and from the whole frame, object included, it stopped 1.6 px off on one frame of three. From the
# matches, refined as the others, 0.2-0.6 px.
PLATE_MATCH_RATIO = 0.8
PLATE_MIN_MATCHES = 5


@dataclasses.dataclass
class Observations:
  """Per-frame evidence at the video's resolution (T frames of H x W)."""

  frames: np.ndarray  # (T, H, W, 3) uint8
  grey: np.ndarray  # (T, H, W) uint8, what the flow and the tracks are computed on
  masks: np.ndarray  # (T, H, W) bool, the object
  signed_distance: np.ndarray  # (T, H, W) float32 pixels to the mask outline, positive outside
  flow_forward: np.ndarray  # (T-1, H, W, 2) float32, frame t -> t+1, (dx, dy) pixels
  flow_valid: np.ndarray  # (T-1, H, W) bool, forward-backward consistent

  @property
  def size(self) -> tuple[int, int]:
    return int(self.frames.shape[1]), int(self.frames.shape[2])


def _colour_distance(frame_HxWx3: np.ndarray, colours_Kx3: np.ndarray) -> np.ndarray:
  diff = frame_HxWx3[:, :, None, :].astype(np.float32) - colours_Kx3[None, None].astype(np.float32)
  return np.sqrt(np.square(diff).sum(-1)).min(axis=-1)


def background_mask(frame_HxWx3: np.ndarray, index: int, source: str | None = None,
                    threshold: float = 30.0, reach: float | None = None) -> np.ndarray:
  """The object in one frame of plain background: `(H, W) bool`.

  The background colours are the k-means centres (k = 3) of the border pixels; the background is plain when
  `PLAIN_FRACTION` of the border lies within `threshold` (RGB units) of them. Raises `UserError` otherwise or
  when nothing stands out from the background. The pixels farther than `threshold` from every background colour,
  cleaned, are refined by `refine_mask` within `reach` (None: `GRABCUT_REACH`; 0: not refined).
  """
  reach = GRABCUT_REACH if reach is None else reach
  # k-means and GrabCut draw from OpenCV's random generator, one per thread: seeded, a frame's mask is its own.
  cv2.setRNGSeed(index)
  frame = np.asarray(frame_HxWx3, np.uint8)
  border = _border(frame)
  samples = border.astype(np.float32)
  k = min(3, len(np.unique(border, axis=0)))
  criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
  _, _, centres = cv2.kmeans(samples, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS, )
  explained = _colour_distance(border[None], centres)[0] <= threshold
  if explained.mean() < PLAIN_FRACTION:
    raise UserError(f"frame {index}: the background is not plain enough to find the object ("
                    f"{100 * explained.mean():.0f}% of the border matches its colours); pass --background with an "
                    "image of the scene without the object, --mask-dir with object masks, or --no-fit", source)
  mask = _cleaned(_colour_distance(frame, centres) > threshold)
  if mask is None:
    raise UserError(f"frame {index}: no object stands out from the plain background; pass --mask-dir with object "
                    "masks, or --no-fit", source)
  return _refined(frame, mask, reach)


def _border(image_HxW: np.ndarray) -> np.ndarray:
  """The pixels within `BORDER_PX` of the image's edge (corners twice): `(N, ...)`."""
  image = np.asarray(image_HxW)
  rest = image.shape[2:]
  return np.concatenate([image[:BORDER_PX].reshape(-1, *rest), image[-BORDER_PX:].reshape(-1, *rest),
                         image[:, :BORDER_PX].reshape(-1, *rest), image[:, -BORDER_PX:].reshape(-1, *rest)])


def _cleaned(mask_HxW: np.ndarray) -> np.ndarray | None:
  """Opened and closed by a 3x3 disc, then `_largest_parts`."""
  kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
  mask = cv2.morphologyEx(np.asarray(mask_HxW, np.uint8), cv2.MORPH_OPEN, kernel)
  return _largest_parts(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel))


def _refined(frame_HxWx3: np.ndarray, mask_HxW: np.ndarray, reach: float) -> np.ndarray:
  """`refine_mask` within `reach` (0: not refined), kept where it leaves anything."""
  if reach <= 0 or mask_HxW.all():
    return mask_HxW
  refined = _largest_parts(refine_mask(frame_HxWx3, mask_HxW, reach))
  return mask_HxW if refined is None else refined


def exposure_gain(frame_HxWx3: np.ndarray, plate_HxWx3: np.ndarray) -> np.ndarray:
  """What brings the plate to the frame's exposure: `(3,)` float32, per channel the median of frame / plate over
  the frame's border (mostly the background: the object, where it holds less than half of it, does not move the
  median), where it says something: the plate not near black, and the frame not clipped unless the plate is too
  (clipped in both, a pixel counts as no change: left out, a clipped white plate's gain would be read off the
  object's or a shadow's pixels alone); 1 where too few pixels say."""
  frame, plate = _border(np.asarray(frame_HxWx3, np.float32)), _border(np.asarray(plate_HxWx3, np.float32))
  gains = np.ones(3, np.float32)
  for c in range(3):
    usable = (plate[:, c] > 16) & ((frame[:, c] < 250) | (plate[:, c] >= 250))
    if usable.sum() >= 32:
      gains[c] = np.median(frame[usable, c] / plate[usable, c])
  return gains


def corner_shift(motion_2x3: np.ndarray, height: int, width: int) -> float:
  """How far an affine image motion moves the farthest-moved corner of a `height` x `width` frame, in pixels."""
  corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], np.float32)
  return float(np.abs(corners @ motion_2x3[:, :2].T + motion_2x3[:, 2] - corners).max())


def aligned_plate(frame_HxWx3: np.ndarray, plate_HxWx3: np.ndarray,
                  differs: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  """The plate warped onto the frame by the affine motion that maximizes the correlation of their grey levels
  (ECC, Evangelidis and Psarakis 2008: `cv2.findTransformECC`; invariant to the frame's gain and offset), for a
  camera that is not quite still. `differs(plate)` gives the pixels that differ from a plate (`(H, W) bool`).
  ECC starts from no motion twice: outside the largest parts of what differs (the object, grown by
  `PLATE_ALIGN_MARGIN`; a shaken plate also differs along the scene's edges, which ECC needs), and over the whole
  frame; a third start is the motion of SIFT matches between the two (`_matched_motion`). Each is refined
  outside all that differs from the plate so aligned. Of those aligned (a motion that
  moves a corner of the frame by more than `PLATE_MAX_SHIFT` of its longer side is no shake), the one that differs
  from the frame in the fewest pixels is kept, where that is `PLATE_ALIGN_GAIN` fewer than the plate as it is;
  otherwise the plate as it is. Returns it, `(H, W, 3)` float32, and its motion `(2, 3)` (the identity where it is
  not moved): the frame at `motion @ (x, y, 1)` shows the plate's pixel (x, y)."""
  plate = np.asarray(plate_HxWx3, np.float32)
  height, width = plate.shape[:2]
  side = max(height, width)
  grow = np.ones((2 * max(1, int(round(PLATE_ALIGN_MARGIN * side))) + 1,) * 2, np.uint8)
  outside = lambda skip: (cv2.dilate(np.asarray(skip, np.uint8), grow) == 0).astype(np.uint8)  # noqa: E731
  grey_plate, grey_frame = (cv2.cvtColor(np.asarray(image, np.float32), cv2.COLOR_RGB2GRAY)
                            for image in (plate, frame_HxWx3))
  criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
  moved_by = lambda warp: cv2.warpAffine(plate, warp, (width, height), flags=cv2.INTER_LINEAR,  # noqa: E731
                                         borderMode=cv2.BORDER_REPLICATE)
  far = differs(plate)
  best, best_count, best_warp = plate, (1.0 - PLATE_ALIGN_GAIN) * float(far.sum()), np.eye(2, 3, dtype=np.float32)
  objects = _largest_parts(far)
  starts = []
  for first in ([] if objects is None else [outside(objects)]) + [None]:
    try:
      starts.append(cv2.findTransformECC(grey_plate, grey_frame, np.eye(2, 3, dtype=np.float32),
                                         cv2.MOTION_AFFINE, criteria, first, 5)[1])
    except cv2.error:  # no texture to align (a plain plate), or no convergence
      continue
  matched = _matched_motion(grey_plate, grey_frame)
  if matched is not None:
    starts.append(matched)
  for warp in starts:
    try:
      _, warp = cv2.findTransformECC(grey_plate, grey_frame, warp, cv2.MOTION_AFFINE, criteria,
                                     outside(differs(moved_by(warp))), 5)
    except cv2.error:
      continue
    if corner_shift(warp, height, width) > PLATE_MAX_SHIFT * side:
      continue
    moved = moved_by(warp)
    count = int(differs(moved).sum())
    if count < best_count:
      best, best_count, best_warp = moved, count, warp
  return best, best_warp


def _matched_motion(grey_plate_HxW: np.ndarray, grey_frame_HxW: np.ndarray) -> np.ndarray | None:
  """The plate's motion onto the frame (a rotation, a scale and a shift: `(2, 3)` float32) from SIFT keypoints
  matched between them (Lowe's ratio test at `PLATE_MATCH_RATIO`) and fitted by RANSAC, which leaves out the
  matches on the object; None with fewer than `PLATE_MIN_MATCHES` inliers. ECC from no motion needs the scene's
  share of the frame, which the object may crowd out: a start that needs no mask."""
  sift = cv2.SIFT_create()
  found = [sift.detectAndCompute(np.clip(np.rint(grey), 0, 255).astype(np.uint8), None)
           for grey in (grey_plate_HxW, grey_frame_HxW)]
  (keys_p, desc_p), (keys_f, desc_f) = found
  if desc_p is None or desc_f is None or len(keys_p) < 2 or len(keys_f) < 2:
    return None
  pairs = cv2.BFMatcher().knnMatch(desc_p, desc_f, k=2)
  good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < PLATE_MATCH_RATIO * p[1].distance]
  if len(good) < PLATE_MIN_MATCHES:
    return None
  src = np.float32([keys_p[m.queryIdx].pt for m in good])
  dst = np.float32([keys_f[m.trainIdx].pt for m in good])
  warp, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=2.0)
  if warp is None or int(inliers.sum()) < PLATE_MIN_MATCHES:
    return None
  return warp.astype(np.float32)


def plate_mask(frame_HxWx3: np.ndarray, plate_HxWx3: np.ndarray, index: int, source: str | None = None,
               threshold: float = 30.0, reach: float | None = None, align: bool = True) -> np.ndarray:
  """`plate_mask_and_motion`'s mask."""
  return plate_mask_and_motion(frame_HxWx3, plate_HxWx3, index, source, threshold, reach, align)[0]


def plate_mask_and_motion(frame_HxWx3: np.ndarray, plate_HxWx3: np.ndarray, index: int, source: str | None = None,
                          threshold: float = 30.0, reach: float | None = None,
                          align: bool = True) -> tuple[np.ndarray, np.ndarray]:
  """The object in one frame, from a clean plate (the scene without the object from the same camera, the frame's
  size): `(H, W) bool`, and the plate's motion onto the frame (`aligned_plate`; the identity without `align`).

  The plate is brought to the frame's exposure (`exposure_gain`) and, with `align`, aligned to it
  (`aligned_plate`: a hand-held camera's shake); the pixels farther than `threshold` (RGB units) from it, cleaned,
  are refined by `refine_mask` within `reach` (None: `GRABCUT_REACH`; 0: not refined). Raises `UserError` where
  less than `PLATE_BORDER_FRACTION` of the frame's border matches the plate, or nothing differs.
  """
  reach = GRABCUT_REACH if reach is None else reach
  cv2.setRNGSeed(index)
  frame = np.asarray(frame_HxWx3, np.uint8)

  def differs(plate_HxWx3):
    plate = np.clip(np.asarray(plate_HxWx3, np.float32) * exposure_gain(frame, plate_HxWx3), 0, 255)
    return np.sqrt(np.square(frame.astype(np.float32) - plate).sum(-1)) > threshold

  motion = np.eye(2, 3, dtype=np.float32)
  if align:
    plate_HxWx3, motion = aligned_plate(frame, plate_HxWx3, differs)
  far = differs(plate_HxWx3)
  border = _border(far)
  if 1 - border.mean() < PLATE_BORDER_FRACTION:
    raise UserError(f"frame {index}: only {100 * (1 - border.mean()):.0f}% of its border matches --background; it "
                    "must be the same still camera's view without the object", source)
  mask = _cleaned(far)
  if mask is None:
    raise UserError(f"frame {index}: nothing in it differs from --background", source)
  return _refined(frame, mask, reach), motion


def _largest_parts(mask_HxW: np.ndarray) -> np.ndarray | None:
  """The connected parts of at least 5% of the largest one's area, their holes (background regions not connected
  to the image border) filled: `(H, W) bool`, or None where the mask is empty."""
  count, labels, stats, _ = cv2.connectedComponentsWithStats(np.asarray(mask_HxW, np.uint8), connectivity=8)
  if count <= 1:
    return None
  areas = stats[1:, cv2.CC_STAT_AREA]
  keep = 1 + np.nonzero(areas >= 0.05 * areas.max())[0]
  mask = np.isin(labels, keep).astype(np.uint8)
  flood = np.pad(1 - mask, 1, constant_values=1)
  cv2.floodFill(flood, None, (0, 0), 2)
  return (mask > 0) | (flood[1:-1, 1:-1] == 1)


def refine_mask(frame_HxWx3: np.ndarray, rough_HxW: np.ndarray, reach: float = GRABCUT_REACH,
                iterations: int = GRABCUT_ITERATIONS) -> np.ndarray:
  """The object's mask refined by GrabCut (`cv2.grabCut`): pixels within `reach` (a fraction of the frame's
  longer side, at least 3 pixels) of `rough` may be the object, those `SURE_PX` inside its outline are, the rest is
  background; GrabCut decides, on the frame cropped to that region's bounding box and as much again around it
  (its background's colours are those near the object). `(H, W) bool`."""
  frame = np.asarray(frame_HxWx3, np.uint8)
  height, width = frame.shape[:2]
  px = max(3, int(round(reach * max(height, width))))
  disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
  rough = np.asarray(rough_HxW, np.uint8)
  near = cv2.dilate(rough, disc) > 0
  rows, cols = np.nonzero(near)
  top, bottom = max(rows.min() - px, 0), min(rows.max() + 1 + px, height)
  left, right = max(cols.min() - px, 0), min(cols.max() + 1 + px, width)
  labels = np.select([rough > 0, near], [cv2.GC_PR_FGD, cv2.GC_PR_BGD], cv2.GC_BGD)[top:bottom, left:right]
  labels = labels.astype(np.uint8)
  core = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * SURE_PX + 1, 2 * SURE_PX + 1))
  labels[cv2.erode(rough, core)[top:bottom, left:right] > 0] = cv2.GC_FGD
  background_model, object_model = np.zeros((1, 65)), np.zeros((1, 65))
  cv2.grabCut(np.ascontiguousarray(frame[top:bottom, left:right]), labels, None, background_model, object_model,
              iterations, cv2.GC_INIT_WITH_MASK)
  out = np.zeros((height, width), bool)
  out[top:bottom, left:right] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
  return out


def eroded(mask_HxW: np.ndarray) -> np.ndarray:
  """The pixels of a boolean mask whose four neighbours are in it too (out-of-image neighbours count as in)."""
  m = np.asarray(mask_HxW, bool)
  out = m.copy()
  out[1:] &= m[:-1]
  out[:-1] &= m[1:]
  out[:, 1:] &= m[:, :-1]
  out[:, :-1] &= m[:, 1:]
  return out


def outline_points(mask_HxW: np.ndarray, limit: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """Up to `limit` pixel centres of the mask's outline (mask pixels with a 4-neighbour outside), padded, and their
  weights (1 for a point, 0 for padding)."""
  rows, cols = np.nonzero(mask_HxW & ~eroded(mask_HxW))
  if len(rows) > limit:
    keep = np.sort(rng.choice(len(rows), limit, replace=False))
    rows, cols = rows[keep], cols[keep]
  out = np.zeros((limit, 2), np.float32)
  out[:len(rows)] = np.stack([cols + 0.5, rows + 0.5], axis=-1)
  weights = np.zeros(limit, np.float32)
  weights[:len(rows)] = 1.0
  return out, weights


def signed_distance(mask_HxW: np.ndarray) -> np.ndarray:
  """Distance in pixels from each pixel centre to the mask's outline: positive outside, negative inside."""
  inside = np.asarray(mask_HxW, np.uint8)
  outside_dist = cv2.distanceTransform(1 - inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
  inside_dist = cv2.distanceTransform(inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
  # The outline lies between pixel centres: half a pixel off both distance transforms.
  return np.where(inside > 0, 0.5 - inside_dist, outside_dist - 0.5).astype(np.float32)


def edge_distance(grey_HxW: np.ndarray, low: float = 20.0, high: float = 60.0, limit: float = 16.0) -> np.ndarray:
  """(H, W) float32: the distance in pixels from each pixel to the nearest image edge (OpenCV's Canny with
  hysteresis thresholds `low`, `high` on the grey image; Euclidean distance transform), at most `limit` (a frame
  without edges is `limit` everywhere)."""
  edges = cv2.Canny(np.asarray(grey_HxW, np.uint8), low, high) > 0
  if not edges.any():
    return np.full(edges.shape, limit, np.float32)
  dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
  return np.minimum(dist, limit).astype(np.float32)


def grey_frames(frames_TxHxWx3: np.ndarray) -> np.ndarray:
  return np.stack([cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in frames_TxHxWx3])


def dense_flow(grey_TxHxW: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """DIS flow between consecutive grey frames and its forward-backward check: `((T-1,H,W,2), (T-1,H,W) bool)`."""
  grey = grey_TxHxW
  num_t, height, width = grey.shape
  dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
  forward = np.zeros((max(num_t - 1, 0), height, width, 2), np.float32)
  valid = np.zeros((max(num_t - 1, 0), height, width), bool)
  grid_x, grid_y = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
  tolerance = FB_TOLERANCE_PX * height / 256.0
  for t in range(num_t - 1):
    fwd = dis.calc(grey[t], grey[t + 1], None)
    bwd = dis.calc(grey[t + 1], grey[t], None)
    back = cv2.remap(bwd, grid_x + fwd[..., 0], grid_y + fwd[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    forward[t] = fwd
    valid[t] = np.linalg.norm(fwd + back, axis=-1) <= tolerance
  return forward, valid


def _every_frame(one: Callable[[int], object], count: int) -> list:
  # GrabCut and ECC hold the GIL only between OpenCV calls: the frames are found on every core.
  with concurrent.futures.ThreadPoolExecutor(min(4, os.cpu_count() or 1)) as pool:
    return list(pool.map(one, range(count)))


def find_masks(frames_TxHxWx3: np.ndarray, source: str | None = None) -> np.ndarray:
  """`background_mask` of every frame: `(T, H, W) bool`; raises `UserError` for the first frame (in order) where
  the object cannot be found."""
  frames = np.asarray(frames_TxHxWx3, np.uint8)
  return np.stack(_every_frame(lambda t: background_mask(frames[t], t, source), len(frames)))


def stabilized_plate_masks(frames_TxHxWx3: np.ndarray, plate_HxWx3: np.ndarray, source: str | None = None
                           ) -> tuple[np.ndarray, np.ndarray, float]:
  """The frames and their masks against a clean plate (`plate_mask_and_motion`), each frame and mask moved back
  by the plate's motion onto it, so that they are seen from the plate's still view: a hand's shake is taken out
  before the model and the fit, which take the camera for still (the pixels a frame does not cover repeat its
  edge; its mask is 0 there). Returns `(frames (T, H, W, 3) uint8, masks (T, H, W) bool, the largest motion of a
  frame's corner in pixels)`; raises `UserError` for the first frame (in order) where the object cannot be found."""
  frames = np.asarray(frames_TxHxWx3, np.uint8)
  found = _every_frame(lambda t: plate_mask_and_motion(frames[t], plate_HxWx3, t, source), len(frames))
  height, width = frames.shape[1:3]
  out_frames, out_masks, shift = [], [], 0.0
  for frame, (mask, motion) in zip(frames, found):
    if np.array_equal(motion, np.eye(2, 3, dtype=np.float32)):
      out_frames.append(frame)
      out_masks.append(mask)
      continue
    shift = max(shift, corner_shift(motion, height, width))
    back = cv2.WARP_INVERSE_MAP  # the frame's pixel at `motion @ (x, y, 1)` to (x, y)
    out_frames.append(cv2.warpAffine(frame, motion, (width, height), flags=cv2.INTER_LINEAR | back,
                                     borderMode=cv2.BORDER_REPLICATE))
    out_masks.append(cv2.warpAffine(mask.astype(np.uint8), motion, (width, height), flags=cv2.INTER_NEAREST | back,
                                    borderMode=cv2.BORDER_CONSTANT) > 0)
  return np.stack(out_frames), np.stack(out_masks), shift


def observe(frames_TxHxWx3: np.ndarray, masks_TxHxW: np.ndarray | None = None,
            source: str | None = None) -> Observations:
  """Masks (given, or from the plain background), signed distances and flow of every frame."""
  frames = np.asarray(frames_TxHxWx3, np.uint8)
  if masks_TxHxW is None:
    masks = find_masks(frames, source)
  else:
    masks = np.asarray(masks_TxHxW, bool)
    if masks.shape != frames.shape[:3]:
      raise UserError(f"{masks.shape[0]} masks of {masks.shape[1:]} for {frames.shape[0]} frames of "
                      f"{frames.shape[1:3]}", source)
    empty = np.nonzero(~masks.reshape(len(masks), -1).any(axis=1))[0]
    if len(empty):
      raise UserError(f"frame {int(empty[0])}: the object mask is empty", source)
  sdf = np.stack([signed_distance(m) for m in masks])
  grey = grey_frames(frames)
  flow, valid = dense_flow(grey)
  return Observations(frames=frames, grey=grey, masks=masks, signed_distance=sdf, flow_forward=flow, flow_valid=valid)


MAX_SIDE = 512  # the fit works on frames whose longer side is at most this many pixels


# What the fit holds, measured (`experiments/bench/fit_length.py`, docs/FITTING.md "Long videos": 2,669 and 7,279 MiB
# at its peak over 167 and 747 frames of 512 x 512): 32 bytes a pixel and frame (8.4 MB a frame of 512 x 512) and
# 1.4 GB more for the process.
FIT_BYTES_PER_PIXEL = 32.0
FIT_BASE_BYTES = 1.4e9
MEMORY_ENV = "BLARM_JAX_FIT_MEMORY_GB"  # the memory the check assumes, instead of the machine's


def fit_size(height: int, width: int, max_side: int = MAX_SIDE) -> tuple[int, int]:
  """(height, width) of the frames the fit works on: the longer side at most `max_side`."""
  return video_io.fit_within(height, width, max_side)


def memory_bytes() -> float:
  """The memory a process here may use: `BLARM_JAX_FIT_MEMORY_GB` if set, else the machine's physical memory, or
  its control group's limit where that is lower."""
  if os.environ.get(MEMORY_ENV):
    try:
      return float(os.environ[MEMORY_ENV]) * 1e9
    except ValueError:
      raise UserError(f"{MEMORY_ENV} must be a number of gigabytes, got {os.environ[MEMORY_ENV]!r}") from None
  total = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
  for limit_file in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
    try:
      with open(limit_file) as f:
        text = f.read().strip()
    except OSError:
      continue
    if text.isdigit():
      total = min(total, float(text))
  return total


def fit_memory_check(source: str, fps: float) -> Callable[[int, int, int], None]:
  """What refuses, with one line naming `source`, a video whose fit would not fit in memory (`memory_bytes`, read
  once here), as its frames are read: called with the frames at `fps` kept so far and their size (`height`,
  `width`), it raises once they pass what would fit, so a long video is refused without reading it all. The
  estimate is the measured cost of the fit's frames (`FIT_BYTES_PER_PIXEL`)."""
  have = memory_bytes()

  def check(num_frames: int, height: int, width: int) -> None:
    fit_h, fit_w = fit_size(height, width)
    need = FIT_BASE_BYTES + FIT_BYTES_PER_PIXEL * num_frames * fit_h * fit_w
    if need > have:
      most = int((have - FIT_BASE_BYTES) / (FIT_BYTES_PER_PIXEL * fit_h * fit_w))
      advice = (f"fit a part of at most about {most / fps:.1f} s ({most} frames at {fps:g} fps; --start, --end) "
                f"or skip the fit (--no-fit)" if most > 0 else "skip the fit (--no-fit)")
      raise UserError(f"fitting at least {num_frames} frame{'' if num_frames == 1 else 's'} at {fit_w}x{fit_h} "
                      f"needs about {need / 1e9:.1f} GB, more than the {have / 1e9:.1f} GB here: {advice}", source)
  return check
