"""ModelConfig: the typed, frozen settings of the BLARM network.

Modules receive a `ModelConfig`, never a ConfigDict; experiment files build one with `ModelConfig(...)` or a preset
and `dataclasses.replace`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import jax.numpy as jnp

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
_ATTENTIONS = ("factorized", "full")
_REPRESENTATIONS = ("lbs", "vertex_offsets")
_ATTENTION_IMPLS = (None, "xla", "cudnn")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Settings of the BLARM network (paper sec. 3.2 and appendix C).

  Attributes:
    num_components: J, motion components including the root (component 0); skinning weights cover the J-1 others.
    width: hidden width D of every latent, token and descriptor.
    head_dim: per-head width of every attention; num_heads = width // head_dim.
    num_motion_blocks: B, motion encoder blocks (visual cross-attn, spatial, temporal self-attn, MLP).
    num_geometry_blocks: geometry encoder blocks (cross-attn to shape tokens, self-attn, MLP).
    mlp_ratio: hidden width of every transformer MLP as a multiple of `width`.
    dropout: dropout rate on attention outputs, MLP hidden units and residual branches.
    max_frames: size of the learned temporal embedding; videos may have up to this many frames.
    skinning_temperature: softmax temperature of the skinning logits.
    dtype: compute dtype of the encoders ("float32" or "bfloat16"); parameters and the heads stay float32.
    attention: "factorized" (spatial over J then temporal over T) or "full" (one self-attention over all T*J).
    representation: "lbs" (rigid components + skinning) or "vertex_offsets" (per-point offset trajectories).
    use_part_features: concatenate per-point semantic features (PartField) to the skinning descriptors.
    part_feature_dim: width of those features (448 for PartField).
    skin_query_chunk: query points evaluated at once by the skinning/offset head and the blending.
    pos_num_freqs: frequency-encoding octaves of query positions.
    normal_num_freqs: frequency-encoding octaves of query normals.
    visual_pos_dim: width of each sinusoidal embedding (frame, patch row, patch column) of the visual tokens.
    attention_impl: `jax.nn.dot_product_attention` implementation (None lets JAX choose, "xla", "cudnn").
  """

  num_components: int = 32
  width: int = 512
  head_dim: int = 64
  num_motion_blocks: int = 16
  num_geometry_blocks: int = 2
  mlp_ratio: float = 4.0
  dropout: float = 0.05
  max_frames: int = 16
  skinning_temperature: float = 1.0
  dtype: Literal["float32", "bfloat16"] = "float32"
  attention: Literal["factorized", "full"] = "factorized"
  representation: Literal["lbs", "vertex_offsets"] = "lbs"
  use_part_features: bool = False
  part_feature_dim: int = 448
  skin_query_chunk: int = 4096
  pos_num_freqs: int = 8
  normal_num_freqs: int = 4
  visual_pos_dim: int = 64
  attention_impl: Literal["xla", "cudnn"] | None = None

  @property
  def num_heads(self) -> int:
    return self.width // self.head_dim

  @property
  def num_bones(self) -> int:
    """Non-root components, the width of the skinning weights."""
    return self.num_components - 1

  @property
  def mlp_dim(self) -> int:
    return int(round(self.width * self.mlp_ratio))

  @property
  def compute_dtype(self) -> Any:
    return _DTYPES[self.dtype]

  def validate(self) -> ModelConfig:
    """Raises ValueError naming the first field with a nonsense value; returns self."""
    def need(ok: bool, field: str, why: str) -> None:
      if not ok:
        raise ValueError(f"ModelConfig.{field}={getattr(self, field)!r}: {why}")

    def positive_int(field: str) -> None:
      value = getattr(self, field)
      need(isinstance(value, int) and not isinstance(value, bool) and value > 0, field, "must be a positive int")

    for field in ("num_components", "width", "head_dim", "num_motion_blocks", "num_geometry_blocks", "max_frames",
                  "part_feature_dim", "skin_query_chunk", "visual_pos_dim"):
      positive_int(field)
    for field in ("pos_num_freqs", "normal_num_freqs"):
      value = getattr(self, field)
      need(isinstance(value, int) and not isinstance(value, bool) and value >= 0, field, "must be an int >= 0")
    need(self.num_components >= 2, "num_components", "needs the root and at least one other component")
    need(self.width % self.head_dim == 0, "head_dim", f"must divide width={self.width}")
    need(self.visual_pos_dim % 2 == 0, "visual_pos_dim", "must be even (sin and cos halves)")
    need(float(self.mlp_ratio) > 0, "mlp_ratio", "must be > 0")
    need(0.0 <= float(self.dropout) < 1.0, "dropout", "must be in [0, 1)")
    need(float(self.skinning_temperature) > 0, "skinning_temperature", "must be > 0")
    need(self.dtype in _DTYPES, "dtype", f"must be one of {sorted(_DTYPES)}")
    need(self.attention in _ATTENTIONS, "attention", f"must be one of {_ATTENTIONS}")
    need(self.representation in _REPRESENTATIONS, "representation", f"must be one of {_REPRESENTATIONS}")
    need(isinstance(self.use_part_features, bool), "use_part_features", "must be a bool")
    need(self.attention_impl in _ATTENTION_IMPLS, "attention_impl", f"must be one of {_ATTENTION_IMPLS}")
    return self

  @classmethod
  def paper(cls, **overrides: Any) -> ModelConfig:
    """The paper's network: J = 32, width 512, 16 motion blocks, head dim 64, dropout 0.05.

    PartField features are optional inputs here; the paper's final model uses them:
    `ModelConfig.paper(use_part_features=True)`.
    """
    base = cls(num_components=32, width=512, head_dim=64, num_motion_blocks=16, num_geometry_blocks=2,
               mlp_ratio=4.0, dropout=0.05, max_frames=16, skinning_temperature=1.0)
    return dataclasses.replace(base, **overrides).validate()

  @classmethod
  def tiny(cls, **overrides: Any) -> ModelConfig:
    """A few-thousand-parameter network for tests: J = 4, width 32, 2 motion blocks."""
    base = cls(num_components=4, width=32, head_dim=8, num_motion_blocks=2, num_geometry_blocks=1, mlp_ratio=2.0,
               dropout=0.05, max_frames=8, skin_query_chunk=64, pos_num_freqs=4, normal_num_freqs=2,
               visual_pos_dim=8, part_feature_dim=8)
    return dataclasses.replace(base, **overrides).validate()
