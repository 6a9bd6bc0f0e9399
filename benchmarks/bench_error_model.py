"""The error model beside the rendered estimator it stands in for, on held-out episodes.

    LP_NUM_THREADS=1 python benchmarks/bench_error_model.py --model em.json \
        [--episodes 20 --seed 1000 --speed-ticks 150] [--modes expert,base,frr --residual.type=noisy_expert]
        [--h5 H5 --governor.thresholds FILE] [--json]

`em.json` comes from `cerevla-data calibrate-error-model`; the seeds here must be disjoint from
its calibration seeds (checked).
- Side by side, per tick on the same states: episodes under each of --modes (default `expert`,
  `base` and `frr` with the `noisy_expert` stand-in; the learned ones with `--residual.type=frr --residual.path=DIR`,
  the governed ones with `--h5`) on seeds S..S+N-1, driven by the rendered estimator (TwinView's
  `estimator` source, 320x240); on every tick `TwinView(twin, "error_model:FILE")` perceives
  the same state. For each source against the simulator's truth: median / p95 3-D error of
  the seen ticks, miss (NaN) rate, held and stage agreement; between them: false-seen (the
  model sees the orange where the estimator does not) and false-unseen rates, per camera too,
  held and stage agreement; per situation class.
- Closed loop: each non-expert mode's success on the same seeds with each source driving (truth,
  error model, estimator: the estimator's runs are the side-by-side episodes above), the
  per-episode agreement with the estimator's outcome and the discordant pairs (an exact McNemar p).
- Speed: one `base` episode (capped at --speed-ticks) under each source, ticks/s wall clock
  and per CPU-second of this process (robust to a loaded machine; llvmpipe's threads included).
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.stats import binomtest

from cerevla_data.perception.error_model import read_error_model
from cerevla_data.rollout.error_calibration import DEFAULT_MODES, RESIDUAL, Governors
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.error_view import place
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.view import TwinView


class SideBySide:
    """Drives with the rendered estimator; the error model perceives every same state."""

    def __init__(self, twin: Twin, model_path: str):
        self.twin = twin
        self.estimator = TwinView(twin, "estimator")
        self.model = TwinView(twin, f"error_model:{model_path}")
        self.rows: list[dict] = []

    def reset(self, seed: int) -> None:
        self.estimator.reset(seed)
        self.model.reset(seed)

    def __call__(self, o):
        a, b = self.estimator(o), self.model(o)
        self.rows.append({"truth": o.env_state[:3].copy(), "grasped": bool(o.grasped), "stage": int(o.stage),
                          "place": place(self.twin, o), "est": a, "em": b})
        return a

    def close(self) -> None:
        self.estimator.close()


def _err(rows, key) -> np.ndarray:
    return np.array([np.linalg.norm(r[key].env_state[:3] - r["truth"]) * 1e3 for r in rows])


def _source_figures(rows, key) -> dict:
    err = _err(rows, key)
    seen = np.isfinite(err)
    return {"median_err_mm": round(float(np.median(err[seen])), 2) if seen.any() else None,
            "p95_err_mm": round(float(np.percentile(err[seen], 95)), 2) if seen.any() else None,
            "miss_rate": round(1 - float(seen.mean()), 4),
            "held_agreement_with_truth": round(float(np.mean([r[key].held == r["grasped"] for r in rows])), 4),
            "stage_agreement_with_truth": round(float(np.mean([r[key].stage == r["stage"] for r in rows])), 4)}


def _rate(a: np.ndarray, given: np.ndarray) -> float | None:
    return round(float(a[given].mean()), 4) if given.any() else None


def side_by_side(rows) -> dict:
    est_seen = np.isfinite(_err(rows, "est"))
    em_seen = np.isfinite(_err(rows, "em"))
    out = {"ticks": len(rows), "estimator": _source_figures(rows, "est"), "error_model": _source_figures(rows, "em"),
           "false_seen_rate": _rate(em_seen, ~est_seen), "false_unseen_rate": _rate(~em_seen, est_seen),
           "estimator_unseen_ticks": int((~est_seen).sum()),
           "held_agreement": round(float(np.mean([r["est"].held == r["em"].held for r in rows])), 4),
           "stage_agreement": round(float(np.mean([r["est"].stage == r["em"].stage for r in rows])), 4)}
    for i, cam in enumerate(("front", "wrist")):
        a = np.array([r["est"].perception[4 * i + 3] > 0 for r in rows])
        b = np.array([r["em"].perception[4 * i + 3] > 0 for r in rows])
        out[f"{cam}_false_seen_rate"], out[f"{cam}_false_unseen_rate"] = _rate(b, ~a), _rate(~b, a)
        out[f"{cam}_estimator_unseen_ticks"] = int((~a).sum())
    out["by_place"] = {}
    for p in sorted({r["place"] for r in rows}):
        sel = [r for r in rows if r["place"] == p]
        out["by_place"][p] = {"ticks": len(sel), "estimator": _source_figures(sel, "est"),
                              "error_model": _source_figures(sel, "em")}
    return out


def run_side_by_side(model_path: str, seeds: range, modes, residual: str, governors: Governors) -> tuple[dict, dict]:
    twin = Twin()
    view = SideBySide(twin, model_path)
    runner = Runner(twin, residual, view=view)
    rows, outcomes = [], {}
    try:
        for mode in modes:
            runner.evaluator = governors(mode)
            for seed in seeds:
                view.rows = []
                ep = runner.run(seed, mode)
                rows += view.rows
                outcomes[(mode, seed)] = ep.success
                print(f"  {mode} seed {seed}: {'success' if ep.success else 'failure'} in {ep.ticks} ticks", flush=True)
    finally:
        view.close()
    return side_by_side(rows), outcomes


def closed_loop(model_path: str, seeds: range, estimator_outcomes: dict, modes, residual: str,
                governors: Governors) -> dict:
    twin = Twin()
    outcomes = {"estimator": estimator_outcomes}
    for name, source in (("truth", "truth"), ("error_model", f"error_model:{model_path}")):
        runner = Runner(twin, residual, view=TwinView(twin, source))
        outcomes[name] = {}
        for m in modes:
            runner.evaluator = governors(m)
            outcomes[name].update({(m, s): runner.run(s, m).success for s in seeds})
    out = {}
    for m in modes:
        out[m] = {name: f"{sum(o[(m, s)] for s in seeds)}/{len(seeds)}" for name, o in outcomes.items()}
        for name in ("truth", "error_model"):
            pairs = [(outcomes[name][(m, s)], estimator_outcomes[(m, s)]) for s in seeds]
            only_this, only_est = sum(a and not b for a, b in pairs), sum(b and not a for a, b in pairs)
            out[m][f"{name}_same_outcome_as_estimator"] = round(float(np.mean([a == b for a, b in pairs])), 3)
            out[m][f"{name}_only_successes"], out[m][f"estimator_only_successes_vs_{name}"] = only_this, only_est
            n = only_this + only_est
            out[m][f"{name}_mcnemar_p"] = round(float(binomtest(only_this, n).pvalue), 4) if n else 1.0
    return out


def speed(model_path: str, seed: int, ticks: int) -> dict:
    twin = Twin()
    out = {}
    for name, source in (("truth", "truth"), ("error_model", f"error_model:{model_path}"), ("estimator", "estimator")):
        view = TwinView(twin, source)
        runner = Runner(twin, view=view)
        runner.run(seed, "base", max_ticks=2)  # warm up: models, render contexts
        t, c = time.perf_counter(), time.process_time()
        ep = runner.run(seed, "base", max_ticks=ticks)
        out[f"{name}_ticks_per_s"] = round(ep.ticks / (time.perf_counter() - t), 1)
        out[f"{name}_ticks_per_cpu_s"] = round(ep.ticks / (time.process_time() - c), 1)
        view.close()
    out["ticks"] = ticks
    out["error_model_over_estimator"] = round(out["error_model_ticks_per_cpu_s"] / out["estimator_ticks_per_cpu_s"], 2)
    out["truth_over_error_model"] = round(out["truth_ticks_per_cpu_s"] / out["error_model_ticks_per_cpu_s"], 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="error model JSON (cerevla-data calibrate-error-model)")
    ap.add_argument("--episodes", type=int, default=20, help="held-out seeds per mode")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--speed-ticks", type=int, default=150)
    ap.add_argument("--modes", default=",".join(DEFAULT_MODES), help="modes run side by side (the non-expert ones "
                                                                     "closed loop too)")
    ap.add_argument("--residual", default=RESIDUAL, help="residual of the frr modes (frr:DIR, or the stand-in)")
    ap.add_argument("--h5", help="H5 governing the governed modes")
    ap.add_argument("--governor.thresholds", help="the governed modes' thresholds")
    ap.add_argument("--json", action="store_true", help="(the JSON line is always printed last)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    seeds = range(args.seed, args.seed + args.episodes)
    modes = tuple(m for m in args.modes.split(",") if m)
    governors = Governors(args.h5, args.thresholds, modes)
    lo, hi = read_error_model(args.model).calibration.get("seeds", [None, None])
    if lo is not None and lo <= seeds[-1] and seeds[0] <= hi:
        raise SystemExit(f"seeds {seeds[0]}-{seeds[-1]} overlap the model's calibration seeds {lo}-{hi}")
    print(f"side by side on seeds {seeds[0]}-{seeds[-1]} (calibration seeds {lo}-{hi}):", flush=True)
    sbs, est_outcomes = run_side_by_side(args.model, seeds, modes, args.residual, governors)
    print("side by side:", json.dumps(sbs))
    loop_modes = tuple(m for m in modes if m != "expert")
    loop = closed_loop(args.model, seeds, {k: v for k, v in est_outcomes.items() if k[0] in loop_modes}, loop_modes,
                       args.residual, governors)
    print("closed loop:", json.dumps(loop))
    fast = speed(args.model, args.seed, args.speed_ticks)
    print("speed:", json.dumps(fast))
    e, m = sbs["estimator"], sbs["error_model"]
    summary = {"ticks": sbs["ticks"], "seeds": [seeds[0], seeds[-1]], "modes": list(modes), "residual": args.residual,
               "estimator_median_err_mm": e["median_err_mm"], "error_model_median_err_mm": m["median_err_mm"],
               "estimator_p95_err_mm": e["p95_err_mm"], "error_model_p95_err_mm": m["p95_err_mm"],
               "estimator_miss_rate": e["miss_rate"], "error_model_miss_rate": m["miss_rate"],
               "false_seen_rate": sbs["false_seen_rate"], "false_unseen_rate": sbs["false_unseen_rate"],
               "held_agreement": sbs["held_agreement"], "stage_agreement": sbs["stage_agreement"],
               "closed_loop": loop, **{k: fast[k] for k in fast if k.endswith("per_s") or k.endswith("_over_estimator")},
               "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
