"""Sumo-ant environments: the PettingZoo form (sumo_ant_v0) and the batched form (vector).

Importing them loads no OpenGL: with ``MUJOCO_GL`` unset, the backend is chosen only when a frame
is drawn (``envs.render``). A ``MUJOCO_GL`` the user set makes MuJoCo load that backend when it is
imported; if its library is missing, PyOpenGL fails with an obscure error, made clear here.
"""

import os

try:
    import mujoco  # noqa: F401
except AttributeError as error:  # PyOpenGL found no library for the platform MUJOCO_GL asked for
    setting = os.environ.get("MUJOCO_GL")
    raise ImportError(
        f"MUJOCO_GL={setting} makes MuJoCo load that OpenGL backend at import, and its library cannot be "
        f"loaded ({error}). Install it (osmesa: Debian's libosmesa6, `make system-deps`), or unset "
        "MUJOCO_GL: nothing but rendering needs OpenGL, and the backend is then chosen on the first frame"
    ) from error
