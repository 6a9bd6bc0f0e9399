"""`cerevla-eval`: paired evaluation of execution modes on the twin (paper, Tables I and II).

Every mode runs the same seeds S..S+N-1, so episode pairs share initial conditions. Episodes run
through the one tick step of `cerevla-deploy run` (`cerevla_data.runtime.tick.TickStep`, with
the same safety layer), so a seed and mode execute here what the deploy loop executes; `cerevla`
is native FRR governed per tick by `GovernedEvaluator` (`h1_only`, `h5_only`, `h1_h5`: the same
evaluator with a subset of the terms of eq:veto), and the comparison rows `vla_corrector`,
`future_rtc`, `rtc` (`NAME@D` for a delay of D ticks) take their parameters from the planning
flags (`--delay`, `--vla_corrector.*`, `--future_rtc.*`, `--rtc.*`). Episodes are independent and
seeded, so the table is the same for any `--workers` (only the measured overhead columns vary). Outputs in --out: episodes.parquet, report.md, success.png,
recovery_harm.png. A long run keeps its finished episodes in --out/episodes.partial.parquet;
`--resume` continues it (with the same flags; more --episodes extend it).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from cerevla_data.atomic import write_parquet
from cerevla_data.config.parse import CommandConfig
from cerevla_data.config.sections import (LEGACY, Executor, GovernorSection, PerceptionSection, Planning, PolicySection,
                                          ResidualConfig)
from cerevla_data.errors import InputError
from cerevla_data.labels.features import CF_LOG_EPS
from cerevla_data.rollout.pool import Retries, run_episodes
from cerevla_data.rollout.runner import Runner
from cerevla_data.runtime.modes import GATES, MODES, get_mode
from cerevla_data.runtime.planners import PlanningConfig, check_models, make_planner
from cerevla_data.runtime.sources import STAND_IN, bind, describe, make_nominal, make_residual, policy_env_options
from cerevla_data.seeds import parse, ranges, refuse_overlap, show
from cerevla_data.sim.backends import check_task, make_env, parts, robot_type_of
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.policies.nominal import NominalConfig
from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.view import PERCEPTION_DEFAULT, TwinView, check_source
from cerevla_data.tables import FEATURE_NAMES
from cerevla_deploy.evaluation.report import GOVERNED, write_report
from cerevla_models.consequence.evaluator import GovernedEvaluator
from cerevla_models.consequence.governor import GovernorConfig, veto_mask
from cerevla_models.consequence.thresholds import ThresholdsFile, governor_config, read_thresholds
from cerevla_models.h5.artifact import H5Scorer
from cerevla_models.h5.contract import contract_from_labels, disjoint
from cerevla_models.metrics import (LocalMetrics, acceleration_rms, action_d3_rms, command_jerk_proxy, eef_jerk_rms,
                                    execution_span, local_decision_metrics)
from cerevla_models.h5.labels import read_labels

EPISODE_SCHEMA = {
    "mode": pl.String, "seed": pl.Int64, "success": pl.Boolean, "ticks": pl.Int64, "vetoes": pl.Int64,
    "action_d3": pl.Float64, "eef_jerk": pl.Float64,
    "span_s": pl.Float64, "command_jerk": pl.Float64, "accel_rms": pl.Float64,  # Table III
    "overhead_ms": pl.Float64, "overhead_p50_ms": pl.Float64,  # evaluator wall time per tick: mean, median
    "replans": pl.Int64, "triggers": pl.Int64,  # nominal queries; VLA-Corrector triggers among them
}


@dataclass(frozen=True)
class EvalConfig:
    task: str
    residual: str
    h5: str | None
    h1: str | None
    governor: GovernorConfig  # the full governor's thresholds (cerevla)
    perception: str = PERCEPTION_DEFAULT  # the twin's view of the orange (LIBERO's view is the truth)
    policy: str | None = None  # a LeRobot policy folder as the nominal (else the scripted stand-in)
    device: str = "cpu"
    planning: PlanningConfig = PlanningConfig()
    rows: dict[str, GovernorConfig] | None = None  # a governed mode's own thresholds (Table II rows)

    def governor_for(self, mode: str) -> GovernorConfig:
        return (self.rows or {}).get(mode, self.governor)


class _Worker:
    """One twin and runner (the tick step of `cerevla-deploy run`) per process."""

    def __init__(self, cfg: EvalConfig):
        self.cfg = cfg
        self.twin = make_env(cfg.task, **policy_env_options(cfg.policy, cfg.task))
        self.evaluators: dict[tuple, GovernedEvaluator] = {}
        nominal = make_nominal(cfg.policy, self.twin, cfg.device) if cfg.policy else None
        view = None if is_libero_name(cfg.task) else TwinView(self.twin, cfg.perception)
        self.runner = Runner(self.twin, cfg.residual, nominal=nominal, evaluator=self.evaluator(GATES, cfg.governor),
                             view=view)

    def evaluator(self, gates: tuple[str, ...], config: GovernorConfig) -> GovernedEvaluator | None:
        """The consequence layer applying `gates` of eq:veto with `config` (built once per pair)."""
        if not self.cfg.h5:
            return None
        key = (gates, config)
        if key not in self.evaluators:
            ev = GovernedEvaluator.load(self.cfg.h5, self.cfg.h1, config, perception=self.cfg.perception,
                                        task=self.cfg.task, gates=gates)
            ev.warm_up()  # keep one-time setup out of the first episode's overhead
            self.evaluators[key] = ev
        return self.evaluators[key]

    def episode(self, mode: str, seed: int, max_ticks: int | None = None):
        """One recorded episode of a mode (its planning parameters and gates from the config)."""
        m = get_mode(mode.partition("#")[0]).configured(self.cfg.planning)  # `cerevla#2`: a tune candidate
        check_models(m, self.cfg.planning)  # loads a strategy's models (once) before the episode
        if "torch" in sys.modules:  # small per-tick models: one thread each (measured: 0.4 ms vs 12 ms
            sys.modules["torch"].set_num_threads(1)  # a call with two threads on a loaded 2-core box)
        self.runner.evaluator = self.evaluator(m.gates, self.cfg.governor_for(mode))
        return self.runner.run(seed, m, record=True, record_expert=False, max_ticks=max_ticks)

    def run(self, mode: str, seed: int) -> dict:
        res = self.episode(mode, seed)
        log = res.log.arrays()
        overhead = res.evaluator_ms
        stamps = np.arange(res.ticks) * self.twin.control_dt
        return {
            "mode": mode, "seed": seed, "success": res.success, "ticks": res.ticks,
            "vetoes": res.counts["vetoes"],
            "action_d3": action_d3_rms(log["action"]),
            "eef_jerk": eef_jerk_rms(log["eef_pos"], self.twin.control_dt),
            "span_s": execution_span(stamps),
            "command_jerk": command_jerk_proxy(log["action"]),
            "accel_rms": acceleration_rms(_trajectory(self.twin, log["state"]), stamps),
            "overhead_ms": float(np.mean(overhead)) if overhead else None,
            "overhead_p50_ms": float(np.median(overhead)) if overhead else None,
            "replans": res.counts["replans"], "triggers": res.counts["triggers"],
        }


def _trajectory(env, states: np.ndarray) -> np.ndarray:
    """What Table III's acceleration RMS differentiates: the twin's joints in radians; where the
    state is an EEF pose (LIBERO), the EEF position in metres."""
    units = getattr(env, "units", None)
    return units.to_radians(states) if units is not None else states[:, :3]


PARTIAL = "episodes.partial.parquet"  # the finished episodes of a run in progress
FLUSH_S = 30.0  # how often the partial table is rewritten (and at an interruption)


def run_key(cfg: EvalConfig, modes: list[str]) -> str:
    """What finished episodes depend on besides their seed: the config and the modes (artifacts by
    path). A resumed run must match it."""
    text = json.dumps({"config": asdict(cfg), "modes": modes}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def finished_episodes(path: Path, key: str) -> pl.DataFrame:
    """The episodes a partial table holds, refused when another configuration wrote it."""
    try:
        meta = pq.read_schema(path).metadata or {}
        table = pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError, pa.ArrowException) as err:
        raise InputError(path, f"unreadable partial episodes table ({type(err).__name__}); delete it to start over") from None
    if meta.get(b"cerevla.eval_key", b"").decode() != key or table.schema != pl.Schema(EPISODE_SCHEMA):
        raise InputError(path, "was written by a run with other flags (modes, models, perception, thresholds); "
                               "rerun those flags, or delete it to start over")
    return table


def evaluate(cfg: EvalConfig, modes: list[str], seeds: Sequence[int], workers: int = 1,
             partial: Path | None = None, done: pl.DataFrame | None = None, executor: str = "local",
             address: str | None = None, retries: Retries | None = None) -> pl.DataFrame:
    """Per-episode outcomes of every (mode, seed), sorted by mode and seed. Episodes in `done` are
    kept, not rerun; with `partial`, what has finished is written there as the run goes. They run
    in this process, a local pool or on Ray (`cerevla_data.rollout.pool`); `retries` collects the episodes
    resubmitted after a Ray worker died."""
    done = pl.DataFrame(schema=EPISODE_SCHEMA) if done is None else done.filter(
        pl.col("mode").is_in(modes) & pl.col("seed").is_in(list(seeds)))
    have = set(zip(done["mode"], done["seed"]))
    jobs = [(m, s) for s in seeds for m in modes if (m, s) not in have]  # seed-major: progress covers the modes evenly
    bar = dict(total=len(jobs), desc="cerevla-eval", unit="ep", disable=None)
    rows: list[dict] = []
    key = run_key(cfg, modes)

    def table() -> pl.DataFrame:
        return pl.concat([done, pl.DataFrame(rows, schema=EPISODE_SCHEMA)])

    def flush() -> None:
        if partial is not None and rows:
            write_parquet(table().to_arrow(), partial, {"cerevla.eval_key": key})

    with ExitStack() as stack:
        results = run_episodes(_Worker, cfg, jobs, workers, executor, address, stack, retries or Retries(), "cerevla-eval")
        stack.callback(flush)  # what finished is kept, however the loop ends
        last = time.monotonic()
        for row in tqdm(results, **bar):
            rows.append(row)
            if time.monotonic() - last > FLUSH_S:
                flush()
                last = time.monotonic()
    return table().sort("mode", "seed")


def anchor_metrics(labels_path: Path, h5: str, config: GovernorConfig, thresholds: ThresholdsFile | None,
                   gates: tuple[str, ...] = GATES) -> LocalMetrics:
    """BR / HR / veto precision of eq:veto (its terms `gates`) on labelled anchors (d = 1 there:
    native != nominal), with episode-clustered intervals, refused when the anchors come from the
    frames that fitted H5 or chose the thresholds."""
    labels = read_labels(labels_path)
    scorer = H5Scorer.load(h5)
    disjoint(labels.path, ("fitted the H5 artifact", scorer.meta.get("contract")),
             ("chose the thresholds", None if thresholds is None else thresholds.anchors))
    x = labels.features
    q1, lc = x[:, FEATURE_NAMES.index("h1_score")], x[:, FEATURE_NAMES.index("log_cf_relation_norm")]
    veto = veto_mask(config, q1, scorer.score(x), np.exp(lc) - CF_LOG_EPS, gates=gates)
    return local_decision_metrics(labels.label, veto, labels.table.get_column("episode_index").to_numpy())


def _refuse_trained_on(seeds: Sequence[int], cfg: EvalConfig, contract: dict | None, thresholds: ThresholdsFile | None,
                       labels: Path | None) -> None:
    """One line, before any episode runs, when an artifact came from episodes of the evaluation's
    seeds: the H5's labels, the thresholds' anchors, the held-out labels, FRR's or the RSSM's
    training frames (each records its seeds)."""
    own = ranges(seeds)
    checks = [(cfg.h5, "the H5's training labels", (contract or {}).get("seeds"))]
    if thresholds is not None:
        checks.append((None, "the anchors that chose the thresholds", (thresholds.anchors or {}).get("seeds")))
        checks.append((None, "the closed-loop run that chose the thresholds", thresholds.tuned_on))
    if labels is not None:
        checks.append((labels, "these held-out labels", contract_from_labels(labels).get("seeds")))
    for spec in (cfg.residual, cfg.h1):
        kind, _, folder = (spec or "").partition(":")
        if kind in ("frr", "rssm") and (Path(folder) / "training.json").is_file():
            try:
                trained = json.loads((Path(folder) / "training.json").read_text()).get("seeds")
            except ValueError:
                trained = None
            checks.append((Path(folder) / "training.json", f"the {kind.upper()}'s training frames", trained))
    for path, what, other in checks:
        refuse_overlap(path, what, other, f"this evaluation (seeds {show(seeds)})", own)


def _h5_sources(contract: dict) -> str:
    """What the H5's training labels were collected with (its feature contract), stand-ins named."""
    residual, perception, collected = contract.get("residual"), contract.get("perception"), contract.get("collection")
    parts = []
    if collected:  # which policy the labels came from: the governed one, or another
        parts.append(f"mode `{collected['mode']}` (alpha {collected['alpha']}, round {collected['round']})")
    if residual:
        parts.append(f"residual `{residual['source']}`" + (" (STAND-IN)" if residual.get("stand_in") else ""))
    if perception:  # truth and the error model stand in; the estimator is what the arm has
        parts.append(f"perception `{perception}`" + (" (STAND-IN)" if perception != "estimator" else ""))
    return f"; fitted on labels collected with {', '.join(parts)}" if parts else ""


