"""Episode seeds as provenance: which seeds an artifact came from, and refusing overlaps.

Every twin or LIBERO episode is a function of its seed, so two artifacts that must be disjoint
(the episodes that fitted H5, chose the thresholds, measured BR / HR, trained FRR, and the
evaluation's) are disjoint exactly when their seed sets are, whatever files they went through.
Seeds are stored as inclusive ranges, `[[first, last], ...]`, so a 200-seed set stays one pair.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import polars as pl

from cerevla_data.errors import InputError


def ranges(seeds: Iterable[int]) -> list[list[int]]:
    """Sorted inclusive ranges of a set of seeds."""
    out: list[list[int]] = []
    for s in sorted(set(int(s) for s in seeds)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


def parse(items: Iterable[str], what: str = "--seeds") -> list[int]:
    """Seeds from `A-B` (inclusive) or `A` items, in order; InputError on anything else or a repeat."""
    out: list[int] = []
    for item in items:
        first, dash, last = str(item).strip().partition("-")
        try:
            a, b = int(first), int(last) if dash else int(first)
        except ValueError:
            raise InputError(None, f"{what}: {item!r} is not a seed or an inclusive range A-B") from None
        if b < a:
            raise InputError(None, f"{what}: {item!r} runs backwards")
        out += range(a, b + 1)
    if len(set(out)) != len(out):
        raise InputError(None, f"{what}: a seed is listed twice")
    return out


def expand(stored) -> set[int] | None:
    """The seeds of stored ranges (None when unknown or malformed)."""
    try:
        return {s for a, b in stored for s in range(int(a), int(b) + 1)}
    except (TypeError, ValueError):
        return None


def frames_seeds(frames: pl.DataFrame | pl.LazyFrame | str | Path) -> list[list[int]] | None:
    """The episode seeds of a frames table (its `seed` column) as ranges; None without one (a
    real recording has no seeds)."""
    lf = pl.scan_parquet(frames) if isinstance(frames, (str, Path)) else frames.lazy()
    if "seed" not in lf.collect_schema().names():
        return None
    seeds = lf.select(pl.col("seed").drop_nulls().unique()).collect().get_column("seed").to_list()
    return ranges(seeds) if seeds else None


def show(seeds: Iterable[int]) -> str:
    """`30-49, 80-99` (the first four ranges)."""
    r = ranges(seeds)
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in r[:4]) + (" ..." if len(r) > 4 else "")


def refuse_overlap(path: str | Path | None, what: str, seeds, other: str, other_seeds) -> None:
    """InputError naming `path` when the seed ranges `seeds` (of `what`) and `other_seeds` share a
    seed; nothing when either is unknown."""
    a, b = expand(seeds) if seeds is not None else None, expand(other_seeds) if other_seeds is not None else None
    if not a or not b:
        return
    common = a & b
    if common:
        raise InputError(path, f"{what} share {len(common)} episode seed(s) with {other} ({show(common)}): "
                               "these stages must run on disjoint seeds")
