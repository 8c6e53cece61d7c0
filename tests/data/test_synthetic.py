"""The procedural articulated objects: determinism, rigidity away from joints, skinning that explains the motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from blarm_jax.data import synthetic
from blarm_jax.errors import UserError

SEEDS = range(24)


@pytest.fixture(scope="module")
def generated():
  return {seed: synthetic.generate_with_rig(seed) for seed in SEEDS}


def _kabsch(src_Nx3: np.ndarray, dst_Nx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The least-squares rigid transform (R, t) with dst ~ src @ R.T + t."""
  mu_s, mu_d = src_Nx3.mean(0), dst_Nx3.mean(0)
  u, _, vt = np.linalg.svd((dst_Nx3 - mu_d).T @ (src_Nx3 - mu_s))
  d = np.sign(np.linalg.det(u @ vt))
  rot = u @ np.diag([1.0, 1.0, d]) @ vt
  return rot, mu_d - rot @ mu_s


def test_same_seed_same_sequence_and_different_seeds_differ():
  a, b = synthetic.generate(7), synthetic.generate(7)
  for field in dataclasses.fields(a):
    x, y = getattr(a, field.name), getattr(b, field.name)
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
      assert (x is None) == (y is None), field.name
      if x is not None:
        np.testing.assert_array_equal(x, y)
    else:
      assert x == y
  c = synthetic.generate(8)
  assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_sequence_fields(generated):
  for seed, (seq, rig) in generated.items():
    num_parts = len(rig.parents)
    assert seq.vertices.dtype == np.float32 and seq.vertices.shape == (16, seq.num_vertices, 3)
    assert seq.faces.dtype == np.int32
    assert 500 <= seq.num_vertices <= 3000, (seed, seq.num_vertices)
    assert seq.vertex_colors.shape == (seq.num_vertices, 3) and seq.vertex_colors.dtype == np.uint8
    assert seq.part_labels.shape == (seq.num_vertices,)
    assert set(np.unique(seq.part_labels)) == set(range(num_parts))
    # The rest pose has the configured size.
    assert np.ptp(rig.rest_vertices, axis=0).max() == pytest.approx(1.0)
    # Each part is a closed, outward-facing surface.
    for p in range(num_parts):
      idx = np.nonzero(seq.part_labels == p)[0]
      remap = np.full(seq.num_vertices, -1)
      remap[idx] = np.arange(idx.size)
      part_faces = remap[seq.faces[np.all(np.isin(seq.faces, idx), axis=1)]]
      mesh = trimesh.Trimesh(rig.rest_vertices[idx], part_faces, process=False)
      assert mesh.is_watertight and mesh.volume > 0, (seed, p)


def test_weights_are_convex_and_labels_dominant(generated):
  for seq, rig in generated.values():
    w = rig.weights
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(np.argmax(w, axis=1), seq.part_labels)
    # Only a part and its kinematic neighbours (parent or children) share a vertex.
    for v in np.nonzero((w > 0).sum(axis=1) > 1)[0]:
      own = seq.part_labels[v]
      for k in np.nonzero(w[v])[0]:
        assert k == own or rig.parents[k] == own or rig.parents[own] == k


def test_weight_falloff_near_a_joint():
  seq, rig = synthetic.generate_with_rig(3)
  for c in range(1, len(rig.parents)):
    p, r = rig.parents[c], rig.blend_radii[c]
    d = np.linalg.norm(rig.rest_vertices - rig.pivots[c], axis=-1)
    x = np.clip(d / r, 0, 1)
    expected = 0.5 * (1 - (3 * x**2 - 2 * x**3))
    # Vertices of the child that no other joint reaches: the parent's share is the documented falloff.
    others = [k for k in range(len(rig.parents)) if k not in (c, p)]
    alone = (seq.part_labels == c) & np.all(rig.weights[:, others] == 0, axis=1)
    np.testing.assert_allclose(rig.weights[alone, p], expected[alone], atol=1e-12)


def test_vertices_far_from_joints_move_rigidly(generated):
  checked = 0
  for seed, (seq, rig) in generated.items():
    for p in range(len(rig.parents)):
      idx = np.nonzero(rig.weights[:, p] == 1.0)[0]
      if idx.size < 4:
        continue
      idx = idx[np.linspace(0, idx.size - 1, min(idx.size, 40)).astype(int)]
      pts = seq.vertices[:, idx].astype(np.float64)
      dist_TxNxN = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
      assert np.abs(dist_TxNxN - dist_TxNxN[:1]).max() < 1e-5, (seed, p)
      checked += 1
  assert checked > 0.9 * sum(len(rig.parents) for _, rig in generated.values())


