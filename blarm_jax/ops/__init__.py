"""The paper's math as pure jnp functions: no parameters, no IO, no package imports.

Modules: rotations (6D / matrix / quaternion / axis-angle), skinning (root-relative and world-space LBS),
encoding (frequency and sinusoidal encodings), attention (multi-head attention math), losses (training losses and
contrastive pair mining).
"""

from blarm_jax.ops import attention, encoding, losses, rotations, skinning

__all__ = ["attention", "encoding", "losses", "rotations", "skinning"]
