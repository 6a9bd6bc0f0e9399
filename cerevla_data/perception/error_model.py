"""A calibrated error model of the orange estimator: what it reports without rendering.

The deterministic part is geometry: each camera's view of the orange from ray casts
(`perception.raycast`) goes through the estimator's own steps after segmentation (rest plane,
basket floor, held test, confidence threshold, choice of camera). This model is the rest: how
the rendered estimator departs from that emulation, measured per camera and situation class
(`place/visibility`, e.g. `front/table/partial`) on calibration episodes:
- `p_drop`: the emulation sees the orange, the rendered estimator does not (a miss);
- `residual`: where both see it, the rendered position's error from a reference, the
  confidence error and whether the held test disagrees: an empirical pool, sampled. The
  reference is the emulated position where the emulation explains the error (occlusion, the
  held point), the truth where its own error is noise that a pool would only add to (a whole
  orange on the table): per class, the one the rendered positions lie closer to (median);
- `p_add` / `added`: the emulation sees nothing, the rendered estimator sees the orange (its
  error from the truth, confidence, held test, pixels).
A class with fewer than MIN_EVENTS calibration ticks falls back to the camera's visibility class
over all places, then to the camera.
- `persistence_`: the rendered estimator's errors are correlated in time (the same blob edge, the
  same shading, from one tick to the next), so the model holds a draw for a while: each tick
  renews the draws with probability 1 - persistence_, else repeats the last tick's (in the same
  class, the same pool entry), which makes the lag-k autocorrelation of a class's errors
  persistence_ ** k. Fitted as the lag-1 autocorrelation of the per-camera residuals (rendered -
  emulated position) over consecutive calibration ticks of one episode where both see the orange;
  0 (a fresh draw every tick) for a model calibrated before it was measured.
Plain JSON; `fit` returns self, learned attributes end in _.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cerevla_data.atomic import write_json
from cerevla_data.errors import InputError
from cerevla_data.perception.config import PerceptionConfig
from cerevla_data.perception.orange import WHOLE, CameraEstimate
from cerevla_data.perception.raycast import MAX_SAMPLES

FORMAT = "cerevla.error_model/1"
PLACES = ("table", "basket", "held", "air")  # where the orange truly is (see sim.error_view.place)
VISIBILITY = ("whole", "partial", "hidden")  # ray-cast visible fraction >= WHOLE, > 0, 0
ANY = "*"
MIN_EVENTS = 30  # calibration ticks a class needs before its own statistics are used
MAX_POOL = 2000  # pool entries kept per class (evenly spaced over the calibration ticks)
POOL_DECIMALS = 6  # metres: 1 um
RESIDUAL_COLS = ("dx", "dy", "dz", "dconf", "flip_held_test")
REFERENCES = ("emulation", "truth")  # what a class's residual positions are relative to
ADDED_COLS = ("dx", "dy", "dz", "conf", "at_grasp", "pixels")
MAX_PERSISTENCE = 0.99  # a draw is always renewed eventually


def visibility(fraction: float) -> str:
    return "hidden" if fraction <= 0 else "whole" if fraction >= WHOLE else "partial"


def class_key(camera: str, place: str, vis: str) -> str:
    return f"{camera}/{place}/{vis}"


@dataclass
class ClassStats:
    """One class's calibration counts and pools."""

    n_seen: int  # ticks the emulation saw the orange
    n_drop: int  # ... of which the rendered estimator did not
    n_unseen: int  # ticks the emulation did not see it
    n_add: int  # ... of which the rendered estimator did
    residual: np.ndarray  # (m, 5) RESIDUAL_COLS
    added: np.ndarray  # (k, 6) ADDED_COLS
    reference: str = "emulation"  # of the residual positions, one of REFERENCES

    @property
    def p_drop(self) -> float:
        return self.n_drop / self.n_seen if self.n_seen else 0.0

    @property
    def p_add(self) -> float:
        return self.n_add / self.n_unseen if self.n_unseen else 0.0

    def stats(self) -> dict[str, Any]:
        err = np.linalg.norm(self.residual[:, :3], axis=1) * 1e3 if len(self.residual) else np.zeros(0)
        out = {"reference": self.reference, "n_seen": self.n_seen, "n_drop": self.n_drop, "p_drop": round(self.p_drop, 5),
               "n_unseen": self.n_unseen, "n_add": self.n_add, "p_add": round(self.p_add, 5),
               "residual_median_mm": None, "residual_p95_mm": None, "held_test_flip_rate": None}
        if len(err):  # of the pool the model samples from
            out["held_test_flip_rate"] = round(float(self.residual[:, 4].mean()), 5)
            out["residual_median_mm"] = round(float(np.median(err)), 3)
            out["residual_p95_mm"] = round(float(np.percentile(err, 95)), 3)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"n_seen": self.n_seen, "n_drop": self.n_drop, "n_unseen": self.n_unseen, "n_add": self.n_add,
                "reference": self.reference, "residual": self.residual.tolist(), "added": self.added.tolist()}

    @classmethod
    def from_dict(cls, d: Any, where: str, path) -> "ClassStats":
        try:
            counts = [int(d[k]) for k in ("n_seen", "n_drop", "n_unseen", "n_add")]
            residual = np.asarray(d["residual"], np.float64).reshape(-1, len(RESIDUAL_COLS))
            added = np.asarray(d["added"], np.float64).reshape(-1, len(ADDED_COLS))
            reference = str(d["reference"])
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(path, f"classes.{where}: missing or malformed entry ({type(err).__name__}: {err})") from None
        n_seen, n_drop, n_unseen, n_add = counts
        finite = np.isfinite(residual).all() and np.isfinite(added).all()
        if min(counts) < 0 or n_drop > n_seen or n_add > n_unseen or not finite:
            raise InputError(path, f"classes.{where}: counts must satisfy 0 <= drops <= seen, 0 <= adds <= unseen; "
                             "pools finite")
        if reference not in REFERENCES:
            raise InputError(path, f"classes.{where}.reference is {reference!r}, expected one of {', '.join(REFERENCES)}")
        return cls(n_seen, n_drop, n_unseen, n_add, residual, added, reference)


