"""Evaluation: the ActionBench protocol (gradient ICP, chamfer, CD-3D / CD-4D / CD-Motion), skinning statistics,
image metrics."""

from blarm_jax.eval.icp import Similarity, apply_similarity, axis_aligned_rotations, icp_align, squared_chamfer
from blarm_jax.eval.metrics import (CPU_PROTOCOL, Protocol, active_components_per_shape, active_components_per_vertex,
                                    cd_3d, cd_4d, cd_motion, chamfer, mask_iou, motion_chamfer, psnr, score_sequence,
                                    ssim)

__all__ = [
    "CPU_PROTOCOL", "Protocol", "Similarity", "active_components_per_shape", "active_components_per_vertex",
    "apply_similarity", "axis_aligned_rotations", "cd_3d", "cd_4d", "cd_motion", "chamfer", "icp_align",
    "mask_iou", "motion_chamfer", "psnr", "score_sequence", "squared_chamfer", "ssim",
]
