"""Shared test setup: headless rendering over EGL (set before anything imports OpenGL), and a
level-of-detail cache of the test session's own (not the user's ~/.cache)."""
import os
import tempfile

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("MCLOC_CACHE_DIR", tempfile.mkdtemp(prefix="mcloc-test-cache-"))
