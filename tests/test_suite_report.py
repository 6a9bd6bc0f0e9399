"""`cerevla-eval suite`: one Table I over per-task runs, pairs pooled as (task, seed)."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq

from cerevla_deploy.evaluation.cli import main
from cerevla_models.metrics import mcnemar_exact


def _run(root: Path, task: str, outcomes: dict[str, list[bool]], perception: str = "truth") -> Path:
    """A run folder as `cerevla-eval` leaves it: episodes.parquet naming its task and perception."""
    folder = root / task.replace("/", "__")
    folder.mkdir(parents=True)
    rows = [{"mode": m, "seed": 30 + i, "success": ok, "ticks": 100, "vetoes": 0}
            for m, oks in outcomes.items() for i, ok in enumerate(oks)]
    table = pl.DataFrame(rows).to_arrow()
    pq.write_table(table.replace_schema_metadata({"cerevla.task": task, "cerevla.perception": perception}),
                   folder / "episodes.parquet")
    return folder


def _suite(argv: list[str], capsys) -> tuple[int, dict | None, str]:
    rc = main(["suite", *argv, "--json"])
    out = capsys.readouterr()
    return rc, json.loads(out.out.strip().splitlines()[-1]) if rc == 0 else None, out.err


def _rows(out: Path) -> list[str]:
    """Table I's method column in report.md, top to bottom."""
    table = (out / "report.md").read_text().split("## Table I")[1].split("\n\n")[1]
    return [line.split(" | ")[0].removeprefix("| ") for line in table.splitlines()[2:]]


def test_rates_per_task_suite_means_and_pooled_pairs(tmp_path, capsys):
    T, F = True, False
    a = _run(tmp_path, "libero_goal/a", {"base": [T, F, F, T], "frr_mod": [F, F, F, T], "cerevla": [T, T, F, T]})
    b = _run(tmp_path, "libero_goal/b", {"base": [T, T], "frr_mod": [T, F], "cerevla": [T, F]})
    c = _run(tmp_path, "libero_10/c", {"base": [F, F], "frr_mod": [T, T], "cerevla": [T, F]})
    rc, s, _ = _suite([str(a), str(b), str(c), "--out", str(tmp_path / "suite")], capsys)
    assert rc == 0 and s["tasks"] == ["libero_goal/a", "libero_goal/b", "libero_10/c"]
    assert _rows(tmp_path / "suite") == ["Base", "FRR (modulation variant)", "CereVLA"]  # the registry's order
    a2 = _run(tmp_path / "2", "libero_goal/a", {"cerevla": [T], "base@2": [T], "base": [T]})
    b2 = _run(tmp_path / "2", "libero_goal/b", {"base": [F], "cerevla": [T], "base@2": [T]})
    assert _suite([str(a2), str(b2), "--out", str(tmp_path / "suite2")], capsys)[0] == 0
    assert _rows(tmp_path / "suite2")[:2] == ["Base", "Base (d = 2, uncompensated)"] and _rows(tmp_path / "suite2")[2] == "CereVLA"
    cerevla = s["modes"]["cerevla"]
    assert cerevla["tasks"] == {"libero_goal/a": 75.0, "libero_goal/b": 50.0, "libero_10/c": 50.0}
    assert cerevla["suites"] == {"libero_goal": 62.5, "libero_10": 50.0} and cerevla["mean"] == 56.25
    # against base over all 8 pairs: recovered a1, c0, harmed b1; seeds repeat across tasks yet stay apart
    assert (cerevla["n"], cerevla["n01"], cerevla["n10"]) == (8, 2, 1)
    assert cerevla["mcnemar_p"] == mcnemar_exact(2, 1)
    assert s["modes"]["frr_mod"]["mean"] == (25 + 50) / 2 / 2 + 100 / 2
    gov = s["vs_frr_mod"]["cerevla"]  # against frr_mod: recovered a0, a1; harmed c1
    assert (gov["n"], gov["n01"], gov["n10"]) == (8, 2, 1) and gov["net_low"] <= gov["net"] <= gov["net_high"]
    pooled = pl.read_parquet(tmp_path / "suite" / "episodes.parquet")
    assert pooled.height == 24 and pooled.select("task", "task_seed").unique().height == 8
    report = (tmp_path / "suite" / "report.md").read_text()
    assert "equal-suite mean" in report and "STAND-IN" in report


def test_a_run_that_does_not_fit_is_one_line(tmp_path, capsys):
    a = _run(tmp_path, "libero_goal/a", {"base": [True], "cerevla": [False]})
    other = _run(tmp_path / "x", "libero_goal/b", {"base": [True]})
    unnamed = tmp_path / "old"
    unnamed.mkdir()
    pq.write_table(pl.DataFrame({"mode": ["base"], "seed": [0], "success": [True]}).to_arrow(), unnamed / "episodes.parquet")
    for runs, expected in (([a, other], "ran modes base"), ([a, unnamed], "names no task"), ([a, a], "second run"),
                           ([a, tmp_path / "nowhere"], "no episodes.parquet")):
        rc, _, err = _suite([*map(str, runs), "--out", str(tmp_path / "suite")], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and expected in err, err
    assert not (tmp_path / "suite").exists()
