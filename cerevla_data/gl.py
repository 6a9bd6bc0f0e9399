"""Offscreen OpenGL for the twin's cameras (imports nothing heavy: it must run before mujoco).

MuJoCo picks its GL backend from `MUJOCO_GL` when it is first imported. On a Linux machine
without a display the only backends that work are EGL (Debian: libegl1 libgl1-mesa-dri; Mesa's
llvmpipe renders on the CPU) and OSMesa (libosmesa6), so the command-line tools default to EGL there.
"""

from __future__ import annotations

import os
import sys


def use_headless_gl() -> None:
    """Default MUJOCO_GL to egl on Linux without a display; only effective before `import mujoco`."""
    if sys.platform.startswith("linux") and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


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
