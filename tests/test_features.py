"""The 21-d feature table: values by hand and against a naive per-row reference, causality, nulls."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
from lerobot_fixtures import FIXTURE

from cerevla_data.cli import main
from cerevla_data.errors import InputError
from cerevla_data.labels.features import KEYS, compute_features
from cerevla_data.labels.h1 import relations
from cerevla_data.sim.tasks.base import utility
from cerevla_data.tables import FEATURE_NAMES, WINDOWS

N_EP, T = 2, 12


class FakeH1:
    """A per-row provider with known outputs, so the plumbing is tested without the twin."""

    name = "fake"
    requires = ("action_native", "action_nominal")

    def relation_change(self, frames: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        diff = np.stack(frames["action_native"].to_numpy()) - np.stack(frames["action_nominal"].to_numpy())
        d_native = np.zeros((len(frames), 7))
        d_native[:, :6] = 1e-3 * diff
        return np.zeros((len(frames), 7)), d_native

    def reset(self) -> None: ...
    def relation_change_tick(self, row):  # pragma: no cover - not used by features
        raise NotImplementedError
    def record_executed(self, action) -> None: ...


def _table(columns: dict[str, np.ndarray]) -> pl.DataFrame:
    out = {}
    for name, v in columns.items():
        if v.ndim == 2:
            out[name] = pl.Series(name, v.astype(np.float32)).cast(pl.Array(pl.Float32, v.shape[1]))
        else:
            out[name] = v
    return pl.DataFrame(out)


def synthetic(seed: int = 0) -> dict[str, np.ndarray]:
    """2 episodes x 12 ticks with random vectors; stages change mid-episode."""
    rng = np.random.default_rng(seed)
    n = N_EP * T
    stage = np.tile(np.r_[np.zeros(5), np.ones(4), np.full(3, 2)], N_EP).astype(np.int8)
    return {
        "episode_index": np.repeat(np.arange(N_EP), T).astype(np.int64),
        "frame_index": np.tile(np.arange(T), N_EP).astype(np.int64),
        "state": rng.normal(0, 30, (n, 6)),
        "action": rng.normal(0, 30, (n, 6)),
        "action_nominal": rng.normal(0, 30, (n, 6)),
        "action_native": rng.normal(0, 30, (n, 6)),
        "alpha": rng.uniform(0, 1, n).astype(np.float32),
        "stage": stage,
        "eef_pos": rng.uniform(-0.3, 0.3, (n, 3)),
        "env_state": rng.uniform(-0.3, 0.3, (n, 6)),
    }


def reference(cols: dict[str, np.ndarray], h1: FakeH1, time_limit: int = 600) -> np.ndarray:
    """The definitions in features.py, written as plain loops over rows (float32 inputs, like the table)."""
    f32 = {k: (v.astype(np.float32).astype(np.float64) if v.dtype.kind == "f" else v) for k, v in cols.items()}
    n = len(f32["frame_index"])
    out = np.zeros((n, len(FEATURE_NAMES)))
    col = {name: i for i, name in enumerate(FEATURE_NAMES)}
    r = relations(f32["eef_pos"], f32["env_state"])
    frame = _table(cols)
    d_n, d_s = h1.relation_change(frame)
    for i in range(n):
        ep, t, s = f32["episode_index"][i], f32["frame_index"][i], int(f32["stage"][i])
        rows = [j for j in range(n) if f32["episode_index"][j] == ep and f32["frame_index"][j] <= t]
        out[i, col["h1_score"]] = utility(r[i] + d_s[i], s) - utility(r[i] + d_n[i], s)
        out[i, col["log_cf_relation_norm"]] = np.log(np.linalg.norm(d_s[i] - d_n[i]) + 1e-6)
        out[i, col["dist_obj_eef"]] = np.linalg.norm(r[i, 0:3])
        out[i, col["dist_obj_goal"]] = np.linalg.norm(r[i, 3:6])
        out[i, col["closure_error"]] = abs(r[i, 6])
        out[i, col["episode_progress"]] = t / time_limit
        for w in WINDOWS:
            last = rows[-w:]
            back = rows[max(len(rows) - 1 - w, 0)]
            out[i, col[f"stage_progress_{w}"]] = utility(r[i], s) - utility(r[back], s)
            res = [np.linalg.norm(f32["action_native"][j] - f32["action_nominal"][j]) for j in last]
            out[i, col[f"residual_norm_mean_{w}"]] = np.mean(res)
            cos = []
            for j in last:
                a, b = f32["action_nominal"][j] - f32["state"][j], f32["action_native"][j] - f32["state"][j]
                na, nb = np.linalg.norm(a), np.linalg.norm(b)
                cos.append(a @ b / (na * nb) if na > 1e-6 and nb > 1e-6 else 0.0)
            out[i, col[f"cos_nominal_native_mean_{w}"]] = np.mean(cos)
            out[i, col[f"alpha_mean_{w}"]] = np.mean([f32["alpha"][j] for j in last])
        out[i, col[f"stage_onehot_{('approach', 'place', 'closure')[s]}"]] = 1.0
    return out


def values(features: pl.DataFrame) -> np.ndarray:
    return features.select(FEATURE_NAMES).to_numpy()


def test_names_order_and_dtypes():
    f = compute_features(_table(synthetic()), FakeH1())
    assert f.columns == [*KEYS, *FEATURE_NAMES]
    assert all(f.schema[c] == pl.Float64 for c in FEATURE_NAMES)
    assert f.height == N_EP * T and f.null_count().sum_horizontal().item() == 0


def test_matches_naive_reference():
    cols = synthetic(1)
    got = values(compute_features(_table(cols), FakeH1()))
    np.testing.assert_allclose(got, reference(cols, FakeH1()), rtol=1e-9, atol=1e-12)


def test_hand_computed_values():
    cols = synthetic()
    n = N_EP * T
    t = cols["frame_index"].astype(np.float64)
    cols["alpha"] = t.astype(np.float32)  # mean of the last 10 at t = 11: mean(2..11) = 6.5
    cols["state"] = np.zeros((n, 6))
    cols["action_nominal"] = np.tile([1.0, 0, 0, 0, 0, 0], (n, 1))
    cols["action_native"] = np.tile([1.0, 0, 0, 0, 0, 0], (n, 1))
    cols["action_native"][:, 1] = 4.0 / 3.0  # residual (0, 4/3): norm 4/3; cos = 1 / sqrt(1 + 16/9) = 0.6
    cols["stage"] = np.zeros(n, np.int8)
    cols["env_state"] = np.tile([0.3, 0.0, 0.0, 0.3, 0.4, 0.0], (n, 1))  # obj-goal distance 0.4
    cols["eef_pos"] = np.zeros((n, 3))
    cols["eef_pos"][:, 0] = 0.01 * t  # 1 cm per tick toward the orange
    f = compute_features(_table(cols), None).filter(pl.col("episode_index") == 0)
    at = {int(k): row for k, row in zip(f["frame_index"], f.iter_rows(named=True))}
    assert at[11]["alpha_mean_10"] == pytest.approx(6.5) and at[11]["alpha_mean_25"] == pytest.approx(5.5)
    assert at[0]["alpha_mean_50"] == 0.0
    assert at[5]["residual_norm_mean_10"] == pytest.approx(4 / 3, rel=1e-6)
    assert at[5]["cos_nominal_native_mean_25"] == pytest.approx(0.6, rel=1e-6)
    assert at[11]["stage_progress_10"] == pytest.approx(0.10, rel=1e-5)  # 10 ticks back
    assert at[5]["stage_progress_10"] == pytest.approx(0.05, rel=1e-5)  # back to the first tick
    assert at[0]["stage_progress_50"] == 0.0
    assert at[3]["dist_obj_eef"] == pytest.approx(0.27, rel=1e-6)
    assert at[3]["dist_obj_goal"] == pytest.approx(0.4, rel=1e-6) and at[3]["closure_error"] == 0.0
    assert at[6]["episode_progress"] == 6 / 600
    assert (at[6]["stage_onehot_approach"], at[6]["stage_onehot_place"], at[6]["stage_onehot_closure"]) == (1, 0, 0)
    assert at[6]["h1_score"] is None and at[6]["log_cf_relation_norm"] is None


def test_cosine_is_zero_without_motion():
    cols = synthetic()
    cols["action_native"] = cols["state"].copy()  # no native increment: no direction
    f = compute_features(_table(cols), None)
    assert (f["cos_nominal_native_mean_10"] == 0.0).all()


def test_no_future_leak():
    cols = synthetic(2)
    base = values(compute_features(_table(cols), FakeH1()))
    rng = np.random.default_rng(9)
    for cut in (0, 4, 10):
        changed = {k: v.copy() for k, v in cols.items()}
        later = changed["frame_index"] > cut
        for k in ("state", "action", "action_nominal", "action_native", "eef_pos", "env_state"):
            changed[k][later] = rng.normal(0, 50, changed[k][later].shape)
        changed["alpha"][later] = rng.uniform(0, 1, later.sum())
        changed["stage"][later] = (changed["stage"][later] + 1) % 3
        got = values(compute_features(_table(changed), FakeH1()))
        early = ~later
        assert np.array_equal(got[early], base[early]), f"features at t <= {cut} changed"
        assert not np.array_equal(got[later], base[later])


def test_windows_restart_per_episode():
    cols = synthetic(3)
    both = compute_features(_table(cols), FakeH1())
    second = {k: v[cols["episode_index"] == 1] for k, v in cols.items()}
    alone = compute_features(_table(second), FakeH1())
    assert np.array_equal(values(both.filter(pl.col("episode_index") == 1)), values(alone))
    first = both.filter((pl.col("episode_index") == 1) & (pl.col("frame_index") == 0))
    assert first["alpha_mean_50"].item() == pytest.approx(float(second["alpha"][0]))
    assert first["stage_progress_50"].item() == 0.0


def test_deterministic_and_order_independent():
    frame = _table(synthetic(4))
    a = compute_features(frame, FakeH1())
    b = compute_features(frame.sample(fraction=1.0, shuffle=True, seed=5), FakeH1())
    assert a.equals(b) and a.equals(compute_features(frame, FakeH1()))


def test_list_columns_match_array_columns():
    frame = _table(synthetic(5))
    lists = frame.with_columns(pl.col(c).cast(pl.List(pl.Float32)) for c, t in frame.schema.items() if isinstance(t, pl.Array))
    assert compute_features(lists, FakeH1()).equals(compute_features(frame, FakeH1()))


def test_missing_columns_give_nulls_for_what_needs_them():
    cols = synthetic()
    partial = _table({k: v for k, v in cols.items() if k not in ("env_state", "eef_pos", "stage")})
    f = compute_features(partial, FakeH1())
    needs_relation = ["h1_score", "log_cf_relation_norm", "dist_obj_eef", "dist_obj_goal", "closure_error"]
    needs_stage = [c for c in FEATURE_NAMES if c.startswith(("stage_progress", "stage_onehot"))]
    for c in FEATURE_NAMES:
        assert f[c].null_count() == (f.height if c in needs_relation + needs_stage else 0), c


def test_missing_keys_is_a_clear_error():
    with pytest.raises(InputError, match="frame_index"):
        compute_features(_table(synthetic()).drop("frame_index"), None)


def test_real_robot_recording(tmp_path: Path):
    out = tmp_path / "frames.parquet"
    assert main(["convert", str(FIXTURE), "--out", str(out)]) == 0
    frames = pl.read_parquet(out)

    class Unused(FakeH1):
        requires = ("action_native", "action_nominal", "state")

        def relation_change(self, frames):  # pragma: no cover - must not be called
            raise AssertionError("provider called without its columns")

    f = compute_features(frames, Unused())
    assert f.height == frames.height
    assert f["episode_progress"].null_count() == 0
    assert f["episode_progress"].max() == pytest.approx(frames["frame_index"].max() / 600)
    assert all(f[c].null_count() == f.height for c in ("dist_obj_eef", "dist_obj_goal", "h1_score", "residual_norm_mean_10"))


def test_empty_frames_give_the_empty_schema():
    f = compute_features(_table(synthetic()).head(0), FakeH1())
    assert f.height == 0 and f.columns == [*KEYS, *FEATURE_NAMES]
