"""Where blocks of anchors are labelled: in this process, a local process pool, or Ray tasks.

Inside a process the kernel runs a block's branches on its own threads (`mujoco.rollout`), so
one process uses the cores of one machine; processes and Ray are for going beyond it. Each
worker process builds one replayer (one MuJoCo model) and keeps it. Results come back to the
caller, which writes the shards, so the output does not depend on who computed what.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Iterable, Iterator

from cerevla_data.errors import InputError
from cerevla_data.labels.replay import LabelConfig, Replayer, label_anchors, make_replayer

_REPLAYERS: dict[tuple[str, int], Replayer] = {}


def cached_replayer(task: str, threads: int) -> Replayer:
    if (task, threads) not in _REPLAYERS:
        _REPLAYERS[(task, threads)] = make_replayer(task, threads)
    return _REPLAYERS[(task, threads)]


def run_block(job: dict[str, Any]) -> tuple[int, dict]:
    cfg: LabelConfig = job["cfg"]
    rep = cached_replayer(cfg.task, job["threads"])
    return job["block"], label_anchors(rep, job["states"], job["native"], job["nominal"], job["stages"], cfg)


def run_local(jobs: Iterable[dict], workers: int, task: str, threads: int) -> Iterator[tuple[int, dict]]:
    """Blocks in this process, or in `workers` spawned processes; `jobs` is consumed lazily."""
    if workers <= 1:
        yield from map(run_block, jobs)
        return
    # spawn, not fork: the parent runs polars' thread pool, and forking threads can deadlock.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=cached_replayer, initargs=(task, threads)) as pool:
        # Keep a bounded number of blocks in flight: their arrays are not small.
        pending = set()
        for job in jobs:
            pending.add(pool.submit(run_block, job))
            if len(pending) >= 2 * workers:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                yield from (f.result() for f in done)
        for f in pending:
            yield f.result()


def run_ray(jobs: Iterable[dict], workers: int, threads: int, address: str | None) -> Iterator[tuple[int, dict]]:
    try:
        import ray
    except ImportError:
        raise InputError(None, "--executor ray needs Ray: pip install -e .[ray]") from None
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers) * threads, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=threads)(run_block)
    pending = [task.remote(job) for job in jobs]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])
