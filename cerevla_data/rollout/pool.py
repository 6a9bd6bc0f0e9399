"""Where episodes run (`cerevla-eval`, `collect`, `calibrate-error-model`): in this process, a local
process pool, or Ray tasks.

Each worker process builds one episode worker (the env, the view, the models) from the run's
config the first time it is handed that config, and keeps it; results come back to the caller
in the order they finish and the caller orders them (by mode and seed), so what it writes does
not depend on who ran what, how many workers there were or which executor ran them (only
measured wall times vary). On Ray the config travels once, as an object in the object store; models and datasets
are read by path, so every node must see the paths the command names (a shared filesystem). A
Ray task whose worker process dies is resubmitted, up to `RETRIES` times per episode, and the
run reports each retry (`Retries.jobs`).
"""

from __future__ import annotations

import sys
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any, Callable, Iterable, Iterator

from cerevla_data.errors import InputError

EXECUTORS = ("local", "ray")
RETRIES = 3  # resubmissions of one episode whose Ray worker died

Job = tuple[str, int]  # (mode, seed)
_cached: tuple[Any, Any] | None = None  # (config, worker) of this process


def _worker_for(factory: Callable, cfg) -> Any:
    global _cached
    if _cached is None or _cached[0] != cfg:
        _cached = (cfg, factory(cfg))
    return _cached[1]


def _episode(factory: Callable, cfg, job: Job) -> dict:
    return _worker_for(factory, cfg).run(*job)


@dataclass
class Retries:
    """Episodes resubmitted after their worker died (Ray), in the order it happened."""

    jobs: list[Job] = field(default_factory=list)


def run_local(factory: Callable, cfg, jobs: list[Job], workers: int, stack: ExitStack) -> Iterator[Any]:
    """In this process (workers = 1) or in `workers` spawned processes (spawn, not fork: the parent
    runs polars' thread pool)."""
    if workers == 1:
        return (_episode(factory, cfg, job) for job in jobs)
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_worker_for,
                               initargs=(factory, cfg))
    stack.callback(pool.shutdown, cancel_futures=True)  # an interruption does not run the queued jobs
    return pool.map(_episode, [factory] * len(jobs), [cfg] * len(jobs), jobs)


def run_ray(factory: Callable, cfg, jobs: list[Job], workers: int, address: str | None,
            retries: Retries, prog: str) -> Iterator[Any]:
    """On a Ray cluster (`address`) or a local Ray with `workers` CPUs, one CPU per episode."""
    try:
        import ray
        from ray.exceptions import NodeDiedError, WorkerCrashedError
    except ImportError:
        raise InputError(None, "--executor ray needs Ray: pip install -e .[ray]") from None
    if not ray.is_initialized():
        options = {"address": address} if address else {"num_cpus": workers}
        ray.init(**options, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1, max_retries=0)(_episode)  # retried here, so the run can say so
    config = ray.put(cfg)
    pending = {task.remote(factory, config, job): (job, 0) for job in jobs}
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            job, tries = pending.pop(ref)
            try:
                row = ray.get(ref)
            except (WorkerCrashedError, NodeDiedError) as err:
                if tries >= RETRIES:
                    raise InputError(None, f"episode {job[0]} seed {job[1]}: its Ray worker died {tries + 1} times "
                                           f"({type(err).__name__})") from None
                retries.jobs.append(job)
                print(f"{prog}: the Ray worker running {job[0]} seed {job[1]} died; resubmitted",
                      file=sys.stderr)
                pending[task.remote(factory, config, job)] = (job, tries + 1)
                continue
            yield row
    finally:
        for ref in pending:  # an interruption does not leave episodes running
            ray.cancel(ref, force=True)


def run_episodes(factory: Callable, cfg, jobs: Iterable[Job], workers: int, executor: str, address: str | None,
                 stack: ExitStack, retries: Retries, prog: str = "cerevla") -> Iterator[Any]:
    """The results of `jobs` as they finish. `factory(cfg)` builds a process's worker, whose
    `run(mode, seed)` returns one episode's result (picklable); it must be importable by name (a
    module-level class or function) for the pool and Ray to send it."""
    if executor not in EXECUTORS:
        raise InputError(None, f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if address and executor != "ray":
        raise InputError(None, "--address names a Ray cluster: it needs --executor ray")
    jobs = list(jobs)
    if workers < 1:
        raise InputError(None, f"--workers must be at least 1, got {workers}")
    if executor == "ray":
        return run_ray(factory, cfg, jobs, workers, address, retries, prog)
    return run_local(factory, cfg, jobs, workers, stack)


def add_executor_flags(parser, what: str = "episodes") -> None:
    """`--workers`, `--executor`, `--address`, spelled alike by every command that runs episodes."""
    parser.add_argument("--workers", type=int, default=1, help=f"processes running {what} (spawn; one env each), "
                                                               "or the CPUs of a local Ray")
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="local: this process or a process pool; ray: Ray tasks (one CPU per episode; the same output)")
    parser.add_argument("--address", help="a Ray cluster to run on (--executor ray; default: start a local Ray with "
                                          "--workers CPUs); every node must see the artifact paths")
