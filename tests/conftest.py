"""Shared test set-up: headless rendering on the CPU unless the caller chose a backend."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
