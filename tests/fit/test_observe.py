"""Observations, welding and the face-id render: against the renderer's own coverage, brute force and closed forms."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from blarm_jax import demo
from blarm_jax.data import synthetic
from blarm_jax.data.sequence import load_sequence
from blarm_jax.errors import UserError
from blarm_jax.fit import observe, weld
from blarm_jax.render import camera as cam
from blarm_jax.render import render_sequence
from blarm_jax.render.face_ids import face_id_chunks, render_face_ids


@pytest.fixture(scope="module")
def rendered():
  seq = synthetic.generate(2000003, num_frames=3).normalized()
  camera = cam.orbit(20.0, 15.0, 2.6)
  frames, coverage = render_sequence(seq.vertices, seq.faces, camera, width=96, vertex_colors=seq.vertex_colors,
                                     uv=seq.uv, texture=seq.texture, samples=0)
  return seq, camera, np.asarray(frames), np.asarray(coverage) > 0.5


def test_face_ids_see_the_surface_point_at_each_pixel_centre(rendered):
  seq, camera, _, coverage = rendered
  face, bary = render_face_ids(seq.vertices[:1], seq.faces, camera, 96, 96)
  assert np.array_equal(face[0] >= 0, coverage[0])  # the same rasterization as the colour render
  rows, cols = np.nonzero(face[0] >= 0)
  points = np.einsum("nk,nkd->nd", bary[0][rows, cols], seq.vertices[0][seq.faces[face[0][rows, cols]]])
  pixels, _ = camera.project(points, 96, 96)
  np.testing.assert_allclose(pixels, np.stack([cols + 0.5, rows + 0.5], axis=1), atol=2e-3)


def test_face_ids_in_chunks_are_each_frames_own_render(rendered):
  seq, camera, _, coverage = rendered
  chunks = list(face_id_chunks(seq.vertices, seq.faces, camera, 96, 96, chunk=2))
  assert [c[0] for c in chunks] == [slice(0, 2), slice(2, 3)]
  for t in range(3):
    face, bary = render_face_ids(seq.vertices[t:t + 1], seq.faces, camera, 96, 96)
    frames, chunk_face, chunk_bary = chunks[t // 2]
    assert np.array_equal(chunk_face[t - frames.start], face[0]) and np.array_equal(face[0] >= 0, coverage[t])
    np.testing.assert_array_equal(chunk_bary[t - frames.start], bary[0])


def test_background_mask_finds_the_rendered_object(rendered):
  _, _, frames, coverage = rendered
  for frame, truth in zip(frames, coverage):
    mask = observe.background_mask(frame, 0)
    assert (mask & truth).sum() / (mask | truth).sum() > 0.95


def test_grabcut_refinement_puts_the_outline_where_the_edge_is_half_covered():
  # The demo's fox, anti-aliased, on mid grey: the colour model's threshold keeps edge pixels a quarter covered and
  # loses the fox's grey parts; GrabCut's outline follows the render's half-covered edge.
  seq = load_sequence(demo.EXAMPLE, clip=demo.CLIP, fps=24.0).window(0, 3).normalized()
  distance = cam.framing_distance(seq.vertices.reshape(-1, 3), 12.0, 8.0, 40.0)
  camera = cam.orbit(12.0, 8.0, distance, fov_deg=40.0)
  frames, coverage = render_sequence(seq.vertices, seq.faces, camera, width=192, vertex_colors=seq.vertex_colors,
                                     uv=seq.uv, texture=seq.texture, background=(0.5, 0.5, 0.5))
  for t, (frame, truth) in enumerate(zip(np.asarray(frames), np.asarray(coverage) > 0.5)):
    iou = [(m & truth).sum() / (m | truth).sum() for m in (observe.background_mask(frame, t, reach=reach)
                                                           for reach in (0.0, 0.04))]
    assert iou[1] > 0.965 and iou[1] > iou[0] + 0.005, (t, iou)


def test_background_mask_refuses_a_busy_background():
  rng = np.random.default_rng(0)
  noise = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
  with pytest.raises(UserError, match="frame 7: the background is not plain"):
    observe.background_mask(noise, 7, "clip.mp4")
  with pytest.raises(UserError, match="no object stands out"):
    observe.background_mask(np.full((64, 64, 3), 255, np.uint8), 0)


def _clutter(size: int, seed: int) -> np.ndarray:
  rng = np.random.default_rng(seed)
  image = np.full((size, size, 3), 150, np.uint8)
  for _ in range(30):
    top, left = rng.integers(0, size, 2)
    height, width = rng.integers(size // 10, size // 3, 2)
    image[top:top + height, left:left + width] = rng.integers(0, 256, 3)
  return image


def test_a_clean_plate_finds_the_object_over_clutter_at_another_exposure(rendered, monkeypatch):
  # The rendered object over coloured rectangles, the whole frame 15% darker than the plate (a camera's automatic
  # exposure): the border's colours do not describe the background; the plate, brought to the frame's exposure,
  # does, and a plate of another scene (noise) is refused.
  _, _, frames, coverage = rendered
  plate = _clutter(96, 0)
  composites = [np.clip(np.where(truth[..., None], frame, plate) * 0.85, 0, 255).astype(np.uint8)
                for frame, truth in zip(frames, coverage)]
  for t, (frame, truth) in enumerate(zip(composites, coverage)):
    mask = observe.plate_mask(frame, plate, t)
    assert (mask & truth).sum() / (mask | truth).sum() > 0.95, t
  with pytest.raises(UserError, match="the background is not plain"):
    observe.background_mask(composites[0], 0)
  with pytest.raises(UserError, match="frame 1: only .* of its border matches --background"):
    observe.plate_mask(composites[1], np.random.default_rng(1).integers(0, 256, (96, 96, 3), np.uint8), 1)
  monkeypatch.setattr(observe, "exposure_gain", lambda frame, plate: np.ones(3, np.float32))
  with pytest.raises(UserError, match="border matches --background"):
    observe.plate_mask(composites[0], plate, 0)


@pytest.fixture(scope="module")
def shaken(rendered):
  """The rendered object over clutter, still and with the camera moved between the plate and the frames (the
  object with the scene): 3 px and 1 degree. A camera's image is blurred a little and textured at every scale
  (ECC needs that). `(plate, still frames, moved frames, the motion)`."""
  _, _, frames, coverage = rendered
  texture = cv2.GaussianBlur(np.random.default_rng(3).normal(0, 25, (96, 96, 3)).astype(np.float32), (0, 0), 1.0)
  plate = np.clip(cv2.GaussianBlur(_clutter(96, 0).astype(np.float32), (0, 0), 1.0) + texture, 0, 255)
  plate = plate.astype(np.uint8)
  motion = cv2.getRotationMatrix2D((48, 48), 1.0, 1.0)
  motion[:, 2] += (3.0, -2.0)
  still = np.stack([np.where(truth[..., None], frame, plate).astype(np.uint8) for frame, truth in
                    zip(frames, coverage)])
  moved = np.stack([cv2.warpAffine(f, motion, (96, 96), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                    for f in still])
  return plate, still, moved, motion


def test_a_shaken_camera_s_frames_are_found_against_the_plate_aligned(rendered, shaken):
  # Unaligned, every edge of the clutter differs; the plate aligned by ECC finds the object as a still camera's
  # would.
  coverage = rendered[3]
  plate, _, moved, motion = shaken
  for t, truth in enumerate(coverage):
    moved_truth = cv2.warpAffine(truth.astype(np.float32), motion, (96, 96)) > 0.5
    iou = [(m & moved_truth).sum() / (m | moved_truth).sum()
           for m in (observe.plate_mask(moved[t], plate, t, align=a) for a in (True, False))]
    assert iou[0] > 0.95 and iou[1] < 0.5, (t, iou)


def test_a_shaken_camera_s_frames_and_masks_are_moved_back_onto_the_plate_s_view(rendered, shaken):
  # Stabilized, each frame and mask moved back by the plate's motion are the still camera's (away from the edge
  # the shake uncovered), within half a grey level of each frame moved back by the true motion (what the two
  # interpolations alone leave: 2.3; 1.6 px off on one frame, 4.2); still frames come back as they are.
  coverage = rendered[3]
  plate, still, moved, motion = shaken
  back, masks, shift = observe.stabilized_plate_masks(moved, plate)
  assert 3.0 < shift < 6.0  # the largest corner displacement: a 3.6 px shift and 1 degree 68 px from the centre
  inner = (slice(8, -8), slice(8, -8))
  for t in range(len(still)):
    floor = cv2.warpAffine(moved[t], motion, (96, 96), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_REPLICATE)
    error, floor_error = (np.abs(image[inner].astype(float) - still[t][inner]).mean() for image in (back[t], floor))
    assert error < floor_error + 0.5, (t, error, floor_error)
    iou = (masks[t] & coverage[t]).sum() / (masks[t] | coverage[t]).sum()
    assert iou > 0.93, (t, iou)
  same, same_masks, none = observe.stabilized_plate_masks(still, plate)
  np.testing.assert_array_equal(same, still)
  assert none == 0.0 and all((m & c).sum() / (m | c).sum() > 0.93 for m, c in zip(same_masks, coverage))


def test_exposure_gain_is_the_gain_per_channel_where_the_object_covers_a_third_of_the_border():
  rng = np.random.default_rng(5)
  plate = rng.integers(30, 200, (40, 60, 3)).astype(np.uint8)
  gain = np.array([0.8, 1.0, 1.2], np.float32)
  frame = np.clip(plate * gain, 0, 255).astype(np.uint8)
  frame[:, :20] = rng.integers(0, 256, (40, 20, 3))  # the object: the left third, touching three sides
  np.testing.assert_allclose(observe.exposure_gain(frame, plate), gain, rtol=0.01)
  # A clipped white plate: where the frame is clipped too, no change (a brighter frame clips as well), where it is
  # darker, that gain; an object or shadow along a third of the border does not move it.
  white = np.full((40, 60, 3), 255, np.uint8)
  shaded = white.copy()
  shaded[:, :20] = 120
  np.testing.assert_allclose(observe.exposure_gain(shaded, white), 1.0)
  np.testing.assert_allclose(observe.exposure_gain(np.full_like(white, 217), white), 217 / 255, rtol=1e-6)


def test_signed_distance_against_brute_force():
  mask = np.zeros((20, 20), bool)
  mask[5:12, 4:15] = True
  sdf = observe.signed_distance(mask)
  centres = np.stack(np.meshgrid(np.arange(20), np.arange(20), indexing="ij"), -1).reshape(-1, 2)
  inside = centres[mask.reshape(-1)]
  outside = centres[~mask.reshape(-1)]
  d_out = np.sqrt(((outside[:, None] - inside[None]) ** 2).sum(-1)).min(1)
  d_in = np.sqrt(((inside[:, None] - outside[None]) ** 2).sum(-1)).min(1)
  np.testing.assert_allclose(sdf[~mask], d_out - 0.5, atol=1e-3)
  np.testing.assert_allclose(sdf[mask], 0.5 - d_in, atol=1e-3)


def test_edge_distance_is_the_distance_to_the_step_capped():
  """A dark square on a light ground: Canny marks its outline, and every pixel's value is its Euclidean distance
  to the nearest marked pixel (brute force), at most the cap; an image without edges is the cap everywhere."""
  grey = np.full((40, 48), 200, np.uint8)
  grey[12:28, 10:26] = 40
  dist = observe.edge_distance(grey, limit=6.0)
  edges = np.argwhere(cv2.Canny(grey, 20, 60) > 0)
  # The marks are the square's outline, a pixel either side of it.
  assert edges[:, 0].min() >= 10 and edges[:, 0].max() <= 28 and edges[:, 1].min() >= 8 and edges[:, 1].max() <= 26
  pixels = np.argwhere(np.ones(grey.shape, bool))
  brute = np.sqrt(((pixels[:, None] - edges[None]) ** 2).sum(-1)).min(1).reshape(grey.shape)
  np.testing.assert_allclose(dist, np.minimum(brute, 6.0), atol=1e-3)
  np.testing.assert_array_equal(observe.edge_distance(np.full((8, 8), 90, np.uint8), limit=5.0), 5.0)


def test_flow_of_a_shifted_image_is_the_shift():
  rng = np.random.default_rng(3)
  base = (np.kron(rng.integers(0, 255, (12, 12)), np.ones((8, 8)))).astype(np.uint8)

  base = cv2.GaussianBlur(base, (5, 5), 1.5)
  shifted = np.roll(base, (2, 3), axis=(0, 1))
  frames = np.stack([np.repeat(base[..., None], 3, -1), np.repeat(shifted[..., None], 3, -1)])
  flow, valid = observe.dense_flow(observe.grey_frames(frames))
  core = (slice(16, 80), slice(16, 80))
  assert valid[0][core].mean() > 0.9
  np.testing.assert_allclose(np.median(flow[0][core][valid[0][core]], axis=0), [3.0, 2.0], atol=0.1)


def test_weld_merges_copies_and_scatters_back():
  verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
  faces = np.array([[0, 1, 2], [3, 4, 5]])
  w = weld.weld(verts, faces)
  assert len(w.verts) == 4
  np.testing.assert_array_equal(w.verts[w.faces], verts[faces])
  values = np.array([[1.0], [2.0], [3.0], [4.0], [5.0], [6.0]])
  averaged = w.average(values)
  np.testing.assert_allclose(w.gather(averaged)[[1, 3]], [[3.0], [3.0]])
  np.testing.assert_allclose(w.gather(averaged)[[2, 5]], [[4.5], [4.5]])


def test_closest_points_on_faces_match_brute_force():
  """Each point's nearest face and closest point against every face tried (trimesh's point-triangle distance)."""
  sphere = trimesh.creation.icosphere(subdivisions=2)
  rng = np.random.default_rng(0)
  points = rng.normal(size=(300, 3)) * rng.uniform(0.5, 1.5, size=(300, 1))
  face, bary = weld.closest_on_faces(points, sphere.vertices, sphere.faces)
  tris = sphere.vertices[sphere.faces]
  every = np.stack([trimesh.triangles.closest_point(tris, np.broadcast_to(p, (len(tris), 3))) for p in points])
  dist = np.linalg.norm(every - points[:, None], axis=-1)
  found = np.einsum("nj,njc->nc", bary, tris[face])
  np.testing.assert_allclose(np.linalg.norm(found - points, axis=1), dist.min(axis=1), atol=1e-9)
  assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0)


def test_a_fine_mesh_gets_a_coarse_proxy_whose_maps_keep_the_shape_and_the_weights():
  fine = trimesh.creation.icosphere(subdivisions=4)  # 2,562 vertices on the unit sphere
  fine.vertices[:, 0] *= 2.0  # an ellipsoid: simplification has curvature to follow
  assert weld.proxy(fine.vertices, fine.faces, len(fine.vertices)) is None
  p = weld.proxy(fine.vertices, fine.faces, 300)
  assert 150 < len(p.verts) <= 300 and p.faces.max() < len(p.verts)
  # The proxy's surface is near the ellipsoid's (its implicit equation): its vertices, and the fine vertices
  # carried through it.
  def off(x):
    return np.abs(np.sqrt((x[:, 0] / 2.0) ** 2 + x[:, 1] ** 2 + x[:, 2] ** 2) - 1.0)
  assert off(p.verts).max() < 0.02 and off(p.to_fine(p.verts)).max() < 0.05
  assert np.linalg.norm(p.to_fine(p.verts) - fine.vertices, axis=1).max() < 0.05
  # Weights: a smooth field survives the round trip, and a convex blend stays one.
  field = np.stack([fine.vertices[:, 0], 1.0 + fine.vertices[:, 1] * fine.vertices[:, 2]], axis=1)
  # Each proxy vertex takes the value of the fine vertex nearest it (against every fine vertex).
  every = np.linalg.norm(p.verts[:, None].astype(np.float64) - fine.vertices[None], axis=-1)
  np.testing.assert_allclose(p.to_proxy(field), field[np.argmin(every, axis=1)])
  np.testing.assert_allclose(p.to_fine(p.to_proxy(field)), field, atol=0.1)
  weights = np.random.default_rng(1).dirichlet(np.ones(4), size=len(p.verts))
  np.testing.assert_allclose(p.to_fine(weights).sum(axis=1), 1.0)