def _modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m.partition("@")[0] not in MODES]
    if unknown or not modes:
        raise InputError(None, f"--modes: unknown mode(s) {', '.join(unknown) or '(none given)'}; known: {', '.join(MODES)}")
    modes = [get_mode(m).name for m in modes]  # `NAME@D` checked and normalized (future_rtc@02 -> future_rtc@2)
    if len(set(modes)) != len(modes):
        raise InputError(None, f"--modes: a mode is repeated in {text!r}")
    return modes


def _planning(modes: list[str], planning: PlanningConfig, task: str) -> dict[str, dict]:
    """Check the comparison modes' delays and models (one line here, not in a worker) and say
    what each strategy runs with (the report records it)."""
    r = NominalConfig.replan_every
    out = {}
    for name in modes:
        m = get_mode(name).configured(planning)
        if m.delay is not None and not 0 <= m.delay <= r:
            raise InputError(None, f"--modes {name}: the delay must lie in 0..R = {r} ticks, got {m.delay}")
        check_models(m, planning, robot_type=robot_type_of(task))
        if m.planning != "schedule" or m.delay:
            out[name] = make_planner(m, None, m.replan_every or r).describe()
    return out


@dataclass(frozen=True)
class Prepared:
    """A run's checked configuration: what `handle` and `tune` share."""

    cfg: EvalConfig
    modes: list[str]
    governed: list[str]
    residual: dict | None  # `sources.describe` of the residual
    contract: dict | None  # the H5's feature contract
    thresholds: ThresholdsFile | None
    strategies: dict[str, dict]


