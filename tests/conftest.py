"""Suite-wide set-up and policy.

- Headless OpenGL for the rendering tests, before anything imports mujoco.
- A skipped test fails the run (a skip is not a pass). Every extra the suite needs is declared
  in pyproject.toml and imported plainly, so a broken install is an error, not a quiet skip. Two
  skips are tolerated, each with its reason printed: a rendering test on a machine with no
  offscreen GL at all (the `gl` fixture; not in CI, `CEREVLA_CI=1`, where .ci/run installs GL),
  and the LIBERO tests outside the LIBERO venv (they run in `make test-libero` / CI's LIBERO step,
  where `CEREVLA_REQUIRE_LIBERO=1` makes a missing extra an error and a skip fails the step).
"""

from __future__ import annotations

import os
from functools import lru_cache

import pytest

from cerevla_data.gl import gl_problem  # importing cerevla_data picks the GL backend

NO_GL = "offscreen rendering is unavailable"
# The LIBERO tests run in their own venv (`make test-libero`; CI's LIBERO step sets
# CEREVLA_REQUIRE_LIBERO=1, where a missing extra is an error); elsewhere they skip, saying why.
NO_LIBERO = "LIBERO backend unavailable"

# sklearn's estimator checks skip their array-API input check unless this is set before scipy loads.
os.environ.setdefault("SCIPY_ARRAY_API", "1")

ALLOWED_SKIPS: dict[str, str] = {}

_skipped: list[tuple[str, str]] = []


@lru_cache(maxsize=1)
def _gl() -> str | None:
    return gl_problem()


@pytest.fixture(scope="session")
def gl() -> None:
    """Skips a rendering test, with the reason, only where no offscreen GL exists at all."""
    problem = _gl()
    if problem:
        pytest.skip(problem)


def _tolerated(reason: str) -> bool:
    if NO_LIBERO in reason:
        return os.environ.get("CEREVLA_REQUIRE_LIBERO") != "1"
    return NO_GL in reason and os.environ.get("CEREVLA_CI") != "1"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The demo's file first, then the other files with a slow test: xdist's loadfile schedule
    hands files out in this order, and a long file handed out last runs alone at the end (the
    demo did: ~8 of CI's minutes on one worker while the other idled)."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: (item.path.name != "test_demo.py", item.path not in slow))


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped and not hasattr(report, "wasxfail") and report.nodeid not in ALLOWED_SKIPS:
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        if not _tolerated(reason):
            _skipped.append((report.nodeid, reason))


def pytest_collectreport(report: pytest.CollectReport) -> None:
    if report.skipped:  # a module-level skip
        _skipped.append((report.nodeid, str(report.longrepr)))


def pytest_terminal_summary(terminalreporter) -> None:
    if _skipped:
        terminalreporter.section("skipped tests fail this run (tests/conftest.py)", red=True)
        for nodeid, reason in _skipped:
            terminalreporter.line(f"{nodeid}: {reason}")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _skipped and exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session")
def peer_models(tmp_path_factory) -> dict:
    """VLA-Corrector's dynamics model and FutureRTC's handoff predictor, fitted with the real
    commands (`train-dynamics`, `train-handoff`) on 6 nominal (base) twin episodes."""
    from cerevla_data.rollout.frames import frames_from_runs
    from cerevla_data.sim.twin import Twin
    from cerevla_models.cli import main as models_main

    root = tmp_path_factory.mktemp("peer_models")
    frames = root / "base_frames.parquet"
    frames_from_runs(Twin(), range(900, 906), "base").write_parquet(frames)
    out = {"frames": frames, "dynamics": root / "dynamics", "handoff": root / "handoff", "steps": 600}
    for command in ("dynamics", "handoff"):
        assert models_main([f"train-{command}", str(frames), "--out", str(out[command]), "--steps", "600", "--json"]) == 0
    return out
