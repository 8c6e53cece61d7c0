"""Procedural articulated objects and their motions, fully determined by a seed.

An object is a kinematic tree of 2-10 primitive parts (boxes, capsules, cylinders, ellipsoids, cones) of random
sizes. The root sits at the origin; every other part is attached at an anchor point on its parent's surface by a
revolute joint (1 DoF: a hinge across the part's axis; 2 DoF: two hinges; 3 DoF: a ball joint that also twists
about the axis) or a prismatic joint (sliding along the part's axis). The parts are merged into one mesh whose
topology never changes; the rest pose is scaled so that its bounding box's longest side is `config.size`.

Skinning is soft near the joints: a vertex of part c at distance d from the pivot of c's joint with its parent p
gives p the weight `0.5 * (1 - smoothstep(d / r))`, and a vertex of p near the same pivot gives c that weight,
with `smoothstep(x) = 3x^2 - 2x^3` on [0, 1] and `r` the joint's blend radius (a multiple of c's thickness). The
weights are continuous across the joint (1/2 and 1/2 at the pivot) and C1 in d, so bends are smooth; the own
part keeps the rest (never less than 1/2, so it is the vertex's dominant part, `part_labels`), and vertices
farther than `r` from every joint move rigidly with their part. Animated vertices are the linear blend
`v_t = sum_k w_k G_k(t) v_rest` of the parts' world transforms `G_k(t)`.

Motion: every degree of freedom follows a sum of `num_harmonics` sinusoids of random frequency and phase,
scaled so that it never departs from its mean by more than its amplitude. Amplitudes are drawn per joint (some
joints nearly static), the root gets a rotation about its centre plus a translation (sometimes nearly static),
and a few whole sequences are nearly static. Time is in seconds, so a longer `num_frames` extends the same
motion.

Appearance: a random color per part (vertex colors), and for some objects a procedural texture (stripes or a
checkerboard per part, laid out in a texture atlas; uv in the glTF convention, v down).

One generator, just above ~500 lines on purpose: its meshes, weights, motions and appearance are used by nothing
else and draw, in a fixed order, from the one random stream that defines each seed's object.
"""

from __future__ import annotations

import colorsys
import dataclasses
import math

import numpy as np

from blarm_jax.data.sequence import Sequence
from blarm_jax.errors import UserError
from blarm_jax.geometry import blend_world, vertex_normals

PRIMITIVES = ("box", "capsule", "cylinder", "ellipsoid", "cone")
ROOT, REVOLUTE, PRISMATIC = "root", "revolute", "prismatic"


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
  """Ranges the generator draws from; `(lo, hi)` pairs are sampled uniformly."""

  min_parts: int = 2
  max_parts: int = 10
  primitives: tuple[str, ...] = PRIMITIVES
  vertex_budget: tuple[int, int] = (700, 2400)  # total vertices aimed at (the result lands within ~500-3000)
  root_radius: tuple[float, float] = (0.15, 0.35)  # cross-section half-size, before scaling to `size`
  root_length: tuple[float, float] = (0.35, 1.0)
  part_radius: tuple[float, float] = (0.04, 0.14)  # capped at 0.8x the parent's thinnest half-size
  part_length: tuple[float, float] = (0.2, 0.65)  # at least 2.5x the part's radius
  prismatic_prob: float = 0.25  # otherwise revolute
  revolute_dof_probs: tuple[float, float, float] = (0.5, 0.3, 0.2)  # P(1 DoF), P(2 DoF), P(3 DoF)
  revolute_amplitude_deg: tuple[float, float] = (10.0, 75.0)
  prismatic_amplitude: tuple[float, float] = (0.05, 0.4)  # in units of the sliding part's length
  static_joint_prob: float = 0.2  # a joint whose amplitude is scaled by `static_scale`
  root_static_prob: float = 0.3  # the root's rotation and translation scaled by `static_scale`
  static_sequence_prob: float = 0.1  # every amplitude scaled by `static_scale`
  static_scale: float = 0.005
  root_rotation_deg: tuple[float, float] = (5.0, 90.0)
  root_translation: tuple[float, float] = (0.05, 0.5)  # in units of `size`
  frequency_hz: tuple[float, float] = (0.3, 2.0)
  num_harmonics: int = 3
  blend_radius: tuple[float, float] = (0.8, 1.6)  # in units of the child's radius, capped at 0.4x its length
  texture_prob: float = 0.3
  texture_size: int = 256
  size: float = 1.0  # the rest pose's longest bounding-box side

  def validate(self) -> "SyntheticConfig":
    if not 1 <= self.min_parts <= self.max_parts:
      raise UserError(f"synthetic parts need 1 <= min_parts <= max_parts, got {self.min_parts}, {self.max_parts}")
    unknown = set(self.primitives) - set(PRIMITIVES)
    if not self.primitives or unknown:
      raise UserError(f"synthetic primitives must be a non-empty subset of {PRIMITIVES}, got {self.primitives}")
    for name in ("prismatic_prob", "static_joint_prob", "root_static_prob", "static_sequence_prob", "texture_prob"):
      if not 0.0 <= getattr(self, name) <= 1.0:
        raise UserError(f"synthetic {name} must lie in [0, 1], got {getattr(self, name)}")
    probs = np.asarray(self.revolute_dof_probs, dtype=np.float64)
    if probs.shape != (3,) or np.any(probs < 0) or not probs.sum() > 0:
      raise UserError(f"synthetic revolute_dof_probs must be 3 non-negative numbers, got {self.revolute_dof_probs}")
    if self.num_harmonics < 1 or self.size <= 0 or self.texture_size < 8:
      raise UserError("synthetic num_harmonics >= 1, size > 0 and texture_size >= 8 are required")
    return self


