"""`scripts/libero_table.sh` refuses bad arguments in one line before it runs anything (no LIBERO needed)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASK = "libero_goal/open_the_middle_drawer_of_the_cabinet"


@pytest.mark.parametrize("args, message", [
    (["--task", TASK, "--policy", "{tmp}", "--act"], "--policy DIR or --act, not both"),
    (["--task", TASK, "--policy", "{tmp}"], "no config.json (not a LeRobot policy folder)"),
    (["--policy", "{tmp}"], "--task libero_goal/<task> (or libero_10/<task>, or a comma list) or --suite S is required"),
    (["--task", TASK, "--suite", "libero_goal"], "--task or --suite, not both"),
    (["--suite", "libero_90"], "--suite libero_90: libero_goal or libero_10"),
    (["--task", f"{TASK},libero_goal/turn_on_the_stove", "--act"], "--act trains on one task's demos"),
    (["--task", TASK, "--nominal", "act"], "unknown argument --nominal"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path, args, message):
    out = tmp_path / "out"
    for script in ("libero_table.sh", "paper_table.sh") if "--suite" in args else ("libero_table.sh",):
        done = subprocess.run(["bash", f"scripts/{script}", *[a.format(tmp=tmp_path) for a in args], "--out", str(out)],
                              cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 2 and message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert not out.exists()


def test_a_training_stage_over_its_init_states_is_refused(tmp_path):
    done = subprocess.run(["bash", "scripts/libero_table.sh", "--task", TASK, "--out", str(tmp_path / "out")], cwd=ROOT,
                          env={"PATH": "/usr/bin:/bin", "N_DEMOS": "31"}, capture_output=True, text=True)
    assert done.returncode == 2 and "N_DEMOS=31" in done.stderr