def prepare(args: EvaluateConfig, modes: list[str]) -> Prepared:
    """Every check that can fail on the flags and artifacts, in one line each, before a worker starts."""
    check_task(args.task)
    if args.episodes < 1:
        raise InputError(None, f"--episodes must be >= 1, got {args.episodes}")
    residual = None
    if any(get_mode(m).residual for m in modes):
        if args.residual.spec is None:
            raise InputError(None, f"--modes {','.join(modes)} need a residual: --residual.type=frr --residual.path=DIR "
                                   f"(a trained FRR) or --residual.type={STAND_IN} (the stand-in)")
        env = make_env(args.task)
        source = make_residual(args.residual.spec, parts(env).expert)  # one line here, not in a worker
        bind(source, robot_type_of(args.task), env.task.instruction)
        residual = describe(source)
    h5 = args.h5 / "h5.json" if args.h5 is not None and args.h5.is_dir() else args.h5
    governed = [m for m in modes if MODES[m.partition("@")[0]].governed]
    if governed and h5 is None:
        raise InputError(None, f"mode {governed[0]} needs --h5 DIR/h5.json (fit one with `cerevla-models fit-h5`)")
    planning = args.planning
    strategies = _planning(modes, planning, args.task)
    thresholds = read_thresholds(args.governor.thresholds) if args.governor.thresholds else None
    config = governor_config(args.governor, GOVERNED, thresholds)
    rows = {m: governor_config(args.governor, m, thresholds) for m in governed}
    if any(math.isnan(v) for c in (config, *rows.values()) for v in asdict(c).values()):
        raise InputError(None, f"governor thresholds must not be NaN: {config}")
    policy = None if args.policy.path is None else Path(args.policy.path)
    if policy is not None and not (policy / "config.json").is_file():
        raise InputError(policy, "--policy.path: not a LeRobot policy folder (no config.json)")
    perception = "truth" if is_libero_name(args.task) else check_source(args.perception.source)
    cfg = EvalConfig(args.task, args.residual.spec, str(h5) if governed else None, args.governor.h1, config, perception,
                     None if policy is None else str(policy), args.policy.device, planning,
                     {m: c for m, c in rows.items() if c != config} or None)
    contract = None
    if cfg.h5:  # bad artifact, H1 spec or contract: one line here, not in a worker
        ev = GovernedEvaluator.load(cfg.h5, cfg.h1, config, perception=cfg.perception, task=cfg.task)
        cfg, contract = replace(cfg, h1=ev.h1_spec), ev.h5.meta.get("contract") or {}
    return Prepared(cfg, modes, governed, residual, contract, thresholds, strategies)


