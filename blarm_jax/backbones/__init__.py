"""Feature extractors behind two small interfaces: `VideoEncoder` (frames -> patch tokens) and `ShapeEncoder`
(surface points + normals -> shape tokens); small trainable ones in `small`, frozen pretrained ones beside it."""

from blarm_jax.backbones.shape import ShapeEncoder
from blarm_jax.backbones.video import VideoEncoder, VideoFeatures

__all__ = ["ShapeEncoder", "VideoEncoder", "VideoFeatures"]
