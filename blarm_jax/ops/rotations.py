"""Rotation representations: 6D (Zhou et al. 2019), matrices, quaternions, axis-angle.

Conventions used throughout the package:
  * Rotation matrices act on column vectors: x' = R @ x.
  * The 6D representation is the first two COLUMNS of R, concatenated: [R[:, 0], R[:, 1]].
  * Quaternions are (x, y, z, w), glTF's order.

Every function is shape-polymorphic over leading batch axes (written `...` in the shapes below) and has finite
gradients at its edge cases (zero or parallel 6D columns, identity and 180-degree rotations, angle 0). The pattern
is the safe-where: the branch that is not taken is evaluated on a harmless input, so its derivative is finite and is
then multiplied by zero instead of producing 0 * inf = NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _unit_axis(index: int, like: jax.Array) -> jax.Array:
  """The basis vector e_index, broadcast to `like`'s shape (...x3) and dtype."""
  return jnp.broadcast_to(jnp.eye(3, dtype=like.dtype)[index], like.shape)


def _rescale(vec: jax.Array) -> jax.Array:
  """Divides ...x3 vectors by their largest absolute entry (1 where zero).

  The normalizations below are invariant to a positive scale, so dividing by a stop-gradient scale changes neither
  the value nor the derivative; it keeps tiny inputs (say 1e-30) from underflowing when squared.
  """
  scale = jnp.max(jnp.abs(vec), axis=-1, keepdims=True)
  scale = jax.lax.stop_gradient(jnp.where(scale > 0, scale, 1.0))
  return vec / scale


def _normalize_or(vec: jax.Array, fallback: jax.Array, min_sq_norm: float = 0.0) -> jax.Array:
  """vec / |vec| where |vec|^2 > min_sq_norm, else `fallback` (...x3); NaN-free derivatives."""
  sq = jnp.sum(jnp.square(vec), axis=-1, keepdims=True)
  ok = sq > min_sq_norm
  inv = jax.lax.rsqrt(jnp.where(ok, sq, 1.0))
  return jnp.where(ok, vec * inv, fallback)


def rotation_6d_to_matrix(r6: jax.Array) -> jax.Array:
  """Maps the 6D representation ...x6 to rotation matrices ...x3x3 by Gram-Schmidt.

  The first three numbers are the first column of R (normalized), the last three give the second column after
  removing their component along the first. The result acts on column vectors (x' = R @ x) and its columns are
  (b1, b2, b1 x b2), so R[..., :, :2] reproduces the normalized input columns.

  The projection is written as b2 = (b1 x a2) x b1 rather than a2 - (b1 . a2) b1: the two agree exactly in exact
  arithmetic, but the cross-product form stays orthogonal to b1 to rounding even when a2 is nearly parallel to a1.
  Degenerate inputs get a deterministic, smooth-where-possible fallback: a zero first column becomes e_x, and a
  second column parallel to the first (or zero) is replaced by the Gram-Schmidt of a fixed helper axis, so the
  output is always a proper rotation (det +1) and the gradient is finite everywhere.

  Args:
    r6: ...x6 array, [a1, a2] with a1, a2 the raw first and second columns.

  Returns:
    ...x3x3 rotation matrices.
  """
  a1 = _rescale(r6[..., 0:3])
  a2 = _rescale(r6[..., 3:6])
  b1 = _normalize_or(a1, _unit_axis(0, a1))
  # Helper axis for the degenerate case: whichever of e_x, e_y is further from b1 (so the projection is >= 0.43).
  helper = jnp.where(jnp.abs(b1[..., 0:1]) < 0.9, _unit_axis(0, b1), _unit_axis(1, b1))
  perp = _normalize_or(jnp.cross(jnp.cross(b1, helper), b1), _unit_axis(1, b1))
  # Below this |b2_raw| the direction of b2 is dominated by rounding (a1 and a2 parallel to working precision).
  tol = (16.0 * jnp.finfo(b1.dtype).eps) ** 2
  b2 = _normalize_or(jnp.cross(jnp.cross(b1, a2), b1), perp, min_sq_norm=tol)
  b3 = jnp.cross(b1, b2)
  return jnp.stack([b1, b2, b3], axis=-1)


