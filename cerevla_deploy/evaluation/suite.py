"""`cerevla-eval suite RUN_DIR ...`: Table I over a suite from one `cerevla-eval` run per task.

The paper reports a suite's success as the mean over its tasks, and the equal-suite mean over
suites. Each run folder holds one task's paired episodes (`episodes.parquet`, which names its task
and perception); the same modes must have run on each. A pair is (task, seed): R/H/Net, the
McNemar p and the governor's bootstrap interval are taken over every task's pairs together, with
the row references of a single run (`report.reference_of`, `governor_tests`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq

from cerevla_data.atomic import atomic_path, write_parquet
from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.runtime.modes import MODES
from cerevla_deploy.evaluation.report import (fmt, fmt_p, governor_markdown, governor_tests, markdown_table,
                                              paired_table, rhn_cell, title)

PAIR_STRIDE = 1_000_000  # the pooled table's seed: task number * stride + the run's seed


def read_run(folder: Path) -> tuple[str, str, pl.DataFrame]:
    path = folder / "episodes.parquet"
    if not path.is_file():
        raise InputError(folder, "has no episodes.parquet (not a finished `cerevla-eval` run)")
    meta = pq.read_schema(path).metadata or {}
    if b"cerevla.task" not in meta:
        raise InputError(path, "names no task (written before cerevla-eval recorded it: rerun that evaluation with --resume)")
    return meta[b"cerevla.task"].decode(), meta.get(b"cerevla.perception", b"").decode(), pl.read_parquet(path)


def pooled(runs: list[Path]) -> tuple[pl.DataFrame, list[str], list[str], str]:
    """Every run's episodes with `task` and `task_seed`, `seed` made unique per (task, seed)."""
    tasks, parts, modes, perception = [], [], None, None
    for i, folder in enumerate(runs):
        task, seen, episodes = read_run(folder)
        these = episodes.get_column("mode").unique(maintain_order=True).to_list()
        if task in tasks:
            raise InputError(folder, f"is a second run of {task}")
        if modes is not None and set(these) != set(modes):
            raise InputError(folder, f"ran modes {','.join(these)}, but {runs[0]} ran {','.join(modes)}")
        if perception is not None and seen != perception:
            raise InputError(folder, f"ran with perception {seen!r}, but {runs[0]} with {perception!r}")
        if episodes.get_column("seed").max() >= PAIR_STRIDE:
            raise InputError(folder, f"has seeds >= {PAIR_STRIDE}, which the pooled pairs cannot tell apart")
        modes, perception = modes or these, seen
        tasks.append(task)
        parts.append(episodes.with_columns(pl.lit(task).alias("task"), pl.col("seed").alias("task_seed"),
                                           pl.col("seed") + i * PAIR_STRIDE))
    return pl.concat(parts), tasks, modes, perception


def registry_order(modes: list[str]) -> list[str]:
    """Rows in the mode registry's order (a delayed row after its mode's undelayed one)."""
    order = list(MODES)

    def key(mode: str) -> tuple[int, int]:
        name, _, delay = mode.partition("@")
        return (order.index(name) if name in order else len(order), int(delay) if delay.isdigit() else 0)

    return sorted(modes, key=key)


def suite_of(task: str) -> str:
    return task.partition("/")[0] if "/" in task else task


def success_table(episodes: pl.DataFrame, tasks: list[str], modes: list[str]) -> dict[str, dict]:
    """Per mode: success % per task, per suite (the mean over its tasks) and the equal-suite mean."""
    by = episodes.group_by("mode", "task").agg((100 * pl.col("success").mean()).alias("s"))
    rate = {(m, t): s for m, t, s in by.iter_rows()}
    suites = list(dict.fromkeys(suite_of(t) for t in tasks))
    out = {}
    for m in modes:
        per_suite = {s: sum(rate[m, t] for t in tasks if suite_of(t) == s) / sum(suite_of(t) == s for t in tasks)
                     for s in suites}
        out[m] = {"tasks": {t: rate[m, t] for t in tasks}, "suites": per_suite,
                  "mean": sum(per_suite.values()) / len(per_suite)}
    return out


def suite_markdown(rates: dict[str, dict], table: pl.DataFrame, tasks: list[str]) -> str:
    suites = list(next(iter(rates.values()))["suites"])
    rows = []
    for r in table.iter_rows(named=True):
        rate = rates[r["mode"]]
        rows.append([title(r["mode"]), *(fmt(rate["tasks"][t], 1) for t in tasks),
                     *(fmt(rate["suites"][s], 1) for s in suites), *([fmt(rate["mean"], 1)] if len(suites) > 1 else []),
                     "--" if r["reference"] is None else title(r["reference"]), rhn_cell(r), fmt_p(r["mcnemar_p"]), str(r["n"])])
    header = ["Method", *(t.partition("/")[2] or t for t in tasks), *(f"{s} (mean)" for s in suites),
              *(["equal-suite mean"] if len(suites) > 1 else []), "Reference", "R/H/Net, all pairs", "McNemar p", "pairs"]
    return markdown_table(header, rows)


def handle(args: "SuiteConfig") -> dict:
    if not args.runs:
        raise InputError(None, "suite takes one cerevla-eval run folder per task")
    episodes, tasks, modes, perception = pooled(args.runs)
    modes = registry_order(modes)
    table = paired_table(episodes, modes)
    rates = success_table(episodes, tasks, modes)
    tests = governor_tests(episodes, modes)
    args.out.mkdir(parents=True, exist_ok=True)
    write_parquet(episodes.to_arrow(), args.out / "episodes.parquet")
    lines = ["# cerevla-eval suite report", "",
             f"- {len(tasks)} tasks: " + ", ".join(f"`{t}` ({f})" for t, f in zip(tasks, args.runs)),
             f"- perception: `{perception}`" + (" (a privileged STAND-IN: the simulator's object state)"
                                                 if perception == "truth" else ""), "",
             "## Table I over the suite", "", suite_markdown(rates, table, tasks), "",
             "Success in % per task and the mean over each suite's tasks; R/H/Net (in % of pairs, Net in points) and "
             "the exact McNemar p over every task's pairs together, a pair being one task's seed under the row and its "
             "reference (delayed rows against base at their delay, R = 10 rows against base at R = 10)."]
    if tests:
        lines += ["", "## The governor against FRR (mod), all pairs", "", governor_markdown(tests), "",
                  "Net 95 % CI: percentile bootstrap over the pooled pairs; McNemar p over the pooled discordant pairs."]
    with atomic_path(args.out / "report.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    if not args.json:
        print((args.out / "report.md").read_text())
    rows = {r.pop("mode"): {**r, **rates[m]} for m, r in zip(modes, table.to_dicts())}
    return {"report": str(args.out / "report.md"), "tasks": tasks, "runs": [str(r) for r in args.runs],
            "perception": perception, "modes": rows, "vs_frr_mod": tests}


@dataclass(kw_only=True)
class SuiteConfig(CommandConfig):
    runs: list[Path]  # `cerevla-eval` output folders, one per task, the same modes in each
    out: Path  # writes report.md and episodes.parquet (every task's episodes, with task and task_seed)

    POSITIONAL = ("runs",)


CONFIG = SuiteConfig
