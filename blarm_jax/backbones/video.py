"""The video encoder interface: frames (B,T,H,W,3) uint8 -> per-frame patch tokens on a (h, w) grid."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import flax.struct
import jax


@flax.struct.dataclass
class VideoFeatures:
  """Patch tokens of a batch of videos.

  Attributes:
    tokens: (B,T,K,C) patch tokens only (no class or register tokens), K = h * w in row-major patch order
      (token k is patch row k // w, column k % w).
    grid_hw: (h, w), the patch grid; static (not a pytree leaf), so it can size positional encodings under jit.
  """

  tokens: jax.Array
  grid_hw: tuple[int, int] = flax.struct.field(pytree_node=False)


@runtime_checkable
class VideoEncoder(Protocol):
  """A Linen module (trainable or frozen) turning frames into patch tokens.

  `__call__(frames_BxTxHxWx3)` takes uint8 RGB frames, does its own image normalization and returns
  `VideoFeatures` with C = `embed_dim`; H and W are multiples of `patch_size`.
  """

  embed_dim: int
  patch_size: int

  def __call__(self, frames_BxTxHxWx3: jax.Array) -> VideoFeatures:
    ...
