"""How far the learned FRR's corrected action lies from the expert's, beside the nominal's, by stage.

    python benchmarks/frr_correction_error.py FRAMES.parquet [FRAMES.parquet ...]

On held-out frames collected under an FRR mode (`collect --mode frr_mod --residual.type=frr --residual.path=DIR`, which
records the expert's chunk as FRR's target), per tick: the nominal's error ||a_N - e_0||, the
native action's ||a_S - e_0|| (e_0 the expert's action for the same tick, follower units over the
six joints), and whether FRR moved the action toward the expert. Per stage (as perceived) and
over all ticks. The baseline is the nominal the residual corrects: a ratio below 1 is FRR
closing part of the gap; what is left is what a governor cannot recover, since it can only
withhold a correction. Deterministic; the last line is a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import json

import polars as pl

from cerevla_data.tables import STAGES
from cerevla_data.tables_io import read_table


def errors(frames: pl.DataFrame) -> pl.DataFrame:
    """Per tick: stage, nominal and native distance to the expert's first action (vectorized)."""
    dim = frames["action"].list.len().max()
    e0 = pl.col("expert_chunk").list.slice(0, dim)

    def dist(col: str) -> pl.Expr:
        return (pl.col(col).list.eval(pl.element().cast(pl.Float64)) - e0).list.eval(pl.element() ** 2).list.sum().sqrt()

    return frames.select(pl.col("stage"), dist("action_nominal").alias("nominal"), dist("action_native").alias("native"))


def summarize(ticks: pl.DataFrame) -> pl.DataFrame:
    agg = [pl.len().alias("ticks"), pl.col("nominal").median().alias("nominal_median"),
           pl.col("native").median().alias("native_median"),
           (pl.col("native").median() / pl.col("nominal").median()).alias("ratio"),
           (pl.col("native") < pl.col("nominal")).mean().alias("closer_share"),
           pl.col("native").quantile(0.9).alias("native_p90")]
    by_stage = ticks.group_by("stage").agg(agg).sort("stage").with_columns(
        pl.col("stage").replace_strict(dict(enumerate(STAGES)), return_dtype=pl.String))
    return pl.concat([by_stage, ticks.select(pl.lit("all").alias("stage"), *agg)], how="vertical_relaxed")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("frames", nargs="+", help="frames tables with expert_chunk, action_nominal, action_native")
    args = ap.parse_args()
    ticks = pl.concat([errors(read_table(p)) for p in args.frames])
    table = summarize(ticks)
    with pl.Config(tbl_rows=20, float_precision=3):
        print(table)
    row = table.filter(pl.col("stage") == "all").row(0, named=True)
    print(json.dumps({"bench": "frr_correction_error", "frames": args.frames, "ticks": row["ticks"],
                      "nominal_median": row["nominal_median"], "native_median": row["native_median"],
                      "native_over_nominal": row["ratio"], "closer_share": row["closer_share"],
                      "by_stage": {r["stage"]: {k: r[k] for k in ("ticks", "nominal_median", "native_median", "ratio",
                                                                  "closer_share")}
                                   for r in table.to_dicts() if r["stage"] != "all"}}))


if __name__ == "__main__":
    main()
