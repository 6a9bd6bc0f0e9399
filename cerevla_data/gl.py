"""Offscreen OpenGL for the twin's cameras, decided once, when `cerevla_data` is first imported
(it imports nothing heavy: it must run before mujoco).

MuJoCo picks its GL backend from `MUJOCO_GL` when it is first imported. On a Linux machine
without a display GLFW (its default) aborts the process, and the backends that work are EGL
(Debian: libegl1 libgl1-mesa-dri; Mesa's llvmpipe renders on the CPU) and OSMesa (libosmesa6).
So every tool, benchmark, the gym env and a user's own `import cerevla_data` default to EGL
there, OSMesa where only it is installed; a set `MUJOCO_GL` or a display is left alone.
"""

from __future__ import annotations

import os
import sys
from ctypes.util import find_library


def headless_backend() -> str | None:
    """The MUJOCO_GL this process should default to: None where the user set one or a display exists."""
    if not sys.platform.startswith("linux") or "MUJOCO_GL" in os.environ:
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    # EGL unless only OSMesa is there; with neither, EGL's failure is what gl_problem() names.
    return "osmesa" if find_library("EGL") is None and find_library("OSMesa") is not None else "egl"


def use_headless_gl() -> None:
    """Default MUJOCO_GL (see `headless_backend`); only effective before `import mujoco`."""
    backend = headless_backend()
    if backend is not None:
        os.environ["MUJOCO_GL"] = backend


def gl_problem() -> str | None:
    """None when offscreen rendering works in this process, else one line saying why not."""
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        with mujoco.Renderer(model, 8, 8) as renderer:
            renderer.render()
    except Exception as err:  # no GL library, no display, bad MUJOCO_GL
        backend = os.environ.get("MUJOCO_GL", "(unset)")
        return (f"offscreen rendering is unavailable (MUJOCO_GL={backend}: {type(err).__name__}: {err}); it needs "
                "EGL (apt-get install libegl1 libgl1-mesa-dri) or OSMesa (libosmesa6) and MUJOCO_GL=egl|osmesa")
    return None
