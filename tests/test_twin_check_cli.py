"""`cerevla-data twin-check --json`: exact restore (0.0) and positive rates."""

from __future__ import annotations

import json

from cerevla_data.cli import main


def test_twin_check_json(capsys):
    assert main(["twin-check", "--anchors", "4", "--seed", "2", "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["exact"] is True
    assert s["max_abs_diff_restore"] == 0.0 and s["max_abs_diff_replay_from_start"] == 0.0
    assert s["anchors"] == 4 and s["physics_steps_per_s"] > 0 and s["control_ticks_per_s"] > 0
    assert s["restore_us"] > 0


def test_unknown_task_is_one_line(capsys):
    assert main(["twin-check", "--task", "nope"]) == 2
    assert "unknown task" in capsys.readouterr().err
