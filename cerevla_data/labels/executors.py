"""Where episode shards are labelled: in this process, a local process pool, or Ray tasks.

Each worker process builds one Replayer (one MuJoCo model) and keeps it. Results come back to
the caller, which writes the shards, so the output does not depend on who computed what.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Iterator

from cerevla_data.errors import InputError
from cerevla_data.labels.replay import EnvReplayer, LabelConfig, Replayer, label_episode, make_replayer

_REPLAYER: dict[str, Replayer | EnvReplayer] = {}


def _replayer(task: str) -> Replayer | EnvReplayer:
    if task not in _REPLAYER:
        _REPLAYER[task] = make_replayer(task)
    return _REPLAYER[task]


def run_shard(job: dict[str, Any]) -> tuple[int, dict]:
    cfg: LabelConfig = job["cfg"]
    out = label_episode(_replayer(cfg.task), job["arrays"], job["rows"], job["stages"], cfg)
    return job["episode_index"], out


def run_local(jobs: list[dict], workers: int) -> Iterator[tuple[int, dict]]:
    if not jobs:
        return
    if workers <= 1:
        yield from map(run_shard, jobs)
        return
    # spawn, not fork: the parent runs polars' thread pool, and forking threads can deadlock.
    ctx = multiprocessing.get_context("spawn")
    task = jobs[0]["cfg"].task
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_replayer, initargs=(task,)) as pool:
        # Keep a bounded number of shards in flight: episode arrays are not small.
        pending, todo = set(), iter(jobs)
        for job in todo:
            pending.add(pool.submit(run_shard, job))
            if len(pending) >= 2 * workers:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                yield from (f.result() for f in done)
        for f in pending:
            yield f.result()


def run_ray(jobs: list[dict], workers: int, address: str | None) -> Iterator[tuple[int, dict]]:
    try:
        import ray
    except ImportError:
        raise InputError(None, "--executor ray needs Ray: pip install -e .[ray]") from None
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    task = ray.remote(run_shard)
    pending = [task.remote(job) for job in jobs]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])
