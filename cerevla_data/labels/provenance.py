"""How a labels table's features were made, read from its `cerevla.provenance`: what an H5 fitted
on them checks at run time (`cerevla_models.h5.contract`) and what labels merged into one table
must share (`cerevla-data merge`)."""

from __future__ import annotations

from typing import Any

from cerevla_data.labels.features import TIME_LIMIT_TICKS
from cerevla_data.sim.backends import time_limit_of


def time_limit(task: str | None) -> int:
    """The episode limit the labels' features used: their task's (the twin's when unnamed or unknown)."""
    try:
        return time_limit_of(task) if task else TIME_LIMIT_TICKS
    except KeyError:
        return TIME_LIMIT_TICKS


def features_made_with(prov: dict[str, Any]) -> dict[str, Any]:
    """H1, K, eps, time limit and perception of the features (a merged suite's labels name their
    tasks and carry the time limit they share)."""
    config = prov.get("config", {})
    label = config.get("label", {})
    return {"h1": config.get("h1"), "k": label.get("k"), "eps": label.get("eps"),
            "time_limit": prov.get("time_limit") or time_limit(label.get("task")),
            "perception": prov.get("source", {}).get("cerevla.perception")}
