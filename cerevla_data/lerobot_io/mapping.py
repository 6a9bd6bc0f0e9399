"""Which LeRobot feature fills which `frames` column, and the output schema that follows.

Detection tries `tables.FEATURE_CANDIDATES` in order; `--map column=feature` overrides it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pyarrow as pa

from cerevla_data.errors import InputError
from cerevla_data.lerobot_io.meta import CORE_FEATURES, DatasetMeta, feature_size
from cerevla_data.tables import FEATURE_CANDIDATES, FRAMES_REQUIRED, FRAMES_SCALARS, FRAMES_VECTORS

REQUIRED_FEATURES = ("state", "action")
NOT_TABULAR = ("video", "image", "string")  # dtypes we never copy into a frames column


@dataclass(frozen=True)
class Mapping:
    columns: dict[str, str]  # frames column -> LeRobot feature, in FEATURE_CANDIDATES order
    overridden: tuple[str, ...]  # columns set by --map rather than detected
    ignored: tuple[str, ...]  # recorded features that no column takes (videos excluded)

    def describe(self) -> dict[str, Any]:
        return {
            "columns": self.columns,
            "source": {c: "--map" if c in self.overridden else "auto" for c in self.columns},
            "ignored": list(self.ignored),
        }


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """`["state=observation.joints", ...]` -> {"state": "observation.joints"}."""
    overrides = {}
    for item in items or []:
        column, sep, feature = item.partition("=")
        column, feature = column.strip(), feature.strip()
        if not sep or not column or not feature:
            raise InputError(None, f"--map {item!r}: expected COLUMN=FEATURE, e.g. --map state=observation.state")
        if column not in FEATURE_CANDIDATES:
            raise InputError(None, f"--map {item!r}: unknown column {column!r} "
                             f"(columns: {', '.join(FEATURE_CANDIDATES)})")
        overrides[column] = feature
    return overrides


def detect(meta: DatasetMeta, overrides: dict[str, str] | None = None) -> Mapping:
    """Map every column we can; required columns may stay unmapped here (see `require`)."""
    features = meta.features
    overrides = overrides or {}
    columns = {}
    for column, candidates in FEATURE_CANDIDATES.items():
        if column in overrides:
            name = overrides[column]
            if name not in features:
                raise InputError(meta.info_path, f"--map {column}={name}: no such feature "
                                 f"(features: {', '.join(features)})")
            if features[name].get("dtype") in NOT_TABULAR:
                raise InputError(meta.info_path, f"--map {column}={name}: a {features[name]['dtype']} feature "
                                 "cannot fill a numeric column")
            columns[column] = name
            continue
        name = next((c for c in candidates if c in features and features[c].get("dtype") not in NOT_TABULAR), None)
        if name is not None:
            columns[column] = name
    used = set(columns.values())
    ignored = tuple(f for f, spec in features.items()
                    if f not in used and f not in CORE_FEATURES and spec.get("dtype") != "video")
    return Mapping(columns, tuple(c for c in overrides if c in columns), ignored)


def require(meta: DatasetMeta, mapping: Mapping) -> None:
    """state and action must be mapped, and every mapped feature's shape must fit its column."""
    for column in REQUIRED_FEATURES:
        if column not in mapping.columns:
            raise InputError(meta.info_path, f"no {column} feature (tried {', '.join(FEATURE_CANDIDATES[column])}); "
                             f"features: {', '.join(meta.features)}; pass --map {column}=FEATURE")
    for column, name in mapping.columns.items():
        if column in FRAMES_SCALARS and feature_size(meta.features[name]) != 1:
            raise InputError(meta.info_path, f"{column} takes a scalar, but {name!r} has shape "
                             f"{meta.features[name].get('shape')}")


def frames_schema(meta: DatasetMeta, mapping: Mapping) -> pa.Schema:
    """FRAMES_REQUIRED then the mapped optional columns; vectors as fixed-size lists sized from info.json."""
    fields = []
    for column, dtype in FRAMES_REQUIRED.items():
        if column in REQUIRED_FEATURES:
            dtype = pa.list_(dtype.value_type, feature_size(meta.features[mapping.columns[column]]))
        fields.append(pa.field(column, dtype))
    for column, name in mapping.columns.items():
        if column in REQUIRED_FEATURES:
            continue
        if column in FRAMES_SCALARS:
            fields.append(pa.field(column, FRAMES_SCALARS[column]))
        else:
            fields.append(pa.field(column, pa.list_(FRAMES_VECTORS[column], feature_size(meta.features[name]))))
    return pa.schema(fields)