@dataclasses.dataclass
class SyntheticRig:
  """The ground truth behind a generated Sequence (P parts, V vertices, T frames)."""

  parents: np.ndarray  # (P,) int32, -1 for the root; a parent's index is below its child's
  joint_types: tuple[str, ...]  # per part: "root", "revolute" or "prismatic"
  joint_dofs: np.ndarray  # (P,) int32 degrees of freedom (6 for the root)
  pivots: np.ndarray  # (P, 3) rest-pose joint centres (the root's centre for the root)
  blend_radii: np.ndarray  # (P,) soft-skinning radius of each part's joint (0 for the root)
  weights: np.ndarray  # (V, P) skinning weights, rows sum to 1
  transforms: np.ndarray  # (T, P, 4, 4) rest pose -> frame t world transform of every part
  rest_vertices: np.ndarray  # (V, 3)
  kinds: tuple[str, ...]  # primitive of each part


def generate(seed: int, num_frames: int = 16, fps: float = 24.0,
             config: SyntheticConfig = SyntheticConfig()) -> Sequence:
  """A random articulated object in motion, with `part_labels` and `vertex_colors` (and sometimes a texture)."""
  return generate_with_rig(seed, num_frames, fps, config)[0]


def generate_with_rig(seed: int, num_frames: int = 16, fps: float = 24.0,
                      config: SyntheticConfig = SyntheticConfig()) -> tuple[Sequence, SyntheticRig]:
  """`generate`, plus the rig that produced it."""
  config.validate()
  if int(num_frames) < 1:
    raise UserError(f"num_frames must be at least 1, got {num_frames}")
  if not (math.isfinite(fps) and fps > 0):
    raise UserError(f"fps must be positive, got {fps}")
  rng = np.random.default_rng(seed)
  parts = _build_parts(rng, config)
  rest_Vx3 = np.concatenate([p.verts for p in parts])
  faces_Fx3 = np.concatenate([p.faces + off for p, off in zip(parts, _offsets(parts))]).astype(np.int32)
  part_of_vertex = np.concatenate([np.full(len(p.verts), i, dtype=np.int32) for i, p in enumerate(parts)])

  # Scale the rest pose to the configured size; joint sizes scale with it.
  lo, hi = rest_Vx3.min(axis=0), rest_Vx3.max(axis=0)
  scale = config.size / float((hi - lo).max())
  center_3 = (lo + hi) / 2
  rest_Vx3 = (rest_Vx3 - center_3) * scale
  for p in parts:
    p.pivot = (p.pivot - center_3) * scale
    p.blend_radius *= scale
    p.length *= scale

  weights_VxP = _skinning_weights(rest_Vx3, part_of_vertex, parts)
  times_T = np.arange(int(num_frames), dtype=np.float64) / float(fps)
  transforms_TxPx4x4 = _animate(rng, parts, times_T, config)
  vertices_TxVx3 = blend_world(transforms_TxPx4x4[..., :3, :3], transforms_TxPx4x4[..., :3, 3], weights_VxP,
                               rest_Vx3)

  colors_Px3 = _part_colors(rng, len(parts))
  uv_Vx2 = texture = None
  if rng.random() < config.texture_prob:
    uv_Vx2, texture = _texture_atlas(rng, parts, colors_Px3, config.texture_size)
  seq = Sequence(
      vertices=vertices_TxVx3.astype(np.float32),
      faces=faces_Fx3,
      fps=float(fps),
      name=f"synthetic-{seed}",
      vertex_colors=colors_Px3[part_of_vertex],
      uv=uv_Vx2,
      texture=texture,
      part_labels=part_of_vertex,
  ).validate()
  rig = SyntheticRig(
      parents=np.array([p.parent for p in parts], dtype=np.int32),
      joint_types=tuple(p.joint_type for p in parts),
      joint_dofs=np.array([p.dofs for p in parts], dtype=np.int32),
      pivots=np.stack([p.pivot for p in parts]),
      blend_radii=np.array([p.blend_radius for p in parts]),
      weights=weights_VxP,
      transforms=transforms_TxPx4x4,
      rest_vertices=rest_Vx3,
      kinds=tuple(p.kind for p in parts),
  )
  return seq, rig


