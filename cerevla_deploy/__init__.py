"""CereVLA deploy: the governed control loop on SO-101 or the MuJoCo twin, MCAP run logs, evaluation."""

from cerevla_data.gl import use_headless_gl

# Before anything here imports mujoco: the twin's cameras render offscreen (EGL) on a headless
# Linux machine; a set MUJOCO_GL or a display is left alone.
use_headless_gl()
