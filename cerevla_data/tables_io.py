"""Reading the project's Parquet tables with one clear error per bad file."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from cerevla_data.errors import InputError


def read_table(path: str | Path) -> pl.DataFrame:
    """A frames/anchors/labels table; fixed-size vectors come back as polars List columns
    (convert writes them as Arrow fixed-size lists, polars' Array), so `.list` works on all."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    try:
        df = pl.read_parquet(path)
    except Exception as err:  # a corrupt file or a Git LFS pointer
        raise InputError(path, f"cannot read as Parquet ({type(err).__name__})") from None
    arrays = {c: t for c, t in df.schema.items() if isinstance(t, pl.Array)}
    return df.with_columns(pl.col(c).cast(pl.List(t.inner)) for c, t in arrays.items()) if arrays else df
