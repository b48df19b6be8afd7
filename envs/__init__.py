"""Sumo-ant environments: the PettingZoo form (sumo_ant_v0) and the batched form (vector)."""

import os

# Headless by default: with no screen and no backend chosen, MuJoCo renders offscreen with OSMesa
# (Debian's libosmesa6, `make system-deps`). Set MUJOCO_GL yourself (egl on a GPU) to override.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "osmesa"
