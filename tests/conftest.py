"""Suite-wide policy: a skipped test fails the run (a skip is not a pass).

Every extra the suite needs is declared in pyproject.toml and imported plainly, so a broken
install is an error, not a quiet skip. A test that may legitimately skip goes in ALLOWED_SKIPS
with the reason, by node id.
"""

from __future__ import annotations

import os

import pytest

# sklearn's estimator checks skip their array-API input check unless this is set before scipy loads.
os.environ.setdefault("SCIPY_ARRAY_API", "1")

ALLOWED_SKIPS: dict[str, str] = {}

_skipped: list[tuple[str, str]] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped and not hasattr(report, "wasxfail") and report.nodeid not in ALLOWED_SKIPS:
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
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
