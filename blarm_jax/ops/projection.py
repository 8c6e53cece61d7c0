"""The math of fitting a mesh's motion to a video: pinhole projection, image sampling, robust penalties.

Camera conventions are those of `render.camera` (OpenGL): eye space looks down -z with +y up, and a pixel
`(x right, y down)` of an image whose row 0 is its top has its centre at `(col + 0.5, row + 0.5)`. Intrinsics are
`(fx, fy, cx, cy)` in pixels: `x = cx + fx X / D`, `y = cy - fy Y / D` with the eye point `(X, Y, Z)` and the
linear depth `D = -Z` (positive in front of the camera). A camera of vertical field of view `fov` over an image
of height `H` has `fx = fy = H / (2 tan(fov / 2))`.

Every function is pure jnp, differentiable, and broadcasts over leading axes.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

from blarm_jax.ops.rotations import axis_angle_to_matrix

_PRECISION = jax.lax.Precision.HIGHEST
# Depths below this are clamped before the divide: a point behind the camera gets a finite, far-off pixel and
# a finite gradient instead of an infinity.
MIN_DEPTH = 1e-4


def pose_from_vector(xi_x6: jax.Array) -> tuple[jax.Array, jax.Array]:
  """A rigid transform from 6 numbers: (axis-angle rotation ...x3x3, translation ...x3)."""
  return axis_angle_to_matrix(xi_x6[..., :3]), xi_x6[..., 3:]


def apply_rigid(rot_x3x3: jax.Array, trans_x3: jax.Array, points_xNx3: jax.Array, unrolled: bool = False
                ) -> jax.Array:
  """`R p + t` for points ...xNx3 under transforms ...x3x3, ...x3.

  `unrolled`: as products and a sum over the 3 coordinates instead of a matrix product. XLA's CPU backend runs a
  dot with an inner size of 3 several times slower than the fused elementwise form in value and forward mode (the
  rigid solver's Jacobians and the pose search use it); under reverse-mode gradients the matrix product is faster.
  The two differ in the last float32 bits."""
  if unrolled:
    rot = jnp.asarray(rot_x3x3)[..., None, :, :]
    points = jnp.asarray(points_xNx3)[..., :, None, :]
    trans = jnp.asarray(trans_x3)[..., None, :]
    rank = max(rot.ndim, points.ndim)
    rot, points = (x.reshape((1,) * (rank - x.ndim) + x.shape) for x in (rot, points))
    moved = jnp.sum(rot * points, axis=-1)
    return moved + trans.reshape((1,) * (moved.ndim - trans.ndim) + trans.shape)
  return jnp.einsum("...ij,...nj->...ni", rot_x3x3, points_xNx3, precision=_PRECISION) + trans_x3[..., None, :]


def project(points_eye_xNx3: jax.Array, intrinsics_4: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Eye-space points -> (pixels ...xNx2 as (x right, y down), linear depth ...xN)."""
  depth = -points_eye_xNx3[..., 2]
  safe = jnp.maximum(depth, MIN_DEPTH)
  fx, fy, cx, cy = (intrinsics_4[..., k] for k in range(4))
  x = cx[..., None] + fx[..., None] * points_eye_xNx3[..., 0] / safe
  y = cy[..., None] - fy[..., None] * points_eye_xNx3[..., 1] / safe
  return jnp.stack([x, y], axis=-1), depth


# Pixel values k / 255 in float32 as numpy computes them (correctly rounded) and as XLA does (`unit_jax`).
UNIT_NUMPY = np.arange(256, dtype=np.float32) / np.float32(255.0)


def unit_jax() -> jax.Array:
  """(256,) float32: k / 255 as `jnp.asarray(image, jnp.float32) / 255.0` gives it."""
  return jnp.asarray(np.arange(256, dtype=np.uint8), jnp.float32) / 255.0


def bilinear(image_HxWxC: jax.Array, pixels_Nx2: jax.Array, unit_256: jax.Array | None = None) -> jax.Array:
  """Samples `image` at continuous pixel positions (N, 2) -> (N, C), bilinear, clamped at the border.

  The value of pixel (row i, col j) sits at its centre (j + 0.5, i + 0.5); the gradient with respect to the
  positions is that of the bilinear interpolant (piecewise linear in each axis). With `unit_256`, the image
  holds integers (a video's frames as uint8: a quarter of the memory of float32) and pixel value k reads as
  `unit_256[k]`: the float32 values of a conversion done first (`unit_256 = UNIT_NUMPY` for numpy's k / 255,
  `unit_jax()` for XLA's, which rounds differently), so the results are those of the converted image, exactly.
  """
  if unit_256 is not None:
    read = lambda v, u: unit_256[image_HxWxC[v, u]]  # noqa: E731
  else:
    read = lambda v, u: image_HxWxC[v, u]  # noqa: E731
  height, width = image_HxWxC.shape[0], image_HxWxC.shape[1]
  u = jnp.clip(pixels_Nx2[..., 0] - 0.5, 0.0, width - 1.0)
  v = jnp.clip(pixels_Nx2[..., 1] - 0.5, 0.0, height - 1.0)
  u0 = jnp.clip(jnp.floor(u), 0, max(width - 2, 0)).astype(jnp.int32)
  v0 = jnp.clip(jnp.floor(v), 0, max(height - 2, 0)).astype(jnp.int32)
  u1 = jnp.minimum(u0 + 1, width - 1)
  v1 = jnp.minimum(v0 + 1, height - 1)
  fu = (u - u0)[..., None]
  fv = (v - v0)[..., None]
  top = read(v0, u0) * (1.0 - fu) + read(v0, u1) * fu
  bottom = read(v1, u0) * (1.0 - fu) + read(v1, u1) * fu
  return top * (1.0 - fv) + bottom * fv


def geman_mcclure(residual_sq: jax.Array, scale: float | jax.Array) -> jax.Array:
  """The Geman-McClure penalty of squared residuals: `s^2 r^2 / (r^2 + s^2)`, ~r^2 for small r, bounded by s^2."""
  scale_sq = jnp.square(scale)
  return scale_sq * residual_sq / (residual_sq + scale_sq)


def huber(residual: jax.Array, delta: float | jax.Array) -> jax.Array:
  """The Huber penalty of residual magnitudes (>= 0): r^2 / 2 below `delta`, linear above."""
  return jnp.where(residual <= delta, 0.5 * jnp.square(residual), delta * (residual - 0.5 * delta))
