"""The collect job: seeded twin episodes under one execution mode -> a LeRobot v3.0 dataset.

Episode i runs seed `seed + i`. Episodes are written in batches of `commit_every`; each batch
is written into a staging copy next to the output (meta copied, existing data files
hard-linked: LeRobot's `resume` only ever writes new data files), finalized, and then swapped
in by rename. A killed run therefore leaves the last committed dataset intact, and `--resume`
continues after its episodes without redoing them.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import tempfile
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from importlib.metadata import version
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from tqdm import tqdm

import cerevla_data
from cerevla_data.atomic import write_json
from cerevla_data.sim.layout import RECORD_IMAGE_SIZE, layout_of
from cerevla_data.collect.writer import (EpisodeWriter, features, lerobot_version,
                                         twin_cameras)
from cerevla_data.errors import InputError
from cerevla_data.rollout.pool import Retries, run_episodes
from cerevla_data.rollout.runner import EpisodeResult, Runner
from cerevla_data.runtime.modes import COLLECT_MODES, GOVERNED_MODES, MODES
from cerevla_data.runtime.sources import describe, governed_evaluator, make_nominal, policy_env_options
from cerevla_data.sim.backends import check_task, make_env
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.policies.base import CHUNK
from cerevla_data.sim.view import PERCEPTION_DEFAULT, TwinView, check_source

SIDECAR = "meta/cerevla.json"
FORMAT = "cerevla.collect/1"
# What a resumed dataset must share with the run that continues it.
SPEC_KEYS = ("format", "task", "mode", "seed", "residual", "perception", "cameras", "governor", "policy")


@dataclass(frozen=True)
class CollectConfig:
    """What a worker process needs to run a collection's episodes (models are read by path)."""

    task: str
    residual: str | None
    perception: str
    cameras: tuple[str, ...]
    h5: str | None
    thresholds: str | None
    mode: str
    policy: str | None = None  # a LeRobot policy folder as the nominal (else the scripted stand-in)
    device: str = "cpu"
    image_size: int | None = None  # LIBERO's camera frames (square; None: the env's default)


def env_options(cfg: CollectConfig) -> dict:
    """What a LIBERO env renders: the recorded cameras and the policy's (the twin renders afterwards)."""
    if not is_libero_name(cfg.task):
        return {}
    wanted = policy_env_options(cfg.policy, cfg.task)
    if cfg.cameras and wanted.get("cameras", tuple(cfg.cameras)) != tuple(cfg.cameras):
        raise InputError(cfg.policy, f"the policy reads cameras {', '.join(wanted['cameras'])}; --cameras "
                                     f"{','.join(cfg.cameras)} would record others")
    if cfg.image_size is not None and wanted.get("image_size", cfg.image_size) != cfg.image_size:
        raise InputError(cfg.policy, f"the policy reads {wanted['image_size']}-pixel frames, --image_size says "
                                     f"{cfg.image_size}")
    if not (cfg.cameras or wanted):
        return {}
    # a policy's cameras are rendered for it, recorded only when --cameras asks
    options = {"cameras": tuple(cfg.cameras), **wanted, "record": tuple(cfg.cameras)}
    if cfg.image_size is not None:
        options.setdefault("image_size", cfg.image_size)
    return options


class Episodes:
    """The env, its view, the residual and the consequence layer of one collection: built once per
    process (`cerevla_data.rollout.pool`), `run(mode, seed)` -> the recorded episode."""

    def __init__(self, cfg: CollectConfig):
        libero = is_libero_name(cfg.task)
        self.env = make_env(cfg.task, **env_options(cfg))
        self.view = None if libero else TwinView(self.env, cfg.perception)
        nominal = make_nominal(cfg.policy, self.env, cfg.device) if cfg.policy else None
        source = getattr(self.view, "source", "truth")
        self.evaluator, self.governor = (governed_evaluator(cfg.h5, cfg.thresholds, cfg.mode, source, cfg.task)
                                         if cfg.h5 else (None, None))
        self.runner = Runner(self.env, cfg.residual if MODES[cfg.mode].residual else None, view=self.view,
                             evaluator=self.evaluator, nominal=nominal)

    def run(self, mode: str, seed: int) -> EpisodeResult:
        return self.runner.run(seed, mode, record=True)


def _results(local: Episodes, cfg: CollectConfig, seeds: range, workers: int, executor: str, address: str | None,
             stack: ExitStack, retries: Retries) -> Iterator[EpisodeResult]:
    """The episodes of `seeds` in seed order, however many processes run them."""
    if workers == 1 and executor == "local":  # this process, with the episodes object already built
        yield from (local.run(cfg.mode, s) for s in seeds)
        return
    done: dict[int, EpisodeResult] = {}
    results = run_episodes(Episodes, cfg, [(cfg.mode, s) for s in seeds], workers, executor, address, stack, retries,
                           "cerevla-data collect")
    for s in seeds:
        while s not in done:
            result = next(results)
            done[result.seed] = result
        yield done.pop(s)


