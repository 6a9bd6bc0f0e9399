"""Per-tick cost of the H5 scorer + governor decision, and H5 fit time on a large labels table.

    .venv/bin/python benchmarks/bench_h5_governor.py [--rows 1000000]

Per-tick figures are medians over repeats of many calls, after warm-up. Goal: <= 50 us per tick.
"""

from __future__ import annotations

import argparse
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
from cerevla_models.governor import Governor, GovernorConfig  # noqa: E402
from cerevla_models.h5 import H5Classifier, h5_sample_weights  # noqa: E402
from cerevla_models.h5_artifact import H5Scorer, save_h5  # noqa: E402


def per_call_us(fn, number: int = 2000, repeat: int = 25) -> float:
    fn()  # warm-up: first-call caches, lazy imports
    timeit.repeat(fn, number=number, repeat=3)
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000, help="labels rows for the fit timing")
    args = parser.parse_args()

    table = synthetic_labels(seed=0)
    X, y = table.select(FEATURE_NAMES).to_numpy(), table.get_column("label").to_numpy()
    model = H5Classifier().fit(X, y, h5_sample_weights(table))
    with tempfile.TemporaryDirectory() as tmp:
        scorer = H5Scorer.load(save_h5(model, Path(tmp) / "h5.json"))
    governor = Governor(GovernorConfig(tau1=0.0, tauK=0.0, delta=1e-3, d_min=1e-4))
    rng = np.random.default_rng(0)
    xi = X[0].copy()
    a_nominal, a_native = rng.normal(size=6), rng.normal(size=6)
    cf = rng.normal(size=3) * 0.01
    q1 = float(xi[0])

    def tick() -> None:
        governor.decide(a_nominal, a_native, q1, scorer.score(xi), cf)

    row = xi[None, :]
    score_us = per_call_us(lambda: scorer.score(xi))
    decide_us = per_call_us(lambda: governor.decide(a_nominal, a_native, q1, -1.0, cf))
    tick_us = per_call_us(tick)
    sklearn_us = per_call_us(lambda: model.decision_function(row), number=200)
    print(f"H5 scorer, one 21-d vector:        {score_us:8.2f} us")
    print(f"governor decide, 6-d actions:      {decide_us:8.2f} us")
    print(f"tick = score + decide:             {tick_us:8.2f} us  (goal <= 50 us)")
    print(f"sklearn decision_function, 1 row:  {sklearn_us:8.2f} us  (scorer / sklearn = {score_us / sklearn_us:.3f})")

    t0 = time.perf_counter()
    episodes = args.rows // 40 + 1  # synthetic episodes hold 8..79 anchors (43.5 on average)
    big = synthetic_labels(n_episodes=episodes, seed=1).head(args.rows)
    t1 = time.perf_counter()
    Xb, yb = big.select(FEATURE_NAMES).to_numpy(), big.get_column("label").to_numpy()
    weights = h5_sample_weights(big)
    t2 = time.perf_counter()
    H5Classifier().fit(Xb, yb, weights)
    t3 = time.perf_counter()
    print(f"fit on {big.height:,} rows ({int((yb != 0).sum()):,} non-neutral):")
    print(f"  synthetic table {t1 - t0:6.2f} s | features + sample weights {t2 - t1:6.2f} s | H5 fit {t3 - t2:6.2f} s")


if __name__ == "__main__":
    main()
