"""The GL backend is chosen once, by importing cerevla_data, for every entry point: a headless
Linux machine renders with MUJOCO_GL unset and no display (GLFW there aborts the process)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cerevla_data import gl

ROOT = Path(__file__).resolve().parents[1]
# What a user's own script does: import the package, then render the twin's cameras.
USER_SCRIPT = """
import os
import cerevla_data
from cerevla_data.sim.render.cameras import TwinCameras
from cerevla_data.sim.twin import Twin
frames = TwinCameras(width=64, height=48).render(Twin().physics.data)
assert frames["front"].shape == (48, 64, 3) and frames["front"].any()
print(os.environ["MUJOCO_GL"])
"""


def _headless_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}


@pytest.mark.parametrize("env, libraries, expected", [
    ({}, {"EGL", "OSMesa"}, "egl"),
    ({}, {"OSMesa"}, "osmesa"),  # only OSMesa installed
    ({}, set(), "egl"),  # neither: EGL, whose failure gl_problem() names
    ({"MUJOCO_GL": "glfw"}, {"EGL"}, None),  # the user's choice stands
    ({"DISPLAY": ":0"}, {"EGL"}, None),  # a display: MuJoCo's own default
])
def test_headless_backend(monkeypatch, env, libraries, expected):
    for k in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setattr(gl, "find_library", lambda name: name if name in libraries else None)
    monkeypatch.setattr(gl.sys, "platform", "linux")
    assert gl.headless_backend() == expected


@pytest.mark.slow
def test_a_user_script_renders_with_mujoco_gl_unset_and_no_display(gl):
    done = subprocess.run([sys.executable, "-c", USER_SCRIPT], env=_headless_env(), cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() in ("egl", "osmesa")


def test_without_gl_rendering_is_one_line_and_state_only_work_goes_on(monkeypatch, tmp_path, capsys):
    """No working GL: a rendering command exits 2 with one line; a state-only one still runs."""
    import mujoco

    from cerevla_data.cli import main

    def no_gl(*args, **kwargs):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    assert main(["collect", "--mode", "base", "--episodes", "1", "--perception.source", "truth", "--cameras", "front",
                 "--out", str(tmp_path / "cams")]) == 2
    err = capsys.readouterr().err.strip()
    assert "offscreen rendering is unavailable" in err and "\n" not in err
    assert main(["collect", "--mode", "base", "--episodes", "1", "--perception.source", "truth", "--out",
                 str(tmp_path / "state")]) == 0


class _Gone(Exception):
    def __init__(self, err):
        super().__init__(f"EGL error {err:#x}")
        self.err = err


class _Renderer:  # what _close_renderer touches of a mujoco.Renderer
    def __init__(self, err):
        self._gl_context, self.err = None, err

    def close(self):
        raise _Gone(self.err)


def test_a_renderer_freed_after_its_display_is_gone_is_let_go():
    """A pool worker's exit may terminate the EGL display before the renderer's finalizer runs:
    that finalizer stays quiet (no 'Exception ignored' traceback per worker); any other GL error
    still surfaces."""
    from cerevla_data.sim.render.cameras import EGL_NOT_INITIALIZED, _close_renderer

    _close_renderer(_Renderer(EGL_NOT_INITIALIZED))
    with pytest.raises(_Gone):
        _close_renderer(_Renderer(0x3003))  # EGL_BAD_ALLOC
