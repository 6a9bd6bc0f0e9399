"""The feature contract of an H5 artifact: how the features it was fitted on were made.

H5 scores the 21 features; they mean what they meant in training only if the run computes them
the same way: the same H1 provider, the same episode time limit (episode_progress), the same
perception source for the object (truth, the estimator, or an error model), and the labels' K
and dead band eps. `fit-h5` reads them from the labels table's provenance (which carries the
frames table's `cerevla.*` metadata) and writes them into `h5.json` as "contract"; evaluation
and deployment take their defaults from it and refuse a run that differs.

Beside what is checked, the contract records where the labels came from: the collecting mode
with its alpha (1 for `frr`, the residual's learned alpha for `frr_mod`) and round (0: collected
without a governor; r + 1: collected under `cerevla` with a round-r H5), and the episode seeds,
so that a stage handed artifacts of overlapping seeds refuses them (`disjoint`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from cerevla_data.errors import InputError
from cerevla_data.labels.provenance import features_made_with
from cerevla_data.runtime.modes import MODES
from cerevla_data.seeds import refuse_overlap
from cerevla_data.sim.view import perception_kind

CONTRACT_KEYS = ("h1", "k", "eps", "time_limit", "perception", "frames")


def provenance(labels_path: Path) -> dict[str, Any]:
    """The `cerevla.provenance` metadata of a labels table ({} when it has none)."""
    meta = pq.read_schema(labels_path).metadata or {}
    raw = meta.get(b"cerevla.provenance")
    try:
        return json.loads(raw) if raw else {}
    except ValueError:
        raise InputError(labels_path, "unreadable cerevla.provenance metadata") from None


def contract_from_labels(labels_path: Path) -> dict[str, Any]:
    """The contract of features in a labels table; unknown parts are None."""
    prov = provenance(labels_path)
    source = prov.get("source", {})
    return {
        **features_made_with(prov),
        "frames": prov.get("frames"),  # fingerprint of the frames table the anchors come from
        "residual": _json(source.get("cerevla.residual")),  # {source, stand_in} of the collection; not checked
        "collection": collection(source),
        "seeds": prov.get("seeds"),  # episode seed ranges of the frames
    }


def collection(source: dict[str, str]) -> dict[str, Any] | None:
    """{mode, alpha, round} of the episodes a frames table recorded (None for a real recording)."""
    mode = source.get("cerevla.mode")
    if not mode:
        return None
    m = MODES.get(mode.partition("@")[0])
    alpha = None if m is None or not m.residual else ("learned" if m.alpha is None else m.alpha)
    return {"mode": mode, "alpha": alpha, "round": int(source.get("cerevla.round", 0))}


def _json(raw: str | None) -> Any:
    try:
        return json.loads(raw) if raw else None
    except ValueError:
        return None


def check(contract: dict[str, Any] | None, path: str | Path, **run: Any) -> dict[str, Any]:
    """The run's values with the contract's filled in where the run gave None; InputError on a
    difference. Keys the contract does not know (None) are not checked."""
    contract = contract or {}
    out = dict(run)
    for key, value in run.items():
        want = contract.get(key)
        same = perception_kind if key == "perception" else (lambda v: v)  # an error model stands in for the estimator
        if value is None:
            out[key] = want
        elif want is not None and same(value) != same(want):
            raise InputError(path, f"H5 was fitted on features made with {key}={want!r}; this run has {key}={value!r} "
                                   f"(fit an H5 on labels made the same way, or run with {key}={want!r})")
    return out


def disjoint(labels_path: Path, *others: tuple[str, dict[str, Any] | None]) -> None:
    """Refuse labels whose anchors come from the same frames, or from episodes of the same seeds,
    as those that fitted H5 or chose the thresholds (local BR/HR/veto precision there would be
    in-sample)."""
    mine = contract_from_labels(labels_path)
    for what, contract in others:
        if mine.get("frames") is not None and contract and contract.get("frames") == mine["frames"]:
            raise InputError(labels_path, f"these anchors come from the frames that {what}; give labels of other "
                                          "episodes (BR / HR / veto precision would be in-sample)")
        refuse_overlap(labels_path, "these anchors' episodes", mine.get("seeds"), f"the episodes that {what}",
                       (contract or {}).get("seeds"))
