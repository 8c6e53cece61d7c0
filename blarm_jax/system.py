"""The end-to-end system: a video encoder, a shape encoder and the BLARM network in one Linen module.

  system = build_system(cfg)                    # cfg: SystemConfig
  params = system.init(rng, frames=..., points=..., normals=..., query_points=..., query_normals=...)["params"]
  pred = system.apply({"params": params}, frames=..., points=..., normals=..., query_points=..., query_normals=...,
                      deterministic=False, rngs={"dropout": key})

The encoders are either the small trainable ones (their parameters train with the network) or frozen ones (their
outputs pass through `stop_gradient`; `BLARMSystem.trainable_mask` tells an optimizer which parameters to leave
alone). Cached encoder outputs bypass the encoders: pass `video_tokens=` and/or `shape_tokens=` instead of frames
and points. Precomputed video tokens are read on the patch grid `SystemConfig.video_grid_hw` unless the call
names one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import flax.linen as nn
import jax

from blarm_jax.backbones.small import SmallPatchViT, SmallPointPerceiver
from blarm_jax.backbones.video import VideoFeatures
from blarm_jax.model.blarm import BLARM, Prediction
from blarm_jax.model.config import ModelConfig

# Encoder kinds that are built outside this module (they load weights) and are always frozen.
FROZEN_VIDEO_KINDS = ("dinov3",)
FROZEN_SHAPE_KINDS = ("triposg",)


@dataclasses.dataclass(frozen=True)
class SystemConfig:
  """What to build: the network and its two encoders.

  Attributes:
    model: the BLARM network.
    video_encoder: "small" (trainable SmallPatchViT), "dinov3" (frozen; the loaded module is handed to
      `build_system`, or cached tokens are passed) or "precomputed" (no encoder; video tokens are always given).
    video_width / video_depth / video_heads: sizes of the small patch ViT.
    patch_size: patch size of the video encoder (16 for DINOv3 and the default small ViT).
    video_frame_difference: the small patch ViT also sees each frame's change since the clip's first frame
      (`SmallPatchViT.frame_difference`).
    freeze_video: stop gradients at the video encoder's output (always on for "dinov3").
    shape_encoder: "small" (trainable SmallPointPerceiver), "triposg" (frozen, like "dinov3") or "precomputed".
    shape_width / shape_depth / shape_heads / shape_num_latents: sizes of the small point perceiver.
    freeze_shape: stop gradients at the shape encoder's output (always on for "triposg").
    image_size: side of the square input frames; with `patch_size` it fixes the token grid of cached tokens.
    num_points: surface points sampled for the shape encoder.
    dinov3_path: folder of the DINOv3 checkpoint for video_encoder "dinov3" (Hugging Face layout: config.json +
      model.safetensors); "" = not used (cached tokens only).
    dinov3_variant: the DINOv3 the config expects, e.g. "vitl16" (`blarm_jax.backbones.frozen.DINOV3_VARIANTS`);
      a checkpoint or cached tokens of another size are refused; "" = any.
    triposg_path: folder of the TripoSG model (holding vae/) or its vae/ folder, for shape_encoder "triposg";
      "" = not used (cached tokens only).
  """

  model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
  video_encoder: Literal["small", "dinov3", "precomputed"] = "small"
  video_width: int = 128
  video_depth: int = 2
  video_heads: int = 4
  patch_size: int = 16
  video_frame_difference: bool = False
  freeze_video: bool = False
  shape_encoder: Literal["small", "triposg", "precomputed"] = "small"
  shape_width: int = 128
  shape_depth: int = 2
  shape_heads: int = 4
  shape_num_latents: int = 64
  freeze_shape: bool = False
  image_size: int = 128
  num_points: int = 2048
  dinov3_path: str = ""
  dinov3_variant: str = ""
  triposg_path: str = ""

  @property
  def video_grid_hw(self) -> tuple[int, int]:
    side = self.image_size // self.patch_size
    return (side, side)

  def validate(self) -> SystemConfig:
    """Raises ValueError naming the first bad field; returns self."""
    self.model.validate()
    def need(ok: bool, field: str, why: str) -> None:
      if not ok:
        raise ValueError(f"SystemConfig.{field}={getattr(self, field)!r}: {why}")

    for field in ("video_width", "video_depth", "video_heads", "patch_size", "shape_width", "shape_depth",
                  "shape_heads", "shape_num_latents", "image_size", "num_points"):
      value = getattr(self, field)
      need(isinstance(value, int) and not isinstance(value, bool) and value > 0, field, "must be a positive int")
    need(self.video_encoder in ("small", "dinov3", "precomputed"), "video_encoder",
         "must be 'small', 'dinov3' or 'precomputed'")
    need(self.shape_encoder in ("small", "triposg", "precomputed"), "shape_encoder",
         "must be 'small', 'triposg' or 'precomputed'")
    need(self.image_size % self.patch_size == 0, "image_size", f"must be a multiple of patch_size={self.patch_size}")
    need(self.video_width % self.video_heads == 0 and self.video_width % 2 == 0, "video_width",
         f"must be even and divisible by video_heads={self.video_heads}")
    need(self.shape_width % self.shape_heads == 0 and self.shape_width % 2 == 0, "shape_width",
         f"must be even and divisible by shape_heads={self.shape_heads}")
    return self


class BLARMSystem(nn.Module):
  """Video encoder + shape encoder + BLARM. Build it with `build_system`.

  Attributes:
    model_config: the network's config.
    video_encoder: a `VideoEncoder` module, or None (video tokens must be given).
    shape_encoder: a `ShapeEncoder` module, or None (shape tokens must be given).
    freeze_video / freeze_shape: stop gradients at the encoders' outputs.
    video_grid_hw: patch grid of precomputed video tokens.
  """

  model_config: ModelConfig
  video_encoder: nn.Module | None = None
  shape_encoder: nn.Module | None = None
  freeze_video: bool = False
  freeze_shape: bool = False
  video_grid_hw: tuple[int, int] | None = None

  def setup(self):
    self.network = BLARM(self.model_config)

  def _tokens(self, frames, points, normals, video_tokens, shape_tokens, video_grid_hw):
    if video_tokens is None:
      if frames is None:
        raise ValueError("give frames or video_tokens")
      if self.video_encoder is None:
        raise ValueError("this system has no video encoder: pass video_tokens (cached features)")
      features: VideoFeatures = self.video_encoder(frames)
      video_tokens, grid_hw = features.tokens, features.grid_hw
      if self.freeze_video:
        video_tokens = jax.lax.stop_gradient(video_tokens)
    else:
      grid_hw = video_grid_hw or self.video_grid_hw
      if grid_hw is None:
        raise ValueError("precomputed video_tokens need video_grid_hw")
    if shape_tokens is None:
      if points is None or normals is None:
        raise ValueError("give points and normals, or shape_tokens")
      if self.shape_encoder is None:
        raise ValueError("this system has no shape encoder: pass shape_tokens (cached features)")
      shape_tokens = self.shape_encoder(points, normals)
      if self.freeze_shape:
        shape_tokens = jax.lax.stop_gradient(shape_tokens)
    return video_tokens, tuple(grid_hw), shape_tokens

  def encode(self, frames: jax.Array | None = None, points: jax.Array | None = None,
             normals: jax.Array | None = None, *, video_tokens: jax.Array | None = None,
             shape_tokens: jax.Array | None = None, video_grid_hw: tuple[int, int] | None = None,
             deterministic: bool = True) -> jax.Array:
    """Motion latents (B,T,J,D) from frames (B,T,H,W,3) uint8 (or video_tokens (B,T,K,C)) and surface points +
    normals (B,N,3) (or shape_tokens (B,M,C))."""
    video_tokens, grid_hw, shape_tokens = self._tokens(frames, points, normals, video_tokens, shape_tokens,
                                                       video_grid_hw)
    return self.network.encode(video_tokens, grid_hw, shape_tokens, deterministic=deterministic)

  def skin(self, latents: jax.Array, query_points: jax.Array, query_normals: jax.Array,
           part_features: jax.Array | None = None, deterministic: bool = True) -> Prediction:
    """Transforms, weights and animated positions at query points (B,V,3) from latents of `encode`."""
    return self.network.skin(latents, query_points, query_normals, part_features, deterministic=deterministic)

  def __call__(self, frames: jax.Array | None = None, points: jax.Array | None = None,
               normals: jax.Array | None = None, query_points: jax.Array | None = None,
               query_normals: jax.Array | None = None, part_features: jax.Array | None = None, *,
               video_tokens: jax.Array | None = None, shape_tokens: jax.Array | None = None,
               video_grid_hw: tuple[int, int] | None = None, deterministic: bool = True) -> Prediction:
    """The whole forward pass; query points default to the shape encoder's points."""
    latents = self.encode(frames, points, normals, video_tokens=video_tokens, shape_tokens=shape_tokens,
                          video_grid_hw=video_grid_hw, deterministic=deterministic)
    query_points = points if query_points is None else query_points
    query_normals = normals if query_normals is None else query_normals
    if query_points is None or query_normals is None:
      raise ValueError("give query_points and query_normals (or points and normals)")
    return self.skin(latents, query_points, query_normals, part_features, deterministic=deterministic)

  def trainable_mask(self, params: Any) -> Any:
    """A pytree like `params` with False for the parameters of frozen encoders, True elsewhere (for optax.masked)."""
    frozen = {name for name, flag in (("video_encoder", self.freeze_video), ("shape_encoder", self.freeze_shape))
              if flag}
    return {name: jax.tree.map(lambda _, keep=name not in frozen: keep, subtree) for name, subtree in params.items()}


