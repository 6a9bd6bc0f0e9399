"""The whole per-tick decision layer on one CPU core: torch eager and the exported graphs side by side.

    .venv/bin/python benchmarks/bench_tick.py [--checkpoint FRR_DIR] [--rssm RSSM_DIR] [--episodes 3]
                                              [--threads 1] [--repeats 2] [--json]

Ticks come from twin episodes (`Runner`, mode `frr`, `NoisyExpertResidual`); every recorded tick
is replayed through the parts below in order, once per backend, interleaved tick by tick so
machine load hits both alike. Parts (`PARTS`, in order):

    estimator    OrangeEstimator.estimate on the tick's front + wrist frames -> perception, env_state, stage
    kinematics   grasp point of the joint reading (FK), for H1 and the features
    frr          FRRResidual.step: s_t (FK), context, 4 candidates x 4 Heun steps, selection, alpha
    h1           RSSMH1.relation_change_tick + score (eq:h1_score) + record_executed
    features     OnlineFeatures.push (21-d xi_t)
    h5_governor  H5Scorer.score + Governor.decide

The estimator part runs the orange estimator on the front and wrist frames rendered (untimed:
rendering is excluded) from each recorded tick's state at 320x240, the twin view's size; its
features feed FRR and the RSSM, its env_state and stage the score and the features. Without --checkpoint / --rssm the
models are untrained ones of the trained size (default configs, visual context = perception);
H5 is fitted on synthetic labels. Excluded: rendering, the VLA, the robot I/O. Prints median and
p99 per part and in total for each backend, in wall time and in this thread's CPU time (on a
shared machine the wall time includes waiting for a core); the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the synthetic labels table
from synthetic_labels import synthetic_labels  # noqa: E402

from cerevla_data.labels.h1 import relations  # noqa: E402
from cerevla_data.perception.orange import OrangeEstimator  # noqa: E402
from cerevla_data.perception.twin import twin_perception_config  # noqa: E402
from cerevla_data.rollout.runner import Runner  # noqa: E402
from cerevla_data.runtime.tick import as_recorded, shifted_plan  # noqa: E402
from cerevla_data.sim.render import TwinCameras  # noqa: E402
from cerevla_data.sim.tasks.base import utility  # noqa: E402
from cerevla_data.sim.twin import Twin  # noqa: E402
from cerevla_data.sim.units import clip_units  # noqa: E402
from cerevla_data.sim.view import DEFAULT_IMAGE_SIZE  # noqa: E402
from cerevla_data.tables import FEATURE_NAMES  # noqa: E402
from cerevla_models.consequence.governor import Governor, GovernorConfig  # noqa: E402
from cerevla_models.consequence.online_features import OnlineFeatures  # noqa: E402
from cerevla_models.frr import ArmState, FRRConfig, FRRModel, FRRResidual  # noqa: E402
from cerevla_models.h5.artifact import H5Scorer, save_h5  # noqa: E402
from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights  # noqa: E402
from cerevla_models.perception import PERCEPTION_COLUMN, PERCEPTION_DIM  # noqa: E402
from cerevla_models.rssm import RSSMConfig, RSSMH1, RSSMModel  # noqa: E402

BACKENDS = ("torch", "onnx")


class Recorded(NamedTuple):
    joints: np.ndarray
    chunk: np.ndarray  # the whole cached nominal chunk
    age: int
    goal: np.ndarray  # basket position: a fixed scene calibration, not a perception output
    state: np.ndarray  # the twin's mjSTATE_INTEGRATION before the tick: its camera frames are rendered from it


def record_ticks(episodes: int, seed: int) -> list[list[Recorded]]:
    """Ticks of twin frr episodes (the `noisy_expert` stand-in residual, the truth view: fast to
    record; the estimator then runs on frames rendered from each tick's state)."""
    twin, out = Twin(), []
    runner = Runner(twin, "noisy_expert")
    for e in range(episodes):
        log = runner.run(seed + e, "frr", record=True, record_expert=False).log.arrays()
        shifted = log["nominal_chunk"].reshape(len(log["state"]), -1, 6)
        ticks = []
        for q, plan, age, env, x in zip(log["state"], shifted, log["plan_age"], log["env_state"], log["sim_state"]):
            chunk = np.concatenate([np.zeros((age, 6)), plan[: len(plan) - age]])  # shifted_plan(chunk, age) == plan
            ticks.append(Recorded(q, chunk, int(age), env[3:6].copy(), x))
        out.append(ticks)
    return out


class Layer:
    """One backend's models and per-episode state; `PARTS` act on it and on the tick's dict."""

    def __init__(self, frr: FRRResidual, h1: RSSMH1, h5: H5Scorer, estimator: OrangeEstimator):
        self.arm, self.frr, self.h1, self.h5, self.estimator = ArmState(), frr, h1, h5, estimator
        self.features = OnlineFeatures()
        self.governor = Governor(GovernorConfig(tau1=0.0, tauK=0.0, delta=1e-3, d_min=1e-3))

    def reset(self, seed: int) -> None:
        self.frr.reset(seed)
        self.h1.reset()
        self.features.reset()


def part_estimator(layer: Layer, t: dict) -> None:
    est = layer.estimator.estimate(t["images"], t["rec"].joints)
    t[PERCEPTION_COLUMN] = est.features()
    t["env"], t["stage"] = layer.estimator.env_state(est), layer.estimator.stage(est)


def part_kinematics(layer: Layer, t: dict) -> None:
    t["eef"] = layer.arm(t["rec"].joints)[:3]


def part_frr(layer: Layer, t: dict) -> None:
    rec = t["rec"]
    delta, alpha = layer.frr.step(rec.joints, rec.chunk, rec.age, perception=t[PERCEPTION_COLUMN])
    t["a_n"] = as_recorded(rec.chunk[rec.age])
    t["a_s"] = as_recorded(clip_units(t["a_n"] + alpha * delta))
    t["alpha"] = alpha


def part_h1(layer: Layer, t: dict) -> None:
    rec, p = t["rec"], t[PERCEPTION_COLUMN]
    row = {"state": rec.joints, "eef_pos": t["eef"], "action_nominal": t["a_n"], "action_native": t["a_s"],
           "plan_age": rec.age, "nominal_chunk": shifted_plan(rec.chunk, rec.age)[:5], PERCEPTION_COLUMN: p}
    d_n, d_s = layer.h1.relation_change_tick(row)
    r = relations(t["eef"], t["env"])
    t["q1"] = float(utility(r + d_s, t["stage"]) - utility(r + d_n, t["stage"]))
    t["cf"] = d_s - d_n


def part_features(layer: Layer, t: dict) -> None:
    t["xi"] = layer.features.push(t["frame"], t["rec"].joints, t["a_n"], t["a_s"], t["alpha"], t["eef"], t["env"],
                                  t["stage"], t["q1"], float(np.sqrt(t["cf"] @ t["cf"])))


def part_h5_governor(layer: Layer, t: dict) -> None:
    decision = layer.governor.decide(t["a_n"], t["a_s"], t["q1"], layer.h5.score(t["xi"]), t["cf"])
    t["action"] = decision.action


def part_record(layer: Layer, t: dict) -> None:
    layer.h1.record_executed(t["action"])  # the RSSM belief advances on the executed action


# (name, function); the `h1_record` step is reported inside h1.
PARTS: list[tuple[str, Callable[[Layer, dict], None]]] = [
    ("estimator", part_estimator),
    ("kinematics", part_kinematics),
    ("frr", part_frr),
    ("h1", part_h1),
    ("features", part_features),
    ("h5_governor", part_h5_governor),
    ("h1_record", part_record),
]
REPORTED = ("estimator", "kinematics", "frr", "h1", "features", "h5_governor")


def untrained(tmp: Path, frr_dir: str | None, rssm_dir: str | None) -> tuple[Path, Path]:
    """Checkpoint folders: the given ones, or untrained models of the trained size."""
    if frr_dir is None:
        frr_dir = tmp / "frr"
        FRRModel(FRRConfig(visual_column=PERCEPTION_COLUMN, visual_dim=PERCEPTION_DIM)).save_pretrained(frr_dir)
    if rssm_dir is None:
        rssm_dir = tmp / "rssm"
        model = RSSMModel(RSSMConfig(visual_column=PERCEPTION_COLUMN, visual_dim=PERCEPTION_DIM))
        c = model.cfg
        ones = {"obs": c.continuous_dim, "act": c.action_dim, "inc": c.action_dim, "drobot": c.robot_dim,
                "drel": c.relation_dim}
        model.set_stats({f"{k}_{s}": np.full(d, 1.0 if s == "std" else 0.0) for k, d in ones.items() for s in ("mean", "std")})
        model.save_pretrained(rssm_dir)
    return Path(frr_dir), Path(rssm_dir)


def fitted_h5(tmp: Path) -> H5Scorer:
    table = synthetic_labels(seed=0)
    model = H5Classifier().fit(table.select(FEATURE_NAMES).to_numpy(), table.get_column("label").to_numpy(),
                               h5_sample_weights(table))
    return H5Scorer.load(save_h5(model, tmp / "h5.json"))


def summarize(times: dict[str, list[float]]) -> dict[str, tuple[float, float]]:
    out = {}
    for name, ts in times.items():
        ms = np.asarray(ts) * 1e3
        out[name] = (float(np.median(ms)), float(np.percentile(ms, 99)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="a train-frr folder (default: an untrained FRR of the trained size)")
    ap.add_argument("--rssm", help="a train-rssm folder (default: an untrained RSSM of the trained size)")
    ap.add_argument("--episodes", type=int, default=3, help="twin episodes whose ticks are replayed")
    ap.add_argument("--seed", type=int, default=100, help="first episode seed")
    ap.add_argument("--repeats", type=int, default=2, help="passes over the recorded ticks (the first warms up)")
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads of torch and onnxruntime")
    ap.add_argument("--json", action="store_true", help="(the JSON line is always printed last)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    episodes = record_ticks(args.episodes, args.seed)
    n_ticks = sum(map(len, episodes))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        frr_dir, rssm_dir = untrained(tmp, args.checkpoint, args.rssm)
        from cerevla_models.frr import export as frr_export
        from cerevla_models.rssm import export as rssm_export

        for mod, d, given in ((frr_export, frr_dir, args.checkpoint), (rssm_export, rssm_dir, args.rssm)):
            if not mod.usable(d):
                if given:
                    sys.exit(f"{d}: no up-to-date ONNX export; run `cerevla-models export {d}` first")
                mod.export(d)
        h5 = fitted_h5(tmp)
        cams = TwinCameras(width=DEFAULT_IMAGE_SIZE[0], height=DEFAULT_IMAGE_SIZE[1])
        config = twin_perception_config(cams)
        layers = {b: Layer(FRRResidual.load(frr_dir, backend=b, threads=args.threads),
                           RSSMH1.from_dir(rssm_dir, backend=b, threads=args.threads), h5, OrangeEstimator(config))
                  for b in BACKENDS}
        times = {b: {name: [] for name in REPORTED + ("total",)} for b in BACKENDS}
        cpu = {b: {name: [] for name in REPORTED + ("total",)} for b in BACKENDS}  # this thread's CPU time
        choices = {b: [] for b in BACKENDS}
        for rep in range(args.repeats):
            for e, ticks in enumerate(episodes):
                for layer in layers.values():
                    layer.reset(args.seed + e)
                for frame, rec in enumerate(ticks):
                    images = cams.render(rec.state)  # not timed: the layer starts from the camera frames
                    for b, layer in layers.items():
                        t = {"rec": rec, "frame": frame, "images": images}
                        spent = dict.fromkeys(REPORTED, 0.0)
                        busy = dict.fromkeys(REPORTED, 0.0)
                        start, cpu_start = time.perf_counter(), time.thread_time()
                        for name, fn in PARTS:
                            t0, c0 = time.perf_counter(), time.thread_time()
                            fn(layer, t)
                            key = "h1" if name == "h1_record" else name
                            spent[key] += time.perf_counter() - t0
                            busy[key] += time.thread_time() - c0
                        total, cpu_total = time.perf_counter() - start, time.thread_time() - cpu_start
                        if rep == args.repeats - 1:
                            for name in REPORTED:
                                times[b][name].append(spent[name])
                                cpu[b][name].append(busy[name])
                            times[b]["total"].append(total)
                            cpu[b]["total"].append(cpu_total)
                            choices[b].append(int(layer.frr.last.choice[0]))
    stats = {b: summarize(times[b]) for b in BACKENDS}
    busy = {b: summarize(cpu[b]) for b in BACKENDS}
    print(f"per-tick decision layer, {n_ticks} ticks of {args.episodes} twin episodes, {args.threads} thread(s), "
          f"last of {args.repeats} passes; wall ms median / p99, and this thread's CPU ms median (the cost on an "
          f"otherwise idle core when the machine is shared; one intra-op thread only)")
    print(f"{'part':12s} | {'torch eager':>25s} | {'exported (onnx)':>25s} | eager / exported")
    for name in REPORTED + ("total",):
        (tm, tp), (om, op) = stats["torch"][name], stats["onnx"][name]
        tc, oc = busy["torch"][name][0], busy["onnx"][name][0]
        print(f"{name:12s} | {tm:7.3f} / {tp:7.3f} cpu {tc:6.3f} | {om:7.3f} / {op:7.3f} cpu {oc:6.3f} | "
              f"{tm / max(om, 1e-9):6.2f}")
    same = float(np.mean(np.array(choices["torch"]) == np.array(choices["onnx"])))
    print(f"same FRR candidate on {100 * same:.1f} % of ticks; targets: total <= 3 ms median, <= 5 ms p99 (exported)")
    o, t = stats["onnx"], stats["torch"]
    summary = {
        "ticks": n_ticks, "threads": args.threads, "same_choice": same,
        "total_median_ms": round(o["total"][0], 4), "total_p99_ms": round(o["total"][1], 4),
        "eager_total_median_ms": round(t["total"][0], 4), "eager_total_p99_ms": round(t["total"][1], 4),
        "frr_median_ms": round(o["frr"][0], 4), "h1_median_ms": round(o["h1"][0], 4),
        "estimator_median_ms": round(o["estimator"][0], 4),
        "eager_frr_median_ms": round(t["frr"][0], 4), "eager_h1_median_ms": round(t["h1"][0], 4),
        "total_cpu_median_ms": round(busy["onnx"]["total"][0], 4), "total_cpu_p99_ms": round(busy["onnx"]["total"][1], 4),
        "eager_total_cpu_median_ms": round(busy["torch"]["total"][0], 4),
        "parts": {b: {k: [round(v[0], 4), round(v[1], 4)] for k, v in stats[b].items()} for b in BACKENDS},
        "parts_cpu": {b: {k: [round(v[0], 4), round(v[1], 4)] for k, v in busy[b].items()} for b in BACKENDS},
    }
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