def _setup(args: EvaluateConfig, cfg: EvalConfig, seeds: Sequence[int], residual: dict | None, contract: dict | None,
           governed: list[str], strategies: dict, retries: Retries) -> list[str]:
    """The report's description of the run: task, seeds, nominal, perception, residual, governor, peers."""
    config = cfg.governor
    setup = [
        f"task `{args.task}`, seeds {show(seeds)} ({len(seeds)} paired episodes per mode)",
        f"nominal: LeRobot policy `{cfg.policy}`" if cfg.policy else
        "nominal: the scripted VLA stand-in (stale, biased, noisy object estimate; chunks of 50, R = 5), planning from "
        "the robot's view",
        f"perception: `{cfg.perception}`" + {"truth": " (a privileged STAND-IN: the simulator's object state)",
                                             "estimator": " (the orange estimator on the twin's rendered cameras)"}.get(
            cfg.perception, " (a calibrated error model standing in for the rendered estimator)"),
    ]
    if residual is not None:
        setup.append(f"residual `{residual['source']}`" + (" (a privileged STAND-IN for FRR: the expert's correction plus "
                                                            "noise)" if residual["stand_in"] else ""))
    if cfg.h5:
        setup.append(f"cerevla: H5 `{cfg.h5}`, H1 `{cfg.h1}`, governor {asdict(config)}" + _h5_sources(contract))
        setup += [f"{m}: the same evaluator with the eq:veto terms {' * '.join(('d',) + MODES[m].gates)}, thresholds "
                  + ("its own " + str(asdict(cfg.governor_for(m))) if cfg.governor_for(m) != config else "cerevla's")
                  for m in governed if m != GOVERNED]
    setup += [f"{m}: {', '.join(f'{k} {v}' for k, v in d.items() if v is not None)}" for m, d in strategies.items()]
    if retries.jobs:
        setup.append(f"Ray: {len(retries.jobs)} episode(s) resubmitted after their worker died: "
                     + ", ".join(f"{m} seed {s}" for m, s in retries.jobs))
    return setup