def lag_autocorrelation(errors: np.ndarray, episode: np.ndarray, tick: np.ndarray, lag: int = 1) -> tuple[float, int]:
    """(autocorrelation, pairs) of error vectors (n, d) at `lag` ticks within an episode: the mean
    removed, the inner products of the pairs over the geometric mean of their squared norms."""
    errors = np.asarray(errors, np.float64)
    ok = np.isfinite(errors).all(axis=1)
    key = {(e, t): i for i, (e, t, good) in enumerate(zip(episode.tolist(), tick.tolist(), ok)) if good}
    pairs = np.array([(i, key[(e, t + lag)]) for (e, t), i in key.items() if (e, t + lag) in key], dtype=int)
    if len(pairs) < 2:
        return 0.0, 0
    centred = errors - errors[ok].mean(axis=0)
    a, b = centred[pairs[:, 0]], centred[pairs[:, 1]]
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return (float((a * b).sum() / den) if den > 0 else 0.0), len(pairs)


def _pool(rows: np.ndarray, width: int) -> np.ndarray:
    """At most MAX_POOL rows, rounded as the JSON keeps them (so stats survive a round trip)."""
    rows = np.asarray(rows, np.float64).reshape(-1, width)
    if len(rows) > MAX_POOL:
        rows = rows[np.linspace(0, len(rows) - 1, MAX_POOL).round().astype(int)]
    return np.round(rows, POOL_DECIMALS)