def build_system(cfg: SystemConfig, video_encoder: nn.Module | None = None,
                 shape_encoder: nn.Module | None = None) -> BLARMSystem:
  """The system of `cfg`. Frozen encoders ("dinov3", "triposg") are loaded elsewhere and handed in; without them
  the system expects cached tokens for that input."""
  cfg.validate()
  if video_encoder is None and cfg.video_encoder == "small":
    video_encoder = SmallPatchViT(embed_dim=cfg.video_width, patch_size=cfg.patch_size, depth=cfg.video_depth,
                                  num_heads=cfg.video_heads, frame_difference=cfg.video_frame_difference,
                                  dtype=cfg.model.compute_dtype)
  if shape_encoder is None and cfg.shape_encoder == "small":
    shape_encoder = SmallPointPerceiver(embed_dim=cfg.shape_width, num_latents=cfg.shape_num_latents,
                                        depth=cfg.shape_depth, num_heads=cfg.shape_heads,
                                        dtype=cfg.model.compute_dtype)
  if cfg.video_encoder == "precomputed":
    video_encoder = None
  if cfg.shape_encoder == "precomputed":
    shape_encoder = None
  return BLARMSystem(model_config=cfg.model, video_encoder=video_encoder, shape_encoder=shape_encoder,
                     freeze_video=cfg.freeze_video or cfg.video_encoder in FROZEN_VIDEO_KINDS,
                     freeze_shape=cfg.freeze_shape or cfg.shape_encoder in FROZEN_SHAPE_KINDS,
                     video_grid_hw=cfg.video_grid_hw)
