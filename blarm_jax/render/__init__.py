"""Headless rendering: moderngl on an EGL context (Mesa llvmpipe on CPU, the GPU driver where there is one)."""

from blarm_jax.render.camera import Camera, framing_distance, look_at, look_at_matrix, orbit
from blarm_jax.render.renderer import (EGL_HINT, EGLUnavailableError, Renderer, default_renderer, get_context,
                                       render, render_sequence)

__all__ = [
    "Camera", "framing_distance", "look_at", "look_at_matrix", "orbit", "EGL_HINT", "EGLUnavailableError",
    "Renderer", "default_renderer", "get_context", "render", "render_sequence",
]