def _spec(task: str, mode: str, seed: int, runner: Runner, layout, governor: dict | None,
          policy: str | None) -> dict[str, Any]:
    residual = describe(runner.residual) if MODES[mode].residual else None
    # LIBERO's view reads the simulator's object state: its perception is the truth stand-in.
    spec = {"format": FORMAT, "task": task, "mode": mode, "seed": seed, "residual": residual,
            "perception": getattr(runner.view, "source", "truth")}
    if governor is not None:  # a round of the label loop: what governed it, and which round it is
        spec.update(governor=governor, round=governor["round"])
    if policy:  # the nominal was this policy folder, not the scripted stand-in
        spec["policy"] = policy
    if layout.cameras:  # which cameras were recorded, at what size
        spec["cameras"] = {"names": list(layout.cameras), "width": layout.image_size[0], "height": layout.image_size[1]}
    return spec


def _check_args(task: str, mode: str, episodes: int, seed: int, commit_every: int, residual: str | None,
                h5: str | None) -> None:
    check_task(task)
    if mode not in COLLECT_MODES:
        raise InputError(None, f"unknown --mode {mode!r}; known: {', '.join(COLLECT_MODES)}")
    if MODES[mode].governed != (h5 is not None):
        raise InputError(None, f"--mode {mode} needs --h5 (a governed collection)" if MODES[mode].governed
                         else f"--h5 governs a governed mode ({', '.join(GOVERNED_MODES)}), not --mode {mode}")
    if MODES[mode].residual and not residual:
        raise InputError(None, f"--mode {mode} needs a residual: --residual.type=frr --residual.path=DIR (a trained FRR) "
                               "or --residual.type=noisy_expert (the stand-in)")
    if episodes < 1 or seed < 0 or commit_every < 1:
        raise InputError(None, "--episodes and --commit_every must be >= 1 and --seed >= 0")


def _old(out: Path) -> Path:
    return out.with_name(f".{out.name}.old")


def _recover(out: Path) -> None:
    """Clean up after a killed run: drop its staging dirs, finish an interrupted `_swap`."""
    for stage in out.parent.glob(f"{glob.escape(f'.{out.name}.')}*.partial"):
        shutil.rmtree(stage)
    old = _old(out)
    if old.exists():
        if out.exists():
            shutil.rmtree(old)
        else:
            os.replace(old, out)


def _swap(out: Path, new: Path) -> None:
    old = _old(out)
    if out.exists():
        os.replace(out, old)
    os.replace(new, out)
    shutil.rmtree(old, ignore_errors=True)


def _link_copy(src: Path, dst: Path) -> None:
    """Copy a dataset, hard-linking its data files (never rewritten by LeRobot) where possible."""
    data = src / "data"

    def copy(s: str, d: str) -> str:
        if Path(s).is_relative_to(data):
            try:
                os.link(s, d)
                return d
            except OSError:
                pass
        return shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=copy)


@contextmanager
def _staged(out: Path, copy_existing: bool) -> Iterator[Path]:
    """A dataset root next to `out`; swapped onto `out` on clean exit, removed otherwise."""
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    root = stage / "dataset"
    try:
        if copy_existing:
            _link_copy(out, root)
        yield root
        _swap(out, root)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _load_existing(out: Path, spec: dict[str, Any]) -> dict[str, Any]:
    """The sidecar of a dataset being resumed, checked against this run's spec and info.json."""
    path = out / SIDECAR
    if not path.is_file():
        raise InputError(out, f"cannot --resume: no {SIDECAR} (not a finalized `cerevla-data collect` dataset)")
    try:
        meta = json.loads(path.read_text())
        total = json.loads((out / "meta/info.json").read_text())["total_episodes"]
    except (OSError, ValueError, KeyError) as err:
        raise InputError(out, f"cannot --resume: unreadable metadata ({err})") from None
    for key in SPEC_KEYS:
        if meta.get(key) != spec.get(key):
            raise InputError(path, f"cannot --resume: dataset has {key}={meta.get(key)!r}, this run {spec.get(key)!r}")
    if total != len(meta["episodes"]):
        raise InputError(path, f"lists {len(meta['episodes'])} episodes, meta/info.json has {total}")
    return meta


def _sidecar(spec: dict[str, Any], repo_id: str, instruction: str, done: list[dict[str, Any]], fps: int) -> dict[str, Any]:
    return {
        **spec,
        "repo_id": repo_id,
        "instruction": instruction,
        "fps": fps,
        "episode_seed": "seed + episode_index",
        "action_precision": "float32 (executed as recorded)",
        "versions": {"cerevla": cerevla_data.__version__, "lerobot": lerobot_version(), "mujoco": version("mujoco")},
        "episodes": done,
    }


