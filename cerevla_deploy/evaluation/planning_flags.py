"""`cerevla-eval` flags for the planning parameters, generated from the dataclasses that own their
defaults (`cerevla_data.runtime.planners.PlanningConfig` and its sections), in the dotted style
the deploy config uses: `--delay 2`, `--vla_corrector.dynamics DIR`,
`--vla_corrector.detector.k_on 3`, `--future_rtc.handoff DIR`, `--rtc.horizon 10`."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing

from cerevla_data.runtime.planners import PlanningConfig

_SEP = "__"


def _scalar(tp) -> type:
    """The flag type of a field annotation (int, float, str, `str | None`)."""
    args = [a for a in typing.get_args(tp) if a is not type(None)] if isinstance(tp, types.UnionType) else [tp]
    return args[0]


def _walk(cls, prefix: str = ""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _walk(tp, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", _scalar(tp)


def add_planning_flags(p: argparse.ArgumentParser) -> None:
    group = p.add_argument_group("planning parameters of the comparison modes (vla_corrector, future_rtc, rtc)")
    defaults = PlanningConfig()
    for name, kind in _walk(PlanningConfig):
        default = defaults
        for part in name.split("."):
            default = getattr(default, part)
        group.add_argument(f"--{name}", dest="planning" + _SEP + name.replace(".", _SEP), type=kind,
                           metavar=kind.__name__.upper(), help=f"default {default}")


def _build(cls, given: dict[str, object], prefix: str = ""):
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            values[f.name] = _build(hints[f.name], given, key + ".")
        elif key in given:
            values[f.name] = given[key]
    return cls(**values)


def planning_config(args: argparse.Namespace) -> PlanningConfig:
    """The PlanningConfig of the flags given (defaults elsewhere)."""
    head = "planning" + _SEP
    given = {k[len(head):].replace(_SEP, "."): v for k, v in vars(args).items()
             if k.startswith(head) and v is not None}
    return _build(PlanningConfig, given)
