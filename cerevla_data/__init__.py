"""CereVLA core: LeRobot episodes -> Parquet tables, the SO-101 MuJoCo twin, replay labelling.

Nothing here imports torch at import time (docs/architecture.md, section 1): this package must install and import on
Python 3.11 and 3.12, with numpy 1.26 or 2.x.
"""

from cerevla_data.gl import use_headless_gl

__version__ = "0.1.0"

# Before any module of the project imports mujoco: the twin's cameras render offscreen on a
# headless Linux machine (EGL, else OSMesa); a set MUJOCO_GL or a display is left alone.
use_headless_gl()
