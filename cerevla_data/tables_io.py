"""Reading the project's Parquet tables with one clear error per bad file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from cerevla_data.errors import InputError


def read_table(path: str | Path) -> pl.DataFrame:
    """A frames/anchors/labels table; fixed-size vectors come back as polars List columns
    (convert writes them as Arrow fixed-size lists, polars' Array), so `.list` works on all."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    with open(path, "rb") as f:
        if f.read(64).startswith(b"version https://git-lfs"):
            raise InputError(path, "is a Git LFS pointer, not Parquet (run `git lfs pull`)")
    try:
        df = pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError) as err:
        raise InputError(path, f"cannot read as Parquet ({type(err).__name__})") from None
    arrays = {c: t for c, t in df.schema.items() if isinstance(t, pl.Array)}
    return df.with_columns(pl.col(c).cast(pl.List(t.inner)) for c, t in arrays.items()) if arrays else df


def table_metadata(path: str | Path) -> dict[str, str]:
    """A table's `cerevla.*` Parquet metadata without the prefix (`robot_type`, `perception`, ...)."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError) as err:
        raise InputError(path, f"cannot read the Parquet schema ({type(err).__name__})") from None
    prefix = b"cerevla."
    return {k[len(prefix):].decode(): v.decode() for k, v in meta.items() if k.startswith(prefix)}


def column_matrix(frames: pl.DataFrame, name: str) -> np.ndarray:
    """A fixed-size vector column as an (n, d) float64 array (Array or equal-length List dtype)."""
    col = frames.get_column(name)
    if isinstance(col.dtype, pl.Array):
        dim = int(col.dtype.size)
    else:
        lengths = col.list.len().unique()
        if len(lengths) > 1:
            raise InputError(None, f"column {name!r} holds vectors of different lengths")
        dim = int(lengths[0]) if len(lengths) else 0
        col = col.list.to_array(dim)
    return col.to_numpy().astype(np.float64, copy=False).reshape(len(frames), dim)
