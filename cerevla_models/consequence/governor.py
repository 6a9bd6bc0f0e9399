"""The execution governor of `eq:veto` / `eq:governed_action`: keep the FRR action or revert to nominal.

    v = d * [q1 < tau1] * [qK < tauK] * [||dr_CF||_2 >= delta],   a_G = a_N if v else a_S,

with ``d = [||a_S - a_N||_2 > d_min]``. Recomputed every tick, no episode budget, no state.

Gates (Table II). `gates` names the terms of eq:veto that apply; d always does. The full
governor is all three (``cerevla``); the paper's component rows are ``h1_only`` =
d * [q1 < tau1] * [||dr_CF|| >= delta] (H1 alone: its score and the size of the change it
predicts, both from the one-step model), ``h5_only`` = d * [qK < tauK], and ``h1_h5`` =
d * [q1 < tau1] * [qK < tauK] (the two consequence scores without the relation-change floor).
A term that is left out is True, so the thresholds stay the chosen ones (no infinities).

Non-finite inputs. A non-finite native action is never executed: the nominal action is
returned, flagged. A non-finite evidence term (q1, qK or the relation change) is read as the
worst case for the residual: q as -inf, ||dr_CF|| as +inf, so its gate fires and the decision
falls to the remaining finite terms and d. Reason: the governor's only authority is to withhold
the residual, and a residual the evaluator cannot score has not earned execution; a naive
``nan < tau`` is False and would silently keep it. Each such decision is flagged in `reason`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from cerevla_data.runtime.modes import CF, GATES, H1, H5

RETAIN = "retain"
VETO = "veto"
NO_DIFFERENCE = "no_difference"  # d = 0: nothing to govern, the native action is (nearly) nominal
NATIVE_NONFINITE = "native_nonfinite"
RETAIN_NONFINITE_EVIDENCE = "retain_nonfinite_evidence"
VETO_NONFINITE_EVIDENCE = "veto_nonfinite_evidence"


@dataclass(frozen=True, slots=True)
class GovernorConfig:
    tau1: float = 0.0  # H1 score threshold
    tauK: float = 0.0  # H5 margin threshold
    delta: float = 0.0  # minimum ||dr_CF||_2 for a veto
    d_min: float = 0.0  # ||a_S - a_N||_2 above this counts as a nontrivial difference (d = 1)


class Decision(NamedTuple):  # a tuple: ~5x cheaper to build per tick than a frozen dataclass
    veto: bool
    action: np.ndarray  # the caller's a_nominal or a_native array itself, not a copy
    reason: str


def check_gates(gates) -> tuple[str, ...]:
    gates = tuple(gates)
    unknown = [g for g in gates if g not in GATES]
    if unknown or len(set(gates)) != len(gates):
        raise ValueError(f"gates must be distinct terms of {GATES}, got {gates}")
    return gates


class Governor:
    __slots__ = ("config", "gates", "_h1", "_h5", "_cf", "_delta2", "_d_min2")

    def __init__(self, config: GovernorConfig = GovernorConfig(), gates=GATES):
        self.config = config
        self.gates = check_gates(gates)
        self._h1, self._h5, self._cf = H1 in self.gates, H5 in self.gates, CF in self.gates
        # squared thresholds: compare squared norms and skip a sqrt per tick
        self._delta2 = config.delta * abs(config.delta)
        self._d_min2 = config.d_min * abs(config.d_min)

    def decide(
        self, a_nominal: np.ndarray, a_native: np.ndarray, q1: float, qK: float, cf_relation_change: np.ndarray
    ) -> Decision:
        """One tick. `cf_relation_change` is the vector dr_CF = dr_S - dr_N of `eq:cf_relation`."""
        diff = a_native - a_nominal
        gap2 = float(np.dot(diff, diff))  # non-finite if a_native is (or absurdly large: ~1e154)
        if not math.isfinite(gap2):
            return Decision(True, a_nominal, NATIVE_NONFINITE)
        if gap2 <= self._d_min2:
            return Decision(False, a_native, NO_DIFFERENCE)
        cf2 = float(np.dot(cf_relation_change, cf_relation_change)) if self._cf else 0.0
        # only the terms that apply can make the evidence non-finite
        finite = (not self._h1 or math.isfinite(q1)) and (not self._h5 or math.isfinite(qK)) and math.isfinite(cf2)
        if not finite:
            q1 = q1 if math.isfinite(q1) else -math.inf
            qK = qK if math.isfinite(qK) else -math.inf
            cf2 = cf2 if math.isfinite(cf2) else math.inf
        c = self.config
        veto = ((not self._h1 or q1 < c.tau1) and (not self._h5 or qK < c.tauK)
                and (not self._cf or cf2 >= self._delta2))
        if finite:
            return Decision(veto, a_nominal if veto else a_native, VETO if veto else RETAIN)
        reason = VETO_NONFINITE_EVIDENCE if veto else RETAIN_NONFINITE_EVIDENCE
        return Decision(veto, a_nominal if veto else a_native, reason)


def veto_mask(
    config: GovernorConfig, q1: np.ndarray, qK: np.ndarray, cf_norm: np.ndarray, differs: np.ndarray | bool = True,
    gates=GATES,
) -> np.ndarray:
    """Vectorized `eq:veto` over many anchors (the terms in `gates`), with the same non-finite
    reading as `decide`."""
    gates = check_gates(gates)
    veto = np.asarray(differs) & np.ones(np.shape(q1), dtype=bool)
    if H1 in gates:
        veto &= np.where(np.isfinite(q1), q1, -np.inf) < config.tau1
    if H5 in gates:
        veto &= np.where(np.isfinite(qK), qK, -np.inf) < config.tauK
    if CF in gates:
        veto &= np.where(np.isfinite(cf_norm), cf_norm, np.inf) >= config.delta
    return veto