def test_motion_is_the_blend_of_part_motions(generated):
  """Per-part rigid motions fitted to each part's rigid vertices, blended by the weights, give every vertex."""
  for seed, (seq, rig) in list(generated.items())[:12]:
    rest = rig.rest_vertices
    num_parts = len(rig.parents)
    rigid = [np.nonzero(rig.weights[:, p] == 1.0)[0] for p in range(num_parts)]
    if min(len(r) for r in rigid) < 4:
      continue
    for t in range(0, seq.num_frames, 5):
      frame = seq.vertices[t].astype(np.float64)
      predicted = np.zeros_like(rest)
      for p in range(num_parts):
        rot, trans = _kabsch(rest[rigid[p]], frame[rigid[p]])
        predicted += rig.weights[:, p:p + 1] * (rest @ rot.T + trans)
      np.testing.assert_allclose(predicted, frame, atol=2e-5, err_msg=f"seed {seed} frame {t}")


def test_part_counts_in_range():
  for lo, hi in [(2, 10), (4, 4), (3, 5)]:
    config = synthetic.SyntheticConfig(min_parts=lo, max_parts=hi)
    counts = {len(np.unique(synthetic.generate(seed, num_frames=2, config=config).part_labels)) for seed in range(12)}
    assert counts <= set(range(lo, hi + 1))
    if hi > lo:
      assert len(counts) > 1


def test_joint_types_and_dofs_all_occur(generated):
  types = [t for _, rig in generated.values() for t in rig.joint_types[1:]]
  assert "prismatic" in types and "revolute" in types
  dofs = {int(d) for _, rig in generated.values() for t, d in zip(rig.joint_types, rig.joint_dofs) if t == "revolute"}
  assert dofs == {1, 2, 3}
  assert {k for _, rig in generated.values() for k in rig.kinds} == set(synthetic.PRIMITIVES)


def test_some_sequences_nearly_static_and_some_large():
  motion = []
  for seed in range(40):
    v = synthetic.generate(seed).vertices
    motion.append(np.linalg.norm(v - v[:1], axis=-1).max())  # the rest pose's longest side is 1
  motion = np.array(motion)
  assert (motion < 0.01).sum() >= 1
  assert (motion > 0.3).sum() >= 10
  assert ((motion > 0.03) & (motion < 0.3)).sum() >= 1


def test_motion_is_a_function_of_time():
  short = synthetic.generate(5, num_frames=8, fps=24.0).vertices
  long = synthetic.generate(5, num_frames=20, fps=24.0).vertices
  np.testing.assert_array_equal(short, long[:8])
  fine = synthetic.generate(5, num_frames=71, fps=240.0).vertices
  np.testing.assert_allclose(fine[::10], short, atol=1e-6)
  # Smooth: at 10x the frame rate, second differences shrink about 100x.
  accel_coarse = np.abs(np.diff(short.astype(np.float64), 2, axis=0)).max()
  accel_fine = np.abs(np.diff(fine.astype(np.float64), 2, axis=0)).max()
  assert accel_fine < accel_coarse / 30


def test_textures_map_each_part_into_its_own_cell():
  config = synthetic.SyntheticConfig(texture_prob=1.0, texture_size=128)
  for seed in range(4):
    seq = synthetic.generate(seed, num_frames=2, config=config)
    assert seq.texture.shape == (128, 128, 3) and seq.texture.dtype == np.uint8
    assert seq.uv.shape == (seq.num_vertices, 2) and np.all((seq.uv > 0) & (seq.uv < 1))
    num_parts = int(seq.part_labels.max()) + 1
    grid = int(np.ceil(np.sqrt(num_parts)))
    cells = np.floor(seq.uv * grid).astype(int)
    cell_index = cells[:, 1] * grid + cells[:, 0]  # v (rows) down, u (columns) across
    np.testing.assert_array_equal(cell_index, seq.part_labels)
    # The texel under each vertex is the part's color or its second color, never a neighbour's.
    for p in range(num_parts):
      texels = seq.texture[(seq.uv[seq.part_labels == p, 1] * 128).astype(int),
                           (seq.uv[seq.part_labels == p, 0] * 128).astype(int)]
      assert len(np.unique(texels, axis=0)) <= 2
  assert synthetic.generate(0, num_frames=2, config=dataclasses.replace(config, texture_prob=0.0)).texture is None


def test_bad_arguments_raise_user_errors():
  with pytest.raises(UserError):
    synthetic.generate(0, config=synthetic.SyntheticConfig(min_parts=5, max_parts=3))
  with pytest.raises(UserError):
    synthetic.generate(0, config=synthetic.SyntheticConfig(primitives=("torus",)))
  with pytest.raises(UserError):
    synthetic.generate(0, num_frames=0)
  with pytest.raises(UserError):
    synthetic.generate(0, fps=-1.0)
