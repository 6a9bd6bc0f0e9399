"""Shared test set-up: headless OpenGL for the rendering tests (before anything imports mujoco)."""

from __future__ import annotations

from functools import lru_cache

import pytest

from cerevla_data.gl import gl_problem, use_headless_gl

use_headless_gl()


@lru_cache(maxsize=1)
def _gl() -> str | None:
    return gl_problem()


@pytest.fixture(scope="session")
def gl() -> None:
    """Skips a rendering test, with the reason, only where no offscreen GL exists at all."""
    problem = _gl()
    if problem:
        pytest.skip(problem)
