"""The 21-d feature table xi_t (paper, "Interval-Level Counterfactual Supervision"; FEATURE_NAMES).

Every feature at tick t reads only ticks <= t of the same episode (windows look back, inclusive
of t, and restart at each episode), so a feature is the same offline and in the deploy loop.
Rows are ticks: a window of w is the last w rows of the episode (fewer at its start).

Definitions (U_t, r_t as in eq:h1_score; stage frozen at t):
- h1_score: U_t(r_t + d_r^S) - U_t(r_t + d_r^N) from the H1 provider.
- log_cf_relation_norm: log(||d_r^S - d_r^N||_2 + 1e-6) (eq:cf_relation).
- dist_obj_eef, dist_obj_goal: ||obj - eef||, ||obj - goal|| (m); closure_error: |r_t[6]|, the
  articulated-joint error, read from the frames' `closure_error` column (LIBERO's drawers, doors and
  knobs); 0 where there is none (the orange task has no articulated object).
- episode_progress: frame_index / time_limit; not / episode length, which would leak the future.
- stage_progress_w: U_t(r_t) - U_t(r_{t-w}), the decrease of the current stage's distance over the
  last w ticks (from the episode's first tick while t < w).
- residual_norm_mean_w: mean of ||a_native - a_nominal||_2 over the last w ticks.
- cos_nominal_native_mean_w: mean of cos(a_nominal - state, a_native - state), 0 when either
  increment is ~0. Increments, not raw targets: joint targets sit close to the current posture,
  so raw target vectors are nearly parallel whatever the correction does. Where the actions are
  increments already (`delta_actions`: LIBERO's OSC deltas), the cosine is of the actions.
- alpha_mean_w: mean of alpha over the last w ticks.
- stage_onehot_{approach,place,closure}.

Motion-history features read `action_native` (the FRR proposal), not the executed `action`, so they
describe the proposals even on ticks the governor vetoed.

Missing inputs: a feature whose columns are absent (a real-robot recording has no env_state,
stage or action_native) is null; the others are still computed. So a LeRobot recording gives at
least episode_progress. Nulls inside present columns propagate into the features that read them.
"""

from __future__ import annotations

import operator
from functools import reduce

import numpy as np
import polars as pl

from cerevla_data.errors import InputError
from cerevla_data.labels.h1 import RELATION_COLUMNS, H1Provider, relations, score_h1
from cerevla_data.sim.tasks.orange_basket import OrangeBasket
from cerevla_data.tables import FEATURE_NAMES, STAGES, WINDOWS
from cerevla_data.tables_io import column_matrix

KEYS = ("episode_index", "frame_index")
TIME_LIMIT_TICKS = OrangeBasket.time_limit_ticks  # the default task's episode limit
CF_LOG_EPS = 1e-6
COS_EPS = 1e-6  # follower units: an increment below this is "no motion"
_EP = "episode_index"


def compute_features(frames: pl.DataFrame, h1: H1Provider | None, time_limit: int = TIME_LIMIT_TICKS,
                     delta_actions: bool = False) -> pl.DataFrame:
    """xi_t for every row of `frames`: KEYS + FEATURE_NAMES (float64), sorted by KEYS.

    `h1=None` leaves h1_score and log_cf_relation_norm null (as does a provider whose columns,
    or the relation columns, are missing).
    """
    missing = [k for k in KEYS if k not in frames.columns]
    if missing:
        raise InputError(None, f"frames lack key columns {', '.join(missing)}")
    if time_limit <= 0:
        raise InputError(None, f"time_limit must be positive, got {time_limit}")
    if frames.height == 0:  # no row to size List columns by; the schema is all there is to return
        return pl.DataFrame(schema={**{k: frames.schema[k] for k in KEYS}, **{c: pl.Float64 for c in FEATURE_NAMES}})
    frames = frames.sort(KEYS)
    has_stage = "stage" in frames.columns
    base = frames.select(
        *KEYS,
        *_h1_columns(frames, h1),
        *_distances(frames),
        episode_progress=pl.col("frame_index") / float(time_limit),
        **_onehot(has_stage),
        **({"stage": pl.col("stage")} if has_stage else {}),
        **_motion_terms(frames, delta_actions),
    )
    means = {
        f"{name}_{w}": pl.col(term).rolling_mean(w, min_samples=1).over(_EP)
        for name, term in (("residual_norm_mean", "_residual"), ("cos_nominal_native_mean", "_cos"), ("alpha_mean", "_alpha"))
        for w in WINDOWS
    }
    out = base.with_columns(**_stage_progress(has_stage), **means)
    return out.select(*KEYS, *[pl.col(c).cast(pl.Float64) for c in FEATURE_NAMES])


def _null(name: str) -> pl.Expr:
    return pl.lit(None, dtype=pl.Float64).alias(name)


