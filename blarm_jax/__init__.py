"""blarm_jax: animate a static 3D mesh from a monocular video by blending latent rigid motions (BLARM) in JAX."""

__version__ = "0.1.0"