def collect(task: str, mode: str, episodes: int, seed: int, out: str | Path, resume: bool = False,
            commit_every: int = 50, residual: str | None = None, cameras: Sequence[str] = (),
            image_size: tuple[int, int] | None = None, perception: str = PERCEPTION_DEFAULT,
            h5: str | None = None, thresholds: str | None = None, workers: int = 1, executor: str = "local",
            address: str | None = None, policy: str | None = None, device: str = "cpu") -> dict[str, Any]:
    """Collect until `out` holds `episodes` episodes; returns the summary dict. `residual` is a
    residual spec (`frr:DIR`, `noisy_expert`), needed by the frr modes. `cameras` (e.g.
    ("front", "wrist")) adds the twin's rendered camera videos at `image_size` (w, h; None: the
    backend's default; LIBERO renders square frames while it runs). `policy` (a LeRobot policy
    folder, on `device`) replaces the scripted nominal.
    `perception` is the robot's view of the orange (`cerevla_data.sim.view`). A governed mode
    (`cerevla`, ...) runs the consequence layer of `h5` with that mode's `thresholds`. Episodes
    run on `workers` processes or Ray (`executor`, `address`) and are written in seed order, so
    the dataset is the same for any of them."""
    started = time.perf_counter()
    _check_args(task, mode, episodes, seed, commit_every, residual, h5)
    check_source(perception)
    libero = is_libero_name(task)
    if libero and image_size is not None and image_size[0] != image_size[1]:
        raise InputError(None, f"--image_size {image_size[0]}x{image_size[1]}: LIBERO renders square frames")
    renderer = None if libero else twin_cameras(cameras, image_size or RECORD_IMAGE_SIZE)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _recover(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a directory")
    cfg = CollectConfig(task, residual, perception, tuple(cameras), h5, thresholds, mode, policy, device,
                        image_size[0] if libero and image_size else None)
    local = Episodes(cfg)
    env, runner = local.env, local.runner
    layout = layout_of(env)
    if libero:  # LIBERO renders its own cameras while it runs
        if cameras and tuple(cameras) != layout.cameras:
            raise InputError(None, f"--cameras: task {task!r} records {', '.join(layout.cameras) or 'no cameras'}")
    elif cameras:  # the twin's are rendered afterwards from the recorded states
        layout = replace(layout, cameras=tuple(cameras), image_size=tuple(image_size or RECORD_IMAGE_SIZE))
    spec = _spec(task, mode, seed, runner, layout, local.governor, policy)
    has_dataset = out.is_dir() and any(out.iterdir())
    if has_dataset and not resume:
        raise InputError(out, "exists and is not empty; pass --resume to continue it, or choose another --out")
    meta = _load_existing(out, spec) if has_dataset else None
    done: list[dict[str, Any]] = list(meta["episodes"]) if meta else []
    before = len(done)
    repo_id = meta["repo_id"] if meta else f"cerevla/{out.name}"

    instruction = env.task.instruction
    feats = features(env.physics.state_size, CHUNK * layout.action_dim, layout)
    new_frames = 0
    retries = Retries()
    with ExitStack() as stack, tqdm(total=episodes, initial=min(len(done), episodes), unit="episode",
                                    desc=f"collect {mode}", disable=None) as bar:
        results = _results(local, cfg, range(seed + len(done), seed + episodes), workers, executor, address, stack,
                           retries)
        for start in range(len(done), episodes, commit_every):
            with _staged(out, copy_existing=has_dataset) as root:
                writer = EpisodeWriter(root, repo_id, None if has_dataset else feats, layout, renderer)
                for i in range(start, min(start + commit_every, episodes)):
                    result = next(results)
                    frames = writer.write(result, instruction)
                    done.append({"episode_index": i, "seed": seed + i, "success": result.success, "frames": frames})
                    new_frames += frames
                    bar.update()
                    bar.set_postfix(success=f"{np.mean([e['success'] for e in done]):.2f}")
                writer.finalize()
                write_json(_sidecar(spec, repo_id, instruction, done, layout.fps), root / SIDECAR)
            has_dataset = True

    seconds = time.perf_counter() - started
    successes = sum(e["success"] for e in done)
    return {
        "out": str(out),
        "task": task,
        "mode": mode,
        "episodes": len(done),
        "new_episodes": len(done) - before,
        "frames": sum(e["frames"] for e in done),
        "new_frames": new_frames,
        "successes": successes,
        "executor": executor,
        "retried": [list(j) for j in retries.jobs],
        "success_rate": round(successes / len(done), 4),
        "seconds": round(seconds, 3),
        "frames_per_s": round(new_frames / seconds, 1),
    }
