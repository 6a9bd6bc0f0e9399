"""Anchor selection: threshold, room for K ticks, stride, stratified per-episode cap, seed."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from cerevla_data.cli import main
from cerevla_data.errors import InputError
from cerevla_data.labels.anchors import AnchorConfig, select_anchors


def _frames(n_ep=2, n=20, seed=0) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for e in range(n_ep):
        for f in range(n):
            nom = rng.normal(size=6)
            gap = 0.0 if f % 3 == 0 else 1.0  # every third tick: no correction
            rows.append({"episode_index": e, "frame_index": f, "stage": int(f >= n // 2),
                         "action_nominal": nom.tolist(), "action_native": (nom + gap).tolist()})
    return pl.DataFrame(rows)


def test_threshold_and_room_for_k():
    a = select_anchors(_frames(), AnchorConfig(k=5))
    assert not (a["frame_index"] % 3 == 0).any()  # no-correction ticks are not anchors
    assert a["frame_index"].max() == 14  # t + K - 1 <= 19, and 15 has no correction
    assert np.allclose(a["correction_norm"], np.sqrt(6.0))
    assert select_anchors(_frames(), AnchorConfig(min_correction=10.0)).height == 0


def test_stride_keeps_every_nth_candidate():
    full = select_anchors(_frames())
    strided = select_anchors(_frames(), AnchorConfig(stride=2))
    for e in (0, 1):
        f = full.filter(pl.col("episode_index") == e)["frame_index"].to_list()
        assert strided.filter(pl.col("episode_index") == e)["frame_index"].to_list() == f[::2]


def test_cap_is_stratified_by_stage_and_seeded():
    a = select_anchors(_frames(), AnchorConfig(per_episode=6, seed=1))
    per = a.group_by("episode_index", "stage").len()
    assert per["len"].to_list() == [3, 3, 3, 3]
    again = select_anchors(_frames(), AnchorConfig(per_episode=6, seed=1))
    other = select_anchors(_frames(), AnchorConfig(per_episode=6, seed=2))
    assert a.equals(again) and not a.equals(other)


def test_cap_gives_leftover_to_the_other_stage():
    f = _frames().filter((pl.col("stage") == 0) | (pl.col("frame_index") == 11))
    a = select_anchors(f, AnchorConfig(per_episode=5, k=1))
    assert a.group_by("episode_index").len()["len"].to_list() == [5, 5]
    assert (a["stage"] == 1).sum() == 2  # the one place-stage candidate per episode is kept


def test_missing_columns_are_a_clear_error():
    with pytest.raises(InputError, match="action_native"):
        select_anchors(_frames().drop("action_native"), path="x.parquet")


def test_cli_caps_per_episode_and_names_a_missing_input(tmp_path, capsys):
    src, out = tmp_path / "frames.parquet", tmp_path / "anchors.parquet"
    _frames().write_parquet(src)
    assert main(["anchors", str(src), "--out", str(out), "--per_episode", "4", "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["anchors"] == 8 == pl.read_parquet(out).height
    assert main(["anchors", str(tmp_path / "nope.parquet"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
