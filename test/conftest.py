"""Shared test setup: headless rendering over EGL (set before anything imports OpenGL)."""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
