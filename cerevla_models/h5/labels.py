"""A labels table as H5 reads it: the 21 features in contract order and the signed labels, with one
clear error for a table that is not one."""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from cerevla_data.errors import InputError
from cerevla_data.tables import FEATURE_NAMES, PERCEIVED_FEATURES
from cerevla_data.tables_io import read_table

# Name families with several members (stage_onehot_*, alpha_mean_*, ...): a column of such a
# family that is not one of the 21 is an extra feature from another producer version.
_FAMILIES = [f for f, n in Counter(name.rsplit("_", 1)[0] for name in FEATURE_NAMES).items() if n > 1]
_FEATURE_LIKE = re.compile(rf"^({'|'.join(map(re.escape, _FAMILIES))})_[^_]+$")


@dataclass(frozen=True)
class Labels:
    path: Path
    table: pl.DataFrame
    features: np.ndarray  # (n, 21) float64, columns in FEATURE_NAMES order; NaN only in PERCEIVED_FEATURES
    label: np.ndarray  # (n,) in {-1, 0, +1}

    def with_evidence(self) -> "Labels":
        """The anchors H5 can be fitted on, those with the orange in view (every feature finite): an
        anchor without it is vetoed online whatever H5 says."""
        keep = np.isfinite(self.features).all(axis=1)
        return Labels(self.path, self.table.filter(pl.Series(keep)), self.features[keep], self.label[keep])


def _check_feature_columns(columns: list[str], path: Path) -> None:
    missing = [name for name in FEATURE_NAMES if name not in columns]
    if missing:
        raise InputError(path, f"missing feature column(s): {', '.join(missing)}")
    start = columns.index(FEATURE_NAMES[0])
    block = columns[start : start + len(FEATURE_NAMES)]
    for i, (want, got) in enumerate(zip(FEATURE_NAMES, block)):
        if want != got:
            raise InputError(path, f"feature columns out of order: position {i} is {got!r}, expected {want!r}")
    extra = [c for c in columns if c not in FEATURE_NAMES and _FEATURE_LIKE.match(c)]
    if extra:
        raise InputError(path, f"unexpected feature column(s): {', '.join(extra)}")


def read_labels(path: str | Path) -> Labels:
    """Read and validate a labels table; every problem is an InputError naming the file."""
    path = Path(path)
    table = read_table(path)
    missing = [c for c in ("episode_index", "label") if c not in table.columns]
    if missing:
        raise InputError(path, f"missing column(s): {', '.join(missing)}")
    _check_feature_columns(table.columns, path)
    for name in FEATURE_NAMES:
        dtype = table.schema[name]
        if not (dtype.is_numeric() or dtype == pl.Boolean):
            raise InputError(path, f"feature column {name!r} has non-numeric type {dtype}")
    feats = table.select(pl.col(FEATURE_NAMES).cast(pl.Float64))
    # Null or NaN is "no orange in view" in the perceived features, a broken table anywhere else.
    bad = feats.select(*(pl.col(n).is_infinite().fill_null(False) if n in PERCEIVED_FEATURES
                         else pl.col(n).is_finite().not_().fill_null(True) for n in FEATURE_NAMES)).sum().row(0, named=True)
    bad = {k: v for k, v in bad.items() if v}
    if bad:
        raise InputError(path, "non-finite or null features: " + ", ".join(f"{k} ({v} rows)" for k, v in bad.items()))
    feats = feats.fill_null(float("nan"))
    if not table.schema["label"].is_integer():
        raise InputError(path, f"column 'label' must be integer, got {table.schema['label']}")
    if not table.select(pl.col("label").is_in([-1, 0, 1]).fill_null(False).all()).item():
        raise InputError(path, "column 'label' has values outside {-1, 0, +1} or nulls")
    return Labels(path, table, feats.to_numpy(), table.get_column("label").to_numpy())


def require_both_classes(labels: Labels) -> None:
    if not (labels.label != 0).any():
        raise InputError(labels.path, "no non-neutral rows (every label is 0)")
    if not ((labels.label == 1).any() and (labels.label == -1).any()):
        raise InputError(labels.path, "only one class among the non-neutral rows; H5 needs harmful and beneficial")