# ----------------------------------------------------------------------------------------------------------------
# Geometry


@dataclasses.dataclass
class _Part:
  kind: str
  verts: np.ndarray  # (n, 3) rest pose, world frame
  faces: np.ndarray  # (m, 3) local indices
  local_z: np.ndarray  # (n,) position along the part's own axis, 0 at its base
  uv_local: np.ndarray  # (n, 2) in [0, 1]: (angle around the axis, mirrored; position along the profile)
  axis: np.ndarray  # (3,) unit, the part's long axis in the world
  radius: float  # mean cross-section half-size
  min_radius: float
  length: float
  parent: int = -1
  pivot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
  blend_radius: float = 0.0
  joint_type: str = ROOT
  dofs: int = 6
  joint_axes: np.ndarray | None = None  # (dofs, 3) rotation axes or (1, 3) sliding direction


def _offsets(parts: list[_Part]) -> list[int]:
  return list(np.cumsum([0] + [len(p.verts) for p in parts[:-1]]))


def _profile_segments(kind: str, radius: float, length: float) -> list[np.ndarray]:
  """The part's silhouette as polylines of (radial factor in [0, 1], z in [0, length]), pole to pole.

  Straight segments meet at corners that become rings, so cylinders and boxes keep sharp rims.
  """
  def line(a, b):
    return np.linspace(a, b, 2)

  def arc(phi0, phi1, z0, rz, n=24):
    phi = np.linspace(phi0, phi1, n)
    return np.stack([np.sin(phi), z0 - rz * np.cos(phi)], axis=-1)

  if kind in ("cylinder", "box"):
    return [line((0, 0), (1, 0)), line((1, 0), (1, length)), line((1, length), (0, length))]
  if kind == "cone":
    return [line((0, 0), (1, 0)), line((1, 0), (0, length))]
  if kind == "ellipsoid":
    return [arc(0.0, math.pi, length / 2, length / 2, n=48)]
  if kind == "capsule":
    cap = min(radius, length / 2)
    return [arc(0.0, math.pi / 2, cap, cap), line((1, cap), (1, length - cap)),
            arc(math.pi / 2, math.pi, length - cap, cap)]
  raise ValueError(kind)


def _resample_profile(segments: list[np.ndarray], radius: float, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
  """Points at roughly uniform arc length (corners kept); returns `(profile (n, 2), arc fraction (n,))`."""
  def metric_length(poly):
    d = np.diff(poly * np.array([radius, 1.0]), axis=0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=-1))])

  lengths = [metric_length(s) for s in segments]
  total = sum(l[-1] for l in lengths)
  points, fractions, done = [segments[0][:1]], [np.zeros(1)], 0.0
  for seg, cum in zip(segments, lengths):
    steps = max(1, int(round(num_steps * cum[-1] / total)))
    targets = np.linspace(0.0, cum[-1], steps + 1)[1:]
    points.append(np.stack([np.interp(targets, cum, seg[:, k]) for k in range(2)], axis=-1))
    fractions.append((done + targets) / total)
    done += cum[-1]
  return np.concatenate(points), np.concatenate(fractions)


