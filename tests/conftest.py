"""Shared test fixtures and settings."""

import os

# Offscreen rendering on CPUs (MuJoCo); harmless for tests that never render.
os.environ.setdefault("MUJOCO_GL", "egl")
