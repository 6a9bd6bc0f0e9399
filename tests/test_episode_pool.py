"""Episodes on Ray: cerevla-eval gives the process pool's table, and a Ray worker killed in the
middle of an episode changes nothing but the report's retry line; collect writes the same dataset."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import polars as pl
import pytest

from cerevla_data.config.parse import parse
from cerevla_deploy.evaluation.evaluate import EvaluateConfig, handle

pytestmark = pytest.mark.slow
TIMING = ("overhead_ms", "overhead_p50_ms")  # measured wall time: the only columns that may differ


def _eval(out: Path, *extra: str) -> tuple[dict, pl.DataFrame]:
    argv = ["--modes", "base,frr", "--residual.type=noisy_expert", "--perception.source", "truth", "--episodes", "3",
            "--seed", "20", "--out", str(out), "--json", *extra]
    summary = handle(parse(EvaluateConfig, argv, "cerevla-eval"))
    return summary, pl.read_parquet(out / "episodes.parquet").drop(TIMING)


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")  # the `ray` extra is in the test install: a missing one fails the run
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _kill_first_episode_worker(stop: threading.Event, killed: list[int]) -> None:
    """SIGKILL the first Ray worker process seen running an episode (its title is `ray::_episode`)."""
    while not stop.is_set() and not killed:
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::_episode"):
                time.sleep(0.5)  # in the middle of the episode
                os.kill(int(pid), signal.SIGKILL)
                killed.append(int(pid))
                return
        time.sleep(0.05)


def test_ray_gives_the_pools_table_and_survives_a_killed_worker(tmp_path, ray_local):
    summary, pool = _eval(tmp_path / "pool", "--workers", "2")
    ray_summary, on_ray = _eval(tmp_path / "ray", "--workers", "2", "--executor", "ray")
    assert on_ray.equals(pool) and ray_summary["executor"] == "ray" and ray_summary["retried"] == []
    assert summary["modes"] == ray_summary["modes"]  # Table I alike

    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_first_episode_worker, args=(stop, killed))
    killer.start()
    try:
        killed_summary, after_kill = _eval(tmp_path / "killed", "--executor", "ray")
    finally:
        stop.set()
        killer.join()
    assert killed, "no Ray episode worker was seen to kill"
    assert after_kill.equals(pool)
    assert len(killed_summary["retried"]) == 1
    assert "resubmitted after their worker died" in (tmp_path / "killed" / "report.md").read_text()


def test_address_without_ray_is_one_line(tmp_path, capsys):
    from cerevla_deploy.evaluation.cli import main

    assert main(["--modes", "base", "--episodes", "1", "--perception.source", "truth", "--address", "ray://x:10001",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--address names a Ray cluster: it needs --executor ray" in err and "\n" not in err


def test_collect_on_ray_writes_the_in_process_dataset(tmp_path, ray_local):
    from test_collect import _collect, _data

    _collect(tmp_path / "here")
    summary = _collect(tmp_path / "ray", "--executor", "ray", "--workers", "2")
    assert summary["executor"] == "ray" and summary["retried"] == []
    assert _data(tmp_path / "ray").equals(_data(tmp_path / "here"))