def _revolved_mesh(kind: str, rx: float, ry: float, length: float, budget: int):
  """A closed mesh around the z axis from z = 0 to `length`: one pole vertex at each end, rings between.

  Boxes use a square cross-section (the circle's angle mapped onto the square's boundary, corners included).
  Returns `(verts, faces, local_z, uv_local)`.
  """
  radius = (rx + ry) / 2
  segments = _profile_segments(kind, radius, length)
  circumference = 2 * math.pi * radius
  arc_length = sum(float(np.linalg.norm(np.diff(s * np.array([radius, 1.0]), axis=0), axis=-1).sum())
                   for s in segments)
  sectors = int(np.clip(4 * round(math.sqrt(budget * circumference / arc_length) / 4), 8, 64))
  rings = max(3, int(round(budget / sectors)))
  profile, frac = _resample_profile(segments, radius, rings + 1)
  ring_r, ring_z, ring_v = profile[1:-1, 0], profile[1:-1, 1], frac[1:-1]
  theta = math.pi / 4 + 2 * math.pi * np.arange(sectors) / sectors
  cx, cy = np.cos(theta), np.sin(theta)
  if kind == "box":
    m = np.maximum(np.abs(cx), np.abs(cy))
    cx, cy = cx / m, cy / m
  n_rings = len(ring_r)
  ring_verts = np.stack([rx * ring_r[:, None] * cx[None], ry * ring_r[:, None] * cy[None],
                         np.broadcast_to(ring_z[:, None], (n_rings, sectors))], axis=-1).reshape(-1, 3)
  bottom, top = np.array([[0.0, 0.0, profile[0, 1]]]), np.array([[0.0, 0.0, profile[-1, 1]]])
  verts = np.concatenate([bottom, ring_verts, top])

  j = np.arange(sectors)
  jn = (j + 1) % sectors
  lower = 1 + np.arange(n_rings - 1)[:, None] * sectors  # first vertex of each ring but the last
  a, b, c, d = lower + j, lower + jn, lower + sectors + jn, lower + sectors + j
  last = len(verts) - 1
  faces = np.concatenate([
      np.stack([np.zeros(sectors, int), 1 + jn, 1 + j], axis=-1),  # bottom fan, outward
      np.stack([a, b, c], axis=-1).reshape(-1, 3),
      np.stack([a, c, d], axis=-1).reshape(-1, 3),
      np.stack([np.full(sectors, last), last - sectors + j, last - sectors + jn], axis=-1),  # top fan
  ]).astype(np.int32)

  wrapped = np.angle(np.exp(1j * theta))  # in (-pi, pi]: |angle| / pi is continuous around the seam
  u_ring = np.broadcast_to(np.abs(wrapped)[None] / math.pi, (n_rings, sectors)).reshape(-1)
  v_ring = np.broadcast_to(ring_v[:, None], (n_rings, sectors)).reshape(-1)
  uv_local = np.concatenate([[[0.5, 0.0]], np.stack([u_ring, v_ring], axis=-1), [[0.5, 1.0]]])
  return verts, faces, verts[:, 2].copy(), uv_local


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
  q = rng.normal(size=4)
  q /= np.linalg.norm(q)
  w, x, y, z = q
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _frame_with_z(axis_3: np.ndarray, twist: float) -> np.ndarray:
  """A rotation whose third column is `axis_3`, turned by `twist` about it."""
  helper = np.array([1.0, 0.0, 0.0]) if abs(axis_3[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
  e1 = np.cross(helper, axis_3)
  e1 /= np.linalg.norm(e1)
  e2 = np.cross(axis_3, e1)
  c, s = math.cos(twist), math.sin(twist)
  return np.stack([c * e1 + s * e2, -s * e1 + c * e2, axis_3], axis=-1)


def _build_parts(rng: np.random.Generator, config: SyntheticConfig) -> list[_Part]:
  num_parts = int(rng.integers(config.min_parts, config.max_parts + 1))
  kinds = [config.primitives[int(k)] for k in rng.integers(0, len(config.primitives), size=num_parts)]
  # Sizes first, so the vertex budget can be shared by surface area.
  dims = []
  for i in range(num_parts):
    if i == 0:
      r, length = rng.uniform(*config.root_radius), rng.uniform(*config.root_length)
    else:
      r, length = rng.uniform(*config.part_radius), rng.uniform(*config.part_length)
    aspect = rng.uniform(0.7, 1.4)
    dims.append([r * math.sqrt(aspect), r / math.sqrt(aspect), length])
  parent_of = [-1] + [int(rng.integers(0, i)) for i in range(1, num_parts)]
  for i in range(1, num_parts):
    cap = 0.8 * min(dims[parent_of[i]][:2])
    shrink = min(1.0, cap / max(dims[i][:2]))
    dims[i][0] *= shrink
    dims[i][1] *= shrink
    dims[i][2] = max(dims[i][2], 2.5 * max(dims[i][:2]))
  areas = np.array([2 * math.pi * (rx + ry) / 2 * (ln + (rx + ry) / 2) for rx, ry, ln in dims])
  budget = rng.uniform(*config.vertex_budget)
  per_part = np.maximum(60, budget * areas / areas.sum()).astype(int)

  parts: list[_Part] = []
  for i in range(num_parts):
    rx, ry, length = dims[i]
    verts_local, faces, local_z, uv_local = _revolved_mesh(kinds[i], rx, ry, length, int(per_part[i]))
    radius = (rx + ry) / 2
    if i == 0:
      rot = _random_rotation(rng)
      origin = -rot[:, 2] * length / 2  # the root's centre at the origin
      part = _Part(kinds[i], verts_local @ rot.T + origin, faces, local_z, uv_local, rot[:, 2], radius,
                   min(rx, ry), length, pivot=np.zeros(3))
    else:
      part = _attach(rng, parts, parent_of[i], kinds[i], verts_local, faces, local_z, uv_local, rx, ry, length,
                     config)
    parts.append(part)
  return parts


def _attach(rng, parts, parent, kind, verts_local, faces, local_z, uv_local, rx, ry, length, config) -> _Part:
  """Places a child part on its parent's surface and draws its joint."""
  par = parts[parent]
  # Anchor on the parent's surface, outside the parent's own blend zone; half the time near its far end.
  candidates = np.arange(len(par.verts))
  if par.parent >= 0:
    clear = np.linalg.norm(par.verts - par.pivot, axis=-1) > 1.5 * par.blend_radius
    candidates = candidates[clear] if clear.any() else candidates
  if rng.random() < 0.5:
    far = candidates[par.local_z[candidates] > 0.75 * par.length]
    candidates = far if far.size else candidates
  anchor_index = int(rng.choice(candidates))
  normals = vertex_normals(par.verts, par.faces)
  normal = normals[anchor_index]
  if not np.linalg.norm(normal) > 0:
    normal = par.axis
  anchor = par.verts[anchor_index]
  direction = normal + 0.4 * rng.normal(size=3)
  axis = direction / np.linalg.norm(direction) if np.linalg.norm(direction) > 1e-6 else normal
  rot = _frame_with_z(axis, rng.uniform(0, 2 * math.pi))
  radius = (rx + ry) / 2
  base = anchor - axis * 0.5 * radius  # sunk into the parent so the seam stays closed
  verts = verts_local @ rot.T + base
  part = _Part(kind, verts, faces, local_z, uv_local, axis, radius, min(rx, ry), length, parent=parent,
               pivot=anchor.copy())
  part.blend_radius = min(rng.uniform(*config.blend_radius) * radius, 0.4 * length)
  if rng.random() < config.prismatic_prob:
    part.joint_type, part.dofs, part.joint_axes = PRISMATIC, 1, axis[None]
  else:
    probs = np.asarray(config.revolute_dof_probs, dtype=np.float64)
    dofs = int(rng.choice(3, p=probs / probs.sum())) + 1
    hinge = _frame_with_z(axis, rng.uniform(0, 2 * math.pi))
    part.joint_type, part.dofs, part.joint_axes = REVOLUTE, dofs, hinge.T[[0, 1, 2][:dofs]]
  return part


# ----------------------------------------------------------------------------------------------------------------
# Skinning and motion


def _smoothstep(x: np.ndarray) -> np.ndarray:
  x = np.clip(x, 0.0, 1.0)
  return x * x * (3.0 - 2.0 * x)


def _skinning_weights(rest_Vx3: np.ndarray, part_of_vertex: np.ndarray, parts: list[_Part]) -> np.ndarray:
  num_verts, num_parts = len(rest_Vx3), len(parts)
  others_VxP = np.zeros((num_verts, num_parts))
  for c, part in enumerate(parts):
    if part.parent < 0:
      continue
    falloff_V = 0.5 * (1.0 - _smoothstep(np.linalg.norm(rest_Vx3 - part.pivot, axis=-1) / part.blend_radius))
    of_child, of_parent = part_of_vertex == c, part_of_vertex == part.parent
    others_VxP[of_child, part.parent] += falloff_V[of_child]
    others_VxP[of_parent, c] += falloff_V[of_parent]
  total_V = others_VxP.sum(axis=1)
  # Near several joints at once the borrowed weights are scaled down so that the own part keeps at least 1/2.
  others_VxP *= np.where(total_V > 0.5, 0.5 / np.maximum(total_V, 1e-12), 1.0)[:, None]
  weights_VxP = others_VxP
  weights_VxP[np.arange(num_verts), part_of_vertex] = 1.0 - others_VxP.sum(axis=1)
  return weights_VxP


def _trajectories(rng: np.random.Generator, times_T: np.ndarray, amplitudes_D: np.ndarray,
                  config: SyntheticConfig) -> np.ndarray:
  """(T, D) smooth signals, each a mean plus sinusoids whose coefficients sum to its amplitude."""
  num_dofs = len(amplitudes_D)
  k = config.num_harmonics
  freq_DxK = rng.uniform(*config.frequency_hz, size=(num_dofs, k))
  phase_DxK = rng.uniform(0, 2 * math.pi, size=(num_dofs, k))
  coef_DxK = rng.uniform(0.2, 1.0, size=(num_dofs, k))
  coef_DxK /= coef_DxK.sum(axis=1, keepdims=True)
  mean_D = rng.uniform(-0.5, 0.5, size=num_dofs) * amplitudes_D
  waves_TxDxK = np.sin(2 * math.pi * freq_DxK[None] * times_T[:, None, None] + phase_DxK[None])
  return mean_D[None] + amplitudes_D[None] * (coef_DxK[None] * waves_TxDxK).sum(axis=-1)


def _rotations(axis_3: np.ndarray, angles_T: np.ndarray) -> np.ndarray:
  """(T, 3, 3) rotations by `angles_T` about the unit `axis_3` (T, 3) or (3,) (Rodrigues).

  Not `geometry.so3_exp`: that one takes rotation vectors and rounds differently, and with this form the objects of
  a seed (rigs included) stay bit for bit what they were.
  """
  axis_Tx3 = np.broadcast_to(axis_3, angles_T.shape + (3,))
  zero = np.zeros_like(angles_T)
  k = np.stack([np.stack([zero, -axis_Tx3[:, 2], axis_Tx3[:, 1]], -1),
                np.stack([axis_Tx3[:, 2], zero, -axis_Tx3[:, 0]], -1),
                np.stack([-axis_Tx3[:, 1], axis_Tx3[:, 0], zero], -1)], axis=1)
  s, c = np.sin(angles_T)[:, None, None], np.cos(angles_T)[:, None, None]
  return np.eye(3)[None] + s * k + (1 - c) * (k @ k)


def _axis_angle_rotations(rotvec_Tx3: np.ndarray) -> np.ndarray:
  angle_T = np.linalg.norm(rotvec_Tx3, axis=-1)
  safe_T = np.where(angle_T > 1e-12, angle_T, 1.0)
  return _rotations(rotvec_Tx3 / safe_T[:, None], angle_T)


def _about(pivot_3: np.ndarray, rot_Tx3x3: np.ndarray, shift_Tx3: np.ndarray | None = None) -> np.ndarray:
  """(T, 4, 4): rotate about `pivot_3`, then translate by `shift_Tx3`."""
  num = rot_Tx3x3.shape[0]
  out = np.zeros((num, 4, 4))
  out[:, :3, :3] = rot_Tx3x3
  out[:, :3, 3] = pivot_3 - rot_Tx3x3 @ pivot_3
  if shift_Tx3 is not None:
    out[:, :3, 3] += shift_Tx3
  out[:, 3, 3] = 1.0
  return out


def _animate(rng: np.random.Generator, parts: list[_Part], times_T: np.ndarray,
             config: SyntheticConfig) -> np.ndarray:
  num_frames = len(times_T)
  sequence_scale = config.static_scale if rng.random() < config.static_sequence_prob else 1.0
  root_scale = sequence_scale * (config.static_scale if rng.random() < config.root_static_prob else 1.0)
  rot_amp = math.radians(rng.uniform(*config.root_rotation_deg)) * root_scale
  trans_amp = rng.uniform(*config.root_translation) * config.size * root_scale
  rotvec_Tx3 = _trajectories(rng, times_T, np.full(3, rot_amp / math.sqrt(3)), config)
  shift_Tx3 = _trajectories(rng, times_T, np.full(3, trans_amp / math.sqrt(3)), config)
  transforms = np.zeros((num_frames, len(parts), 4, 4))
  transforms[:, 0] = _about(parts[0].pivot, _axis_angle_rotations(rotvec_Tx3), shift_Tx3)
  for c, part in enumerate(parts[1:], start=1):
    joint_scale = sequence_scale * (config.static_scale if rng.random() < config.static_joint_prob else 1.0)
    if part.joint_type == PRISMATIC:
      amp = rng.uniform(*config.prismatic_amplitude) * part.length * joint_scale
      slide_T = _trajectories(rng, times_T, np.array([amp]), config)[:, 0]
      local = _about(part.pivot, np.broadcast_to(np.eye(3), (num_frames, 3, 3)),
                     slide_T[:, None] * part.joint_axes[0][None])
    else:
      amp = math.radians(rng.uniform(*config.revolute_amplitude_deg)) * joint_scale
      angles_TxD = _trajectories(rng, times_T, np.full(part.dofs, amp), config)
      rot = np.broadcast_to(np.eye(3), (num_frames, 3, 3))
      for d in range(part.dofs):
        rot = rot @ _rotations(part.joint_axes[d], angles_TxD[:, d])
      local = _about(part.pivot, rot)
    transforms[:, c] = transforms[:, part.parent] @ local
  return transforms


# ----------------------------------------------------------------------------------------------------------------
# Appearance


def _part_colors(rng: np.random.Generator, num_parts: int) -> np.ndarray:
  hues = (rng.uniform() + np.arange(num_parts) / num_parts + rng.uniform(-0.05, 0.05, num_parts)) % 1.0
  rgb = [colorsys.hsv_to_rgb(h, rng.uniform(0.35, 0.9), rng.uniform(0.55, 0.95)) for h in rng.permutation(hues)]
  return np.round(np.asarray(rgb) * 255).astype(np.uint8)


def _texture_atlas(rng: np.random.Generator, parts: list[_Part], colors_Px3: np.ndarray, size: int):
  """Per-part stripes or checkerboards in a grid of cells; uv (glTF convention, v down) into each part's cell."""
  grid = int(math.ceil(math.sqrt(len(parts))))
  cell = size // grid
  margin = 2.0 / cell  # texels kept clear of the neighbours (mipmapped sampling bleeds across cell borders)
  texture = np.zeros((size, size, 3), dtype=np.uint8)
  uvs = []
  yy, xx = np.meshgrid((np.arange(cell) + 0.5) / cell, (np.arange(cell) + 0.5) / cell, indexing="ij")
  for i, part in enumerate(parts):
    row, col = divmod(i, grid)
    base = colors_Px3[i].astype(np.float64)
    other = np.clip(base * rng.uniform(0.35, 0.6) if base.mean() > 110 else base + rng.uniform(70, 120), 0, 255)
    bands = int(rng.integers(2, 7))
    if rng.random() < 0.5:
      pattern = np.floor(yy * bands) % 2
    else:
      pattern = (np.floor(yy * bands) + np.floor(xx * int(rng.integers(2, 5)))) % 2
    texture[row * cell:(row + 1) * cell, col * cell:(col + 1) * cell] = np.where(
        pattern[..., None] > 0, other, base).astype(np.uint8)
    inner = part.uv_local * (1 - 2 * margin) + margin
    uvs.append(np.stack([(col + inner[:, 0]) * cell / size, (row + inner[:, 1]) * cell / size], axis=-1))
  return np.concatenate(uvs).astype(np.float32), texture
