"""The BLARM network in Flax Linen: config, layers, geometry and motion encoders, heads, the whole model."""

from blarm_jax.model.blarm import BLARM, Prediction
from blarm_jax.model.config import ModelConfig

__all__ = ["BLARM", "ModelConfig", "Prediction"]