def _h1_columns(frames: pl.DataFrame, h1: H1Provider | None) -> list[pl.Expr | pl.Series]:
    needs = (*RELATION_COLUMNS, "stage", *(h1.requires if h1 is not None else ()))
    if h1 is None or not set(needs) <= set(frames.columns):
        return [_null("h1_score"), _null("log_cf_relation_norm")]
    d_nominal, d_native = h1.relation_change(frames)
    closure = frames.get_column("closure_error").to_numpy() if "closure_error" in frames.columns else None
    r = relations(column_matrix(frames, "eef_pos"), column_matrix(frames, "env_state"), closure)
    q, cf = score_h1(r, frames.get_column("stage").to_numpy(), d_nominal, d_native)
    return [pl.Series("h1_score", q), pl.Series("log_cf_relation_norm", np.log(np.linalg.norm(cf, axis=1) + CF_LOG_EPS))]


def _component(frames: pl.DataFrame, name: str, i: int) -> pl.Expr:
    """Element i of a vector column (Array or List dtype) as float64."""
    col = pl.col(name)
    part = col.arr.get(i) if isinstance(frames.schema[name], pl.Array) else col.list.get(i)
    return part.cast(pl.Float64)


def _vector(frames: pl.DataFrame, name: str, start: int, stop: int) -> list[pl.Expr]:
    return [_component(frames, name, i) for i in range(start, stop)]


def _sum(parts: list[pl.Expr]) -> pl.Expr:
    # Not pl.sum_horizontal: it skips nulls, and a missing component must give a null, not 0.
    return reduce(operator.add, parts)


def _norm(parts: list[pl.Expr]) -> pl.Expr:
    return _sum([p * p for p in parts]).sqrt()


def _distances(frames: pl.DataFrame) -> list[pl.Expr]:
    if "env_state" not in frames.columns:
        return [_null("dist_obj_eef"), _null("dist_obj_goal"), _null("closure_error")]
    obj, goal = _vector(frames, "env_state", 0, 3), _vector(frames, "env_state", 3, 6)
    if "eef_pos" in frames.columns:
        dist_obj_eef = _norm([o - e for o, e in zip(obj, _vector(frames, "eef_pos", 0, 3))]).alias("dist_obj_eef")
    else:
        dist_obj_eef = _null("dist_obj_eef")
    closure = pl.col("closure_error").cast(pl.Float64).abs() if "closure_error" in frames.columns else pl.lit(0.0)
    return [dist_obj_eef, _norm([o - g for o, g in zip(obj, goal)]).alias("dist_obj_goal"), closure.alias("closure_error")]


def _onehot(has_stage: bool) -> dict[str, pl.Expr]:
    names = [f"stage_onehot_{s}" for s in STAGES]
    if not has_stage:
        return {n: pl.lit(None, dtype=pl.Float64) for n in names}
    return {n: (pl.col("stage") == code).cast(pl.Float64) for code, n in enumerate(names)}


def _stage_progress(has_stage: bool) -> dict[str, pl.Expr]:
    """U_t(r_t) - U_t(r_{t-w}) = d_s(t-w) - d_s(t) for the distance d_s of the stage s at t.

    Reads the distance columns already in the output (null there -> null here).
    """
    names = [f"stage_progress_{w}" for w in WINDOWS]
    if not has_stage:
        return {n: pl.lit(None, dtype=pl.Float64) for n in names}
    distance = ("dist_obj_eef", "dist_obj_goal", "closure_error")  # indexed by stage code
    out = {}
    for w, name in zip(WINDOWS, names):
        back = (pl.int_range(pl.len()) - w).clip(lower_bound=0)  # row t-w in the episode, or its first
        decrease = [(pl.col(d).gather(back) - pl.col(d)).over(_EP) for d in distance]
        expr = pl.when(pl.col("stage") == 0).then(decrease[0])
        for code in range(1, len(STAGES)):
            expr = expr.when(pl.col("stage") == code).then(decrease[code])
        out[name] = expr  # an unknown stage code falls through to null
    return out


def _motion_terms(frames: pl.DataFrame, delta_actions: bool = False) -> dict[str, pl.Expr]:
    """Per-tick terms the window means average: residual norm, increment cosine, alpha."""
    cols = set(frames.columns)
    terms = {name: pl.lit(None, dtype=pl.Float64) for name in ("_residual", "_cos", "_alpha")}
    if {"action_native", "action_nominal"} <= cols:
        dim = _dim(frames, "action_native")
        native, nominal = _vector(frames, "action_native", 0, dim), _vector(frames, "action_nominal", 0, dim)
        terms["_residual"] = _norm([s - n for s, n in zip(native, nominal)])
        if delta_actions or "state" in cols:
            state = [pl.lit(0.0)] * dim if delta_actions else _vector(frames, "state", 0, dim)
            inc_s = [a - q for a, q in zip(native, state)]
            inc_n = [a - q for a, q in zip(nominal, state)]
            norm_s, norm_n = _norm(inc_s), _norm(inc_n)
            dot = _sum([a * b for a, b in zip(inc_s, inc_n)])
            # A zero increment has no direction: count it as 0 (no evidence either way).
            terms["_cos"] = pl.when((norm_s > COS_EPS) & (norm_n > COS_EPS)).then(dot / (norm_s * norm_n)).otherwise(0.0)
    if "alpha" in cols:
        terms["_alpha"] = pl.col("alpha").cast(pl.Float64)
    return terms


def _dim(frames: pl.DataFrame, name: str) -> int:
    dtype = frames.schema[name]
    if isinstance(dtype, pl.Array):
        return int(dtype.size)
    return int(frames.get_column(name).list.len().max() or 0)