def matrix_to_rotation_6d(rot: jax.Array) -> jax.Array:
  """Maps rotation matrices ...x3x3 to the 6D representation ...x6: [R[:, 0], R[:, 1]]."""
  return jnp.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def matrix_to_quaternion(rot: jax.Array) -> jax.Array:
  """Converts rotation matrices ...x3x3 to unit quaternions ...x4 (x, y, z, w) with w >= 0.

  Shepperd's method: of the four algebraically equivalent formulas, the one whose pivot (4 w^2, 4 x^2, 4 y^2 or
  4 z^2) is largest is used, so the division is never by a small number. The pivots sum to 4, hence the chosen one
  is >= 1 and clamping the others at 0.1 only affects branches that are discarded.
  """
  r00, r01, r02 = rot[..., 0, 0], rot[..., 0, 1], rot[..., 0, 2]
  r10, r11, r12 = rot[..., 1, 0], rot[..., 1, 1], rot[..., 1, 2]
  r20, r21, r22 = rot[..., 2, 0], rot[..., 2, 1], rot[..., 2, 2]
  pivots = jnp.stack([
      1.0 + r00 + r11 + r22,  # 4 w^2
      1.0 + r00 - r11 - r22,  # 4 x^2
      1.0 - r00 + r11 - r22,  # 4 y^2
      1.0 - r00 - r11 + r22,  # 4 z^2
  ], axis=-1)
  # Each candidate is 2 * sqrt(pivot) * (x, y, z, w); they differ in which component is computed from the pivot.
  root = jnp.sqrt(jnp.maximum(pivots, 0.1))
  sw, sx, sy, sz = (root[..., i] for i in range(4))
  cand_w = jnp.stack([r21 - r12, r02 - r20, r10 - r01, sw * sw], axis=-1) / sw[..., None]
  cand_x = jnp.stack([sx * sx, r01 + r10, r02 + r20, r21 - r12], axis=-1) / sx[..., None]
  cand_y = jnp.stack([r01 + r10, sy * sy, r12 + r21, r02 - r20], axis=-1) / sy[..., None]
  cand_z = jnp.stack([r02 + r20, r12 + r21, sz * sz, r10 - r01], axis=-1) / sz[..., None]
  best = jnp.argmax(pivots, axis=-1)[..., None]
  quat = jnp.where(best == 0, cand_w, jnp.where(best == 1, cand_x, jnp.where(best == 2, cand_y, cand_z)))
  quat = jnp.where(quat[..., 3:4] < 0, -quat, quat)
  # The candidates are 2 * q only for exact rotations; normalizing also projects slightly non-orthogonal inputs.
  return _normalize_or(quat, jnp.broadcast_to(jnp.eye(4, dtype=quat.dtype)[3], quat.shape))


def quaternion_to_matrix(quat: jax.Array) -> jax.Array:
  """Converts quaternions ...x4 (x, y, z, w) to rotation matrices ...x3x3; the input need not be unit.

  Uses s = 2 / |q|^2 in the usual formula, which equals normalizing q first; a zero quaternion gives the identity.
  """
  x, y, z, w = (quat[..., i] for i in range(4))
  sq = jnp.sum(jnp.square(quat), axis=-1)
  s = jnp.where(sq > 0, 2.0 / jnp.where(sq > 0, sq, 1.0), 0.0)
  rows = [
      [1.0 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
      [s * (x * y + z * w), 1.0 - s * (x * x + z * z), s * (y * z - x * w)],
      [s * (x * z - y * w), s * (y * z + x * w), 1.0 - s * (x * x + y * y)],
  ]
  return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def _skew(vec: jax.Array) -> jax.Array:
  """Cross-product matrices ...x3x3 of ...x3 vectors: skew(v) @ u == v x u."""
  x, y, z = vec[..., 0], vec[..., 1], vec[..., 2]
  zero = jnp.zeros_like(x)
  return jnp.stack([
      jnp.stack([zero, -z, y], axis=-1),
      jnp.stack([z, zero, -x], axis=-1),
      jnp.stack([-y, x, zero], axis=-1),
  ], axis=-2)


def axis_angle_to_matrix(axis_angle: jax.Array) -> jax.Array:
  """Rodrigues' formula: axis-angle vectors ...x3 (unit axis times angle in radians) to matrices ...x3x3.

  R = I + a K + b K^2 with K = skew(v), a = sin(theta) / theta, b = (1 - cos(theta)) / theta^2. b is computed as
  0.5 * (sin(theta/2) / (theta/2))^2, which has no cancellation at small angles; below theta^2 = 1e-4 both
  coefficients switch to their Taylor series in theta^2 (truncation error < 1e-15), so the value and gradient are
  exact at angle 0.
  """
  theta_sq = jnp.sum(jnp.square(axis_angle), axis=-1)
  small = theta_sq < 1e-4
  theta = jnp.sqrt(jnp.where(small, 1.0, theta_sq))
  half = 0.5 * theta
  a = jnp.where(small, 1.0 - theta_sq / 6.0 + theta_sq * theta_sq / 120.0, jnp.sin(theta) / theta)
  b = jnp.where(small, 0.5 - theta_sq / 24.0 + theta_sq * theta_sq / 720.0, 0.5 * jnp.square(jnp.sin(half) / half))
  skew = _skew(axis_angle)
  eye = jnp.broadcast_to(jnp.eye(3, dtype=skew.dtype), skew.shape)
  # Full float32 product: the default precision may use TF32/bf16 passes on accelerators.
  skew_sq = jnp.matmul(skew, skew, precision=jax.lax.Precision.HIGHEST)
  return eye + a[..., None, None] * skew + b[..., None, None] * skew_sq
