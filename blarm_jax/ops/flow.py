"""Dense optical flow between consecutive video frames by Lucas-Kanade, in JAX (no gradients needed through it).

  flow = lucas_kanade(prev_NxHxW, next_NxHxW)    # (N,H,W,2): (dx, dy) in pixels, x along columns, y along rows

Single scale: both images are smoothed by a 5-tap binomial filter, the spatial gradients are central differences
of their mean and the temporal one their difference, and at every pixel the 2x2 least-squares system of the
brightness-constancy equations Ix dx + Iy dy + It = 0 over a `window` x `window` box is solved with `damping`
added to its diagonal (so flat regions get zero flow instead of noise). It is meant for motions of a pixel or two
per frame, which is what consecutive frames of the small encoder's low-resolution clips show; larger motions are
underestimated. Borders are handled by edge replication.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_BINOMIAL5 = (1.0 / 16, 4.0 / 16, 6.0 / 16, 4.0 / 16, 1.0 / 16)


def _filter_axis(x: jax.Array, taps: tuple[float, ...], axis: int) -> jax.Array:
  """Correlates `x` with the odd-length `taps` along `axis`, edges replicated (output has x's shape)."""
  radius = len(taps) // 2
  pad = [(0, 0)] * x.ndim
  pad[axis] = (radius, radius)
  padded = jnp.pad(x, pad, mode="edge")
  size = x.shape[axis]
  return sum(w * jax.lax.slice_in_dim(padded, i, i + size, axis=axis) for i, w in enumerate(taps))


def _separable(x: jax.Array, taps: tuple[float, ...]) -> jax.Array:
  return _filter_axis(_filter_axis(x, taps, x.ndim - 2), taps, x.ndim - 1)


def lucas_kanade(prev_NxHxW: jax.Array, next_NxHxW: jax.Array, *, window: int = 7,
                 damping: float = 1e-4) -> jax.Array:
  """Flow (...,H,W,2) taking `prev` to `next` (grayscale images (...,H,W), any scale; typically [0, 1]).

  A pixel's flow (dx, dy) says that the content at (x, y) in `prev` is at (x + dx, y + dy) in `next`.
  """
  if window < 1 or window % 2 == 0:
    raise ValueError(f"window must be a positive odd number, got {window}")
  prev = _separable(jnp.asarray(prev_NxHxW, jnp.float32), _BINOMIAL5)
  nxt = _separable(jnp.asarray(next_NxHxW, jnp.float32), _BINOMIAL5)
  mean = 0.5 * (prev + nxt)
  ix = _filter_axis(mean, (-0.5, 0.0, 0.5), mean.ndim - 1)
  iy = _filter_axis(mean, (-0.5, 0.0, 0.5), mean.ndim - 2)
  it = nxt - prev
  box = (1.0,) * window
  sxx, syy, sxy = _separable(ix * ix, box), _separable(iy * iy, box), _separable(ix * iy, box)
  sxt, syt = _separable(ix * it, box), _separable(iy * it, box)
  a, d = sxx + damping, syy + damping
  det = a * d - sxy * sxy
  dx = (-d * sxt + sxy * syt) / det
  dy = (sxy * sxt - a * syt) / det
  return jnp.stack([dx, dy], axis=-1)
