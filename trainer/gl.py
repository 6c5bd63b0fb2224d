"""Pick the offscreen OpenGL backend before anything imports mujoco.

MuJoCo reads ``MUJOCO_GL`` once, at import time. Every module of ``trainer`` that touches
mujoco imports this one first, so the default (``egl``: Mesa's software EGL on a machine without
a GPU) is in place before the first ``import mujoco``.
"""

from __future__ import annotations

import os

SUPPORTED_BACKENDS = ("egl", "osmesa", "glfw")
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
elif os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


class RenderBackendError(RuntimeError):
    """No OpenGL backend could create an offscreen context."""


def make_renderer(model, height: int, width: int):
    """Return a ``mujoco.Renderer``, or raise ``RenderBackendError`` naming the fix."""
    import mujoco

    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # mujoco raises several types depending on the backend
        backend = os.environ.get("MUJOCO_GL")
        raise RenderBackendError(
            f"offscreen rendering failed with MUJOCO_GL={backend} ({exc}). Fix: install Mesa's EGL "
            "(apt-get install -y libegl1 libgl1) and set MUJOCO_GL=egl, or install libosmesa6 and "
            "set MUJOCO_GL=osmesa, before starting dipper."
        ) from exc
