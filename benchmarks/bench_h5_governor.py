"""Per-tick cost of the H5 scorer, the governor and the whole governed evaluator; H5 fit time.

    python benchmarks/bench_h5_governor.py [--rows 1000000]

Side by side, in this run (per-call figures: medians over repeats of many calls, after warm-up):
- H5 scorer (numpy, from the JSON artifact) vs what a user would run instead on one 21-d row:
  the fitted sklearn pipeline's `predict` with sklearn's input and parameter checks switched off
  (`config_context(assume_finite=True, skip_parameter_validation=True)`), and the floor: one dot
  product with the scaler folded into the weights;
- governor decide and the governed evaluator's whole tick (online features + geometric H1 + H5 +
  governor) on a recorded twin episode, against the 0.5 ms budget (the tick is 33 ms at 30 Hz);
- H5 fit (drop neutral rows, weighted StandardScaler + Ridge) vs the same sklearn Pipeline fitted
  directly on the same non-neutral rows and weights.
A JSON line comes last.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the synthetic table generator
from synthetic_labels import synthetic_labels  # noqa: E402

from cerevla_data.tables import FEATURE_NAMES  # noqa: E402
from cerevla_models.consequence.governor import Governor, GovernorConfig  # noqa: E402
from cerevla_models.h5.artifact import H5Scorer, save_h5  # noqa: E402
from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights  # noqa: E402

BUDGET_MS = 0.5


def per_call_us(fn, number: int = 2000, repeat: int = 25) -> float:
    fn()  # warm-up: first-call caches, lazy imports
    timeit.repeat(fn, number=number, repeat=3)
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def evaluator_tick_ms(h5_path: Path) -> dict:
    """GovernedEvaluator.step over one recorded frr episode of the twin (seed 3, 328 ticks), 5 passes."""
    from cerevla_data.rollout.frames import frames_from_runs
    from cerevla_data.sim.twin import Twin
    from cerevla_models.consequence.evaluator import GovernedEvaluator, TickInput

    ep = frames_from_runs(Twin(), [3], "frr")
    vec = ("state", "action_nominal", "action_native", "eef_pos", "env_state")
    ticks = [TickInput(frame_index=r["frame_index"], alpha=r["alpha"], plan_age=r["plan_age"], stage=r["stage"],
                       **{k: np.asarray(r[k], np.float64) for k in vec}) for r in ep.iter_rows(named=True)]
    ev = GovernedEvaluator.load(h5_path, "geometric", GovernorConfig(tau1=0.0, tauK=0.0, delta=1e-3))
    ev.warm_up()
    total = []
    for _ in range(5):
        ev.reset()
        for tick in ticks:
            d = ev.step(tick)
            ev.record_executed(d.action)
            total.append(d.timings.total_ms)
    return {"ticks": len(total), "median_ms": float(np.median(total)), "p99_ms": float(np.percentile(total, 99))}


def fit_seconds(rows: int) -> dict:
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    big = synthetic_labels(n_episodes=rows // 40 + 1, seed=1).head(rows)  # 8..79 anchors per episode
    X, y = big.select(FEATURE_NAMES).to_numpy(), big.get_column("label").to_numpy()
    w = h5_sample_weights(big)
    keep = y != 0
    Xk, target, wk = X[keep], np.where(y[keep] > 0, 1.0, -1.0), w[keep]
    best = {"ours": np.inf, "sklearn": np.inf}
    for _ in range(2):  # interleaved, best of 2
        t0 = time.perf_counter()
        ours = H5Classifier().fit(X, y, w)
        best["ours"] = min(best["ours"], time.perf_counter() - t0)
        t0 = time.perf_counter()
        with np.errstate(invalid="ignore"):
            ref = Pipeline([("scaler", StandardScaler()), ("ridge", Ridge(alpha=1.0))]).fit(
                Xk, target, scaler__sample_weight=wk, ridge__sample_weight=wk)
        best["sklearn"] = min(best["sklearn"], time.perf_counter() - t0)
    same = bool(np.array_equal(ours.coef_, ref.named_steps["ridge"].coef_))
    return {"rows": big.height, "non_neutral": int(keep.sum()), "ours_s": best["ours"], "sklearn_s": best["sklearn"],
            "same_coef": same}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000, help="labels rows for the fit timing")
    args = parser.parse_args()
    import sklearn

    table = synthetic_labels(seed=0)
    X, y = table.select(FEATURE_NAMES).to_numpy(), table.get_column("label").to_numpy()
    model = H5Classifier().fit(X, y, h5_sample_weights(table))
    governor = Governor(GovernorConfig(tau1=0.0, tauK=0.0, delta=1e-3, d_min=1e-4))
    with tempfile.TemporaryDirectory() as tmp:
        h5_path = save_h5(model, Path(tmp) / "h5.json")
        scorer = H5Scorer.load(h5_path)
        ev = evaluator_tick_ms(h5_path)
    rng = np.random.default_rng(0)
    xi = X[0].copy()
    row = xi[None, :]
    a_nominal, a_native = rng.normal(size=6), rng.normal(size=6)
    cf = rng.normal(size=3) * 0.01
    w_folded = model.coef_ / model.scale_
    b_folded = model.intercept_ - float(model.mean_ @ w_folded)

    score_us = per_call_us(lambda: scorer.score(xi))
    floor_us = per_call_us(lambda: float(xi @ w_folded + b_folded))
    with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
        sklearn_us = per_call_us(lambda: model.pipeline_.predict(row), number=200)
    decide_us = per_call_us(lambda: governor.decide(a_nominal, a_native, float(xi[0]), -1.0, cf))
    tick_us = per_call_us(lambda: governor.decide(a_nominal, a_native, float(xi[0]), scorer.score(xi), cf))
    fit = fit_seconds(args.rows)

    print(f"H5 scorer, one 21-d vector:          {score_us:8.2f} us")
    print(f"  sklearn pipeline predict, checks off: {sklearn_us:8.2f} us  scorer / sklearn = {score_us / sklearn_us:.3f}")
    print(f"  folded dot product (floor):           {floor_us:8.2f} us  scorer / floor   = {score_us / floor_us:.2f}")
    print(f"governor decide, 6-d actions:        {decide_us:8.2f} us; score + decide {tick_us:.2f} us")
    print(f"governed evaluator tick ({ev['ticks']} ticks): median {ev['median_ms']:.3f} ms, p99 {ev['p99_ms']:.3f} ms "
          f"(budget {BUDGET_MS} ms median: {'met' if ev['median_ms'] <= BUDGET_MS else 'MISSED'})")
    print(f"fit on {fit['rows']:,} rows ({fit['non_neutral']:,} non-neutral): ours {fit['ours_s']:.2f} s, "
          f"sklearn Pipeline directly {fit['sklearn_s']:.2f} s, ratio ours/sklearn {fit['ours_s'] / fit['sklearn_s']:.2f}; "
          f"identical coefficients: {fit['same_coef']}")
    print(json.dumps({
        "scorer_us": round(score_us, 3), "sklearn_predict_us": round(sklearn_us, 3), "floor_us": round(floor_us, 3),
        "scorer_over_sklearn": round(score_us / sklearn_us, 4), "scorer_over_floor": round(score_us / floor_us, 3),
        "decide_us": round(decide_us, 3), "score_decide_us": round(tick_us, 3),
        "evaluator_median_ms": round(ev["median_ms"], 4), "evaluator_p99_ms": round(ev["p99_ms"], 4),
        "fit_rows": fit["rows"], "fit_ours_s": round(fit["ours_s"], 3), "fit_sklearn_s": round(fit["sklearn_s"], 3),
        "fit_ours_over_sklearn": round(fit["ours_s"] / fit["sklearn_s"], 3), "fit_same_coef": fit["same_coef"],
        "loadavg": round(os.getloadavg()[0], 2),
    }))


if __name__ == "__main__":
    main()