class ErrorModel:
    """`ErrorModel(config).fit(records)`; `perturb(...)` turns emulated camera estimates into
    what the rendered estimator would report, drawing from `rng`."""

    def __init__(self, config: PerceptionConfig, calibration: Mapping[str, Any] | None = None,
                 max_samples: int = MAX_SAMPLES):
        self.config = config
        self.calibration = dict(calibration or {})  # provenance: episodes, seeds, modes, ticks, figures
        self.max_samples = int(max_samples)  # the emulation's ray-cast samples per camera (`RayCaster`)
        self.persistence_ = 0.0
        self.persistence_fit_: dict[str, Any] = {}

    # -- fitting --------------------------------------------------------------------------
    def fit(self, records: Mapping[str, np.ndarray]) -> "ErrorModel":
        """`records`: per tick `place` (index into PLACES), `truth` (n, 3), and per camera
        `<cam>.fraction`, `<cam>.{e,r}_seen`, `<cam>.{e,r}_xyz` (n, 3), `<cam>.{e,r}_conf`,
        `<cam>.{e,r}_at`, `<cam>.r_pixels`: e = emulation, r = rendered estimator; with `mode`,
        `seed` and `tick` (which episode, which tick) the draws' persistence is fitted too."""
        place = np.asarray(records["place"])
        self._fit_persistence(records)
        self.classes_: dict[str, ClassStats] = {}
        every = np.ones(len(place), bool)
        for cam in self.config.cameras:
            vis = np.array([visibility(f) for f in records[f"{cam}.fraction"]])
            for p in (*PLACES, ANY):
                at = every if p == ANY else place == PLACES.index(p)
                for v in (*VISIBILITY, ANY):
                    sel = at & (every if v == ANY else vis == v)
                    self.classes_[class_key(cam, p, v)] = self._class(records, cam, sel)
        return self

    def _fit_persistence(self, r: Mapping[str, np.ndarray]) -> None:
        if not all(k in r for k in ("mode", "seed", "tick")):
            return
        episode = np.array([f"{m}/{s}" for m, s in zip(r["mode"], r["seed"])])
        errs, eps, ticks = [], [], []
        for cam in self.config.cameras:
            both = r[f"{cam}.e_seen"].astype(bool) & r[f"{cam}.r_seen"].astype(bool)
            errs.append(np.where(both[:, None], r[f"{cam}.r_xyz"] - r[f"{cam}.e_xyz"], np.nan))
            eps.append(np.char.add(episode, f"/{cam}"))
            ticks.append(np.asarray(r["tick"]))
        errs, eps, ticks = np.concatenate(errs), np.concatenate(eps), np.concatenate(ticks)
        rho, pairs = lag_autocorrelation(errs, eps, ticks, 1)
        rho5, _ = lag_autocorrelation(errs, eps, ticks, 5)
        self.persistence_ = float(np.clip(rho, 0.0, MAX_PERSISTENCE))
        self.persistence_fit_ = {"lag1": round(rho, 4), "lag5": round(rho5, 4), "pairs": pairs}

    @staticmethod
    def _class(r: Mapping[str, np.ndarray], cam: str, sel: np.ndarray) -> ClassStats:
        e_seen, r_seen = r[f"{cam}.e_seen"].astype(bool), r[f"{cam}.r_seen"].astype(bool)
        both = sel & e_seen & r_seen
        r_xyz = r[f"{cam}.r_xyz"][both]
        errors = {"emulation": r_xyz - r[f"{cam}.e_xyz"][both], "truth": r_xyz - r["truth"][both]}
        spread = {k: float(np.median(np.linalg.norm(v, axis=1))) if len(v) else 0.0 for k, v in errors.items()}
        reference = "truth" if spread["truth"] < spread["emulation"] else "emulation"
        residual = np.column_stack([errors[reference], r[f"{cam}.r_conf"][both] - r[f"{cam}.e_conf"][both],
                                    r[f"{cam}.r_at"][both] != r[f"{cam}.e_at"][both]])
        add = sel & ~e_seen & r_seen
        added = np.column_stack([r[f"{cam}.r_xyz"][add] - r["truth"][add], r[f"{cam}.r_conf"][add],
                                 r[f"{cam}.r_at"][add], r[f"{cam}.r_pixels"][add]])
        return ClassStats(int((sel & e_seen).sum()), int((sel & e_seen & ~r_seen).sum()), int((sel & ~e_seen).sum()),
                          int(add.sum()), _pool(residual, len(RESIDUAL_COLS)), _pool(added, len(ADDED_COLS)), reference)

    def resolved(self, camera: str, place: str, vis: str, event: str) -> ClassStats:
        """The class's statistics for `event` ("seen": drops and residuals, "unseen": adds), or
        its fallback when it has fewer than MIN_EVENTS such calibration ticks."""
        keys = (class_key(camera, place, vis), class_key(camera, ANY, vis), class_key(camera, ANY, ANY))
        for key in keys:
            st = self.classes_.get(key)
            if st is not None and (st.n_seen if event == "seen" else st.n_unseen) >= MIN_EVENTS:
                return st
        return self.classes_[keys[-1]]

    # -- sampling -------------------------------------------------------------------------
    def perturb(self, per_cam: Mapping[str, CameraEstimate | None], fractions: Mapping[str, float], place: str,
                truth: np.ndarray, closed: bool, rng: np.random.Generator) -> dict[str, CameraEstimate | None]:
        """Emulated camera estimates (before the estimator combines them) -> sampled rendered ones.
        `closed`: the gripper is in its holding range (the held test can pass only then). Two
        uniform draws per camera, whatever happens, so a tick's draws never shift."""
        out = {}
        for cam in self.config.cameras:
            u_event, u_pick = rng.random(2)
            e = per_cam.get(cam)
            vis = visibility(fractions[cam])
            if e is not None:
                st = self.resolved(cam, place, vis, "seen")
                if u_event < st.p_drop:
                    out[cam] = None
                elif len(st.residual):
                    d = st.residual[int(u_pick * len(st.residual))]
                    conf = float(np.clip(e.confidence + d[3], self.config.min_confidence, 1.0))
                    base = e.xyz if st.reference == "emulation" else np.asarray(truth, np.float64)
                    out[cam] = CameraEstimate(base + d[:3], conf, closed and bool(e.at_grasp) != bool(d[4]), e.pixels)
                else:
                    out[cam] = e
            else:
                st = self.resolved(cam, place, vis, "unseen")
                if u_event < st.p_add and len(st.added):
                    d = st.added[int(u_pick * len(st.added))]
                    out[cam] = CameraEstimate(np.asarray(truth, np.float64) + d[:3], float(d[3]), closed and bool(d[4]),
                                              float(d[5]))
                else:
                    out[cam] = None
        return out

    # -- JSON -----------------------------------------------------------------------------
    def stats(self) -> dict[str, dict[str, Any]]:
        return {key: st.stats() for key, st in self.classes_.items()}

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "perception": self.config.to_dict(), "emulation": {"max_samples": self.max_samples},
                "calibration": self.calibration, "stats": self.stats(),
                "persistence": {"value": self.persistence_, **self.persistence_fit_},
                "classes": {k: st.to_dict() for k, st in self.classes_.items()}}

    @classmethod
    def from_dict(cls, d: Any, path: str | Path | None = None) -> "ErrorModel":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            got = d.get("format") if isinstance(d, dict) else type(d).__name__
            raise InputError(path, f"not an error model (format {got!r}, expected {FORMAT!r})")
        try:
            samples = int(d["emulation"]["max_samples"])
        except (KeyError, TypeError, ValueError):
            raise InputError(path, "emulation.max_samples (ray-cast samples per camera) missing or not a number") from None
        if samples < 1:
            raise InputError(path, f"emulation.max_samples must be positive, got {samples}")
        model = cls(PerceptionConfig.from_dict(d.get("perception"), path), d.get("calibration"), samples)
        classes = d.get("classes")
        if not isinstance(classes, dict):
            raise InputError(path, "no 'classes' table")
        model.classes_ = {k: ClassStats.from_dict(v, k, path) for k, v in classes.items()}
        persistence = d.get("persistence", {"value": 0.0})  # absent: a model from before it was measured
        value = persistence.get("value") if isinstance(persistence, dict) else None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= MAX_PERSISTENCE:
            raise InputError(path, f"persistence.value must be a number in [0, {MAX_PERSISTENCE}], got {value!r}")
        model.persistence_ = float(value)
        model.persistence_fit_ = {k: v for k, v in persistence.items() if k != "value"}
        missing = [class_key(c, ANY, ANY) for c in model.config.cameras if class_key(c, ANY, ANY) not in model.classes_]
        if missing:
            raise InputError(path, f"classes lack {', '.join(missing)} (every camera needs its overall class)")
        if d.get("stats") != model.stats():
            raise InputError(path, "its stats do not match its class tables (edited or damaged file)")
        return model


def write_error_model(model: ErrorModel, path: str | Path) -> Path:
    return write_json(model.to_dict(), path)


def read_error_model(path: str | Path) -> ErrorModel:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "error model not found (make one with `cerevla-data calibrate-error-model`)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(path, f"not a readable JSON error model ({type(err).__name__})") from None
    return ErrorModel.from_dict(doc, path)
