"""Headless moderngl GGX renderer (GLSL resources in this package): see `GLRenderer`."""

from matview.render.gl.renderer import EGL_HINT, GLRenderer

__all__ = ["EGL_HINT", "GLRenderer"]