def handle(args: EvaluateConfig) -> dict:
    modes = _modes(args.modes)
    if args.labels is not None and not any(MODES[m.partition("@")[0]].governed for m in modes):
        raise InputError(args.labels, "--labels scores the governed modes' veto rules; add cerevla to --modes")
    prep = prepare(args, modes)
    cfg, governed, residual, contract, thresholds, strategies = (prep.cfg, prep.governed, prep.residual, prep.contract,
                                                                 prep.thresholds, prep.strategies)
    config = cfg.governor
    local_by_mode = {m: anchor_metrics(args.labels, cfg.h5, cfg.governor_for(m), thresholds, MODES[m].gates)
                     for m in governed} if args.labels is not None else {}
    local = local_by_mode.get(GOVERNED)

    seeds = args.seed_list()
    _refuse_trained_on(seeds, cfg, contract, thresholds, args.labels)
    partial = args.out / PARTIAL
    done = finished_episodes(partial, run_key(cfg, modes)) if args.resume and partial.is_file() else None
    args.out.mkdir(parents=True, exist_ok=True)
    retries = Retries()
    episodes = evaluate(cfg, modes, seeds, args.workers, partial, done, args.executor, args.address, retries)
    # the task and perception named, so `cerevla-eval suite` can pool runs of a suite's tasks
    write_parquet(episodes.to_arrow(), args.out / "episodes.parquet", {"cerevla.task": args.task,
                                                                       "cerevla.perception": cfg.perception})
    partial.unlink(missing_ok=True)
    setup = _setup(args, cfg, seeds, residual, contract, governed, strategies, retries)
    summary = write_report(args.out, args.task, episodes, modes, setup, local, f"H1 {cfg.h1} + H5",
                           local_by_mode=local_by_mode)
    rates = episodes.group_by("mode").agg(pl.col("success").mean()).sort("mode")
    summary.update(success=dict(rates.iter_rows()))  # per mode, 0-1 (the Table I columns are percent)
    summary.update(out=str(args.out), episodes=str(args.out / "episodes.parquet"), seeds=[min(seeds), max(seeds)], seed_ranges=ranges(seeds),
                   governor=asdict(config) if cfg.h5 else None,
                   governors={m: asdict(cfg.governor_for(m)) for m in governed} if cfg.h5 else None, local=None if local is None else local.as_dict(),
                   residual=None if residual is None else residual["source"], residual_stand_in=None if residual is None
                   else residual["stand_in"], perception=cfg.perception, policy=cfg.policy, planning=strategies,
                   local_by_mode={m: v.as_dict() for m, v in local_by_mode.items()}, h1=cfg.h1 if cfg.h5 else None,
                   labels_collection=(contract or {}).get("collection"), labels_seeds=(contract or {}).get("seeds"),
                   executor=args.executor, retried=[list(j) for j in retries.jobs])
    if not args.json:
        print((args.out / "report.md").read_text())
    return summary


