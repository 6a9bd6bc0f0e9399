"""The execution governor of `eq:veto` / `eq:governed_action`: keep the FRR action or revert to nominal.

    v = d * [q1 < tau1] * [qK < tauK] * [||dr_CF||_2 >= delta],   a_G = a_N if v else a_S,

with ``d = [||a_S - a_N||_2 > d_min]``. Recomputed every tick, no episode budget, no state.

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


class Governor:
    __slots__ = ("config", "_delta2", "_d_min2")

    def __init__(self, config: GovernorConfig = GovernorConfig()):
        self.config = config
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
        cf2 = float(np.dot(cf_relation_change, cf_relation_change))
        finite = math.isfinite(q1) and math.isfinite(qK) and math.isfinite(cf2)
        if not finite:
            q1 = q1 if math.isfinite(q1) else -math.inf
            qK = qK if math.isfinite(qK) else -math.inf
            cf2 = cf2 if math.isfinite(cf2) else math.inf
        c = self.config
        veto = q1 < c.tau1 and qK < c.tauK and cf2 >= self._delta2
        if finite:
            return Decision(veto, a_nominal if veto else a_native, VETO if veto else RETAIN)
        reason = VETO_NONFINITE_EVIDENCE if veto else RETAIN_NONFINITE_EVIDENCE
        return Decision(veto, a_nominal if veto else a_native, reason)


def veto_mask(
    config: GovernorConfig, q1: np.ndarray, qK: np.ndarray, cf_norm: np.ndarray, differs: np.ndarray | bool = True
) -> np.ndarray:
    """Vectorized `eq:veto` over many anchors, with the same non-finite reading as `decide`."""
    q1 = np.where(np.isfinite(q1), q1, -np.inf)
    qK = np.where(np.isfinite(qK), qK, -np.inf)
    cf_norm = np.where(np.isfinite(cf_norm), cf_norm, np.inf)
    return np.asarray(differs) & (q1 < config.tau1) & (qK < config.tauK) & (cf_norm >= config.delta)
