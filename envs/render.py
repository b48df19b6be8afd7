"""Offscreen frames of a MuJoCo scene, with the OpenGL backend chosen when the first frame is drawn.

Nothing but drawing a frame needs OpenGL: training, rollout workers, matches and tournaments import
``mujoco`` and step physics only. So the backend is picked here, lazily, not at import:

1. ``MUJOCO_GL`` if the user set it (``egl``, ``osmesa``, or ``glfw``/``glx`` for a window system);
2. else EGL, if an EGL context can be made on this machine (a GPU driver's EGL, or Mesa's);
3. else OSMesa (Debian's ``libosmesa6``: rendering on the CPU);
4. else a ``RenderBackendError`` that says which package or variable fixes it.

EGL is tried in a child process: PyOpenGL fixes its platform (``PYOPENGL_PLATFORM``) on its first
import, so a failed EGL attempt in this process would leave no way to fall back to OSMesa.
``mujoco.Renderer`` is not used because it takes the backend MuJoCo chose when it was imported
(with ``MUJOCO_GL`` unset: GLFW, which needs a display); ``OffscreenRenderer`` does the same
drawing calls with the context chosen here.

``python -m envs.render`` prints the backend this machine would use, or why there is none.
"""

from __future__ import annotations

import functools
import importlib
import os
import subprocess
import sys

import mujoco
import numpy as np

AUTOMATIC = ("egl", "osmesa")
"""The backends tried, in this order, when ``MUJOCO_GL`` is unset."""

MODULES = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa", "glfw": "mujoco.glfw", "glx": "mujoco.glfw"}
"""The MuJoCo module holding each backend's ``GLContext``."""

FIXES = {
    "egl": "EGL needs libEGL and a driver: a GPU's driver, or Debian's libegl1 and libegl-mesa0",
    "osmesa": "OSMesa needs Debian's libosmesa6: run `make system-deps` as root (apt-get install libosmesa6)",
    "glfw": "GLFW needs a window system: a DISPLAY (X11) or a Wayland session",
    "glx": "GLX needs an X11 DISPLAY",
}


class RenderBackendError(RuntimeError):
    """No OpenGL backend can draw offscreen frames here; the message says what fixes it."""


def backend_works(backend: str) -> str | None:
    """None if a ``backend`` context can be made in a fresh process, else the reason it cannot."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    code = f"from {MODULES[backend]} import GLContext\ncontext = GLContext(8, 8)\ncontext.make_current()"
    try:
        done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return "making a context took over 120 s"
    if done.returncode == 0:
        return None
    lines = done.stderr.strip().splitlines()
    return lines[-1] if lines else f"exit status {done.returncode}"


def choose_backend(user_setting: str | None, works=backend_works) -> str:
    """The backend to draw with: the user's ``MUJOCO_GL`` if set, else the first of ``AUTOMATIC`` that works.

    ``works(backend)`` returns None when the backend can make a context, else why not.
    """
    if user_setting is not None and user_setting.strip():
        setting = user_setting.strip().lower()
        if setting in ("disable", "disabled", "off", "false", "0"):
            raise RenderBackendError(
                f"MUJOCO_GL={user_setting} turns rendering off: unset it, or set it to egl or osmesa, to draw frames"
            )
        if setting in ("enable", "enabled", "on", "true", "1"):
            setting = "glfw"  # what MuJoCo makes of these on Linux
        if setting not in MODULES:
            raise RenderBackendError(
                f"MUJOCO_GL={user_setting} is not a backend of MuJoCo on Linux: "
                f"use one of {', '.join(MODULES)}, or unset it"
            )
        return setting
    reasons = []
    for backend in AUTOMATIC:
        reason = works(backend)
        if reason is None:
            return backend
        reasons.append(f"{backend}: {reason}")
    raise RenderBackendError(
        "no OpenGL backend can render offscreen here ("
        + "; ".join(reasons)
        + "). "
        + FIXES["osmesa"]
        + "; or, with a GPU, set MUJOCO_GL=egl ("
        + FIXES["egl"]
        + ")"
    )


@functools.cache
def gl_context_class() -> tuple[str, type]:
    """(backend, its ``GLContext`` class), chosen once per process on the first frame."""
    user_setting = os.environ.get("MUJOCO_GL")
    backend = choose_backend(user_setting)
    try:
        module = importlib.import_module(MODULES[backend])
    except Exception as error:  # noqa: BLE001  (PyOpenGL without its library fails in several ways)
        how = "MUJOCO_GL" if user_setting else "the automatic choice"
        raise RenderBackendError(
            f"{how} gives the {backend} backend, which cannot be loaded "
            f"({type(error).__name__}: {error}). {FIXES[backend]}"
        ) from error
    return backend, module.GLContext


class OffscreenRenderer:
    """(height, width, 3) uint8 frames of ``model`` from a free camera, drawn offscreen."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int, max_geom: int = 10_000):
        self._context = None  # made last: close() and __del__ free only what was made
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"a {width} x {height} frame is larger than the model's offscreen buffer "
                f"({model.vis.global_.offwidth} x {model.vis.global_.offheight})"
            )
        self.backend, context_class = gl_context_class()
        self._model = model
        try:  # PyOpenGL loads its library lazily: a missing one may first fail here
            self._gl = context_class(width, height)
        except Exception as error:  # noqa: BLE001  (as in gl_context_class)
            raise RenderBackendError(
                f"the {self.backend} backend cannot make an OpenGL context ({type(error).__name__}: {error}). "
                f"{FIXES.get(self.backend, '')}"
            ) from error
        self._gl.make_current()
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._pixels = np.empty((height, width, 3), dtype=np.uint8)
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)

    def render(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        """The frame of ``data`` seen from ``camera``."""
        if self._context is None:
            raise RuntimeError("render() after close()")
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self._model, data, self._option, self._perturb, camera, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._context)
        return np.flipud(self._pixels).copy()  # OpenGL's rows run bottom to top

    def close(self) -> None:
        """Free MuJoCo's GL resources (with their context current, as OpenGL needs), then the context."""
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

    def __del__(self) -> None:
        self.close()


def main() -> None:
    try:
        backend, _ = gl_context_class()
    except RenderBackendError as error:
        sys.exit(f"error: {error}")
    print(backend)


if __name__ == "__main__":
    main()