@dataclass(kw_only=True)
class EvaluateConfig(Planning, Executor, CommandConfig):
    out: Path  # output folder: episodes.parquet, report.md, success.png, recovery_harm.png
    task: str = DEFAULT_TASK  # the twin's task, or libero_goal/<task> | libero_10/<task>
    # comma-separated execution modes; NAME@D runs a delayable mode at a delay of D ticks
    modes: str = "base,frequent,frr,frr_mod,cerevla"
    episodes: int = 20  # paired episodes per mode
    seed: int = 0  # first seed; episodes use seeds S..S+N-1
    # seed ranges A-B (inclusive) in place of --seed/--episodes, e.g. 30-49,80-99 (LIBERO: seed i is init state i mod 50)
    seeds: list[str] = field(default_factory=list)
    h5: Path | None = None  # h5.json (or its folder) from `cerevla-models fit-h5`; needed by the governed modes
    residual: ResidualConfig = field(default_factory=ResidualConfig.get_choice_class("none"))  # frr modes and cerevla
    perception: PerceptionSection = field(default_factory=PerceptionSection)  # the twin's view (LIBERO's is the truth)
    policy: PolicySection = field(default_factory=PolicySection)  # a LeRobot policy folder as the nominal
    governor: GovernorSection = field(default_factory=GovernorSection)
    labels: Path | None = None  # labels.parquet (held out from H5 fitting) for BR / HR / veto precision
    resume: bool = False  # keep the finished episodes of an interrupted run with the same flags (any executor)

    LEGACY = {**LEGACY["residual"], **LEGACY["perception"], **LEGACY["governor"]}

    def validate(self) -> "EvaluateConfig":
        self.check_executor()
        self.seed_list()
        return self

    def seed_list(self) -> list[int]:
        return parse(self.seeds) if self.seeds else list(range(self.seed, self.seed + self.episodes))


CONFIG = EvaluateConfig
