"""report.py: the Table I / II rows of the comparison and ablation modes, and the plots at 100 %."""

from __future__ import annotations

import numpy as np
import polars as pl

from cerevla_deploy.evaluation.evaluate import EPISODE_SCHEMA
from cerevla_deploy.evaluation.report import paired_table, source_agreement, write_plots, write_report


def _episodes(modes: dict[str, list[bool]]) -> pl.DataFrame:
    rows = []
    for mode, success in modes.items():
        for seed, ok in enumerate(success):
            rows.append({"mode": mode, "seed": seed, "success": ok, "ticks": 300 + seed, "vetoes": 3 * seed,
                         "action_d3": 1.0 + seed, "eef_jerk": 2.0, "span_s": 10.0, "command_jerk": 1.0, "accel_rms": 5.0,
                         "overhead_ms": 0.5 if "1" in mode or mode == "cerevla" else None,
                         "overhead_p50_ms": 0.5 if "1" in mode or mode == "cerevla" else None,
                         "replans": 60, "triggers": 0})
    return pl.DataFrame(rows, schema=EPISODE_SCHEMA)


def test_plots_survive_a_mode_at_100_percent(tmp_path):
    """The Wilson bound at 10/10 is 1 - 1e-16: the error bar must not go negative."""
    table = paired_table(_episodes({"base": [True] * 10, "rtc@2": [False] * 10}), ["base", "rtc@2"])
    assert len(write_plots(table, tmp_path)) == 2


def test_rows_use_the_registry_titles_and_the_ablations_fill_table_ii(tmp_path):
    modes = ["base", "frr", "future_rtc@4", "base@2", "h1_only", "cerevla"]
    ep = _episodes({m: [True, False, True, True] for m in modes})
    summary = write_report(tmp_path, "so101_orange_basket", ep, modes, ["setup line"], None, "H1 geometric + H5")
    text = (tmp_path / "report.md").read_text()
    for title in ("| FutureRTC (d = 4) |", "| Base (d = 2, uncompensated) |", "| H1 only |",
                  "| CereVLA (H1 geometric + H5) |"):
        assert title in text, title
    assert set(summary["ablations"]) == {"h1_only"} and summary["cerevla"] is not None
    assert np.isclose(summary["ablations"]["h1_only"]["veto_rate"], 100 * ep.filter(pl.col("mode") == "h1_only")["vetoes"].sum()
                      / ep.filter(pl.col("mode") == "h1_only")["ticks"].sum())


def test_a_delayed_row_is_paired_with_base_at_its_own_delay(tmp_path):
    """future_rtc@4 against base@4 (what compensation does), not against base at d = 0 (what the delay
    costs); a delayed row whose base@D did not run stays against base."""
    ep = _episodes({"base": [True] * 4, "base@4": [False, False, True, True], "future_rtc@4": [True, False, True, False],
                    "rtc@2": [False] * 4})
    modes = ["base", "base@4", "future_rtc@4", "rtc@2"]
    table = paired_table(ep, modes)
    rows = {r["mode"]: r for r in table.iter_rows(named=True)}
    assert rows["future_rtc@4"]["reference"] == "base@4" and (rows["future_rtc@4"]["n01"], rows["future_rtc@4"]["n10"]) == (1, 1)
    assert rows["base@4"]["reference"] == "base" and rows["base@4"]["net"] == -50.0
    assert rows["rtc@2"]["reference"] == "base" and rows["base"]["reference"] is None
    write_report(tmp_path, "so101_orange_basket", ep, modes, [], None, "H5")
    text = (tmp_path / "report.md").read_text()
    assert "| FutureRTC (d = 4) | 50.00 [15.0, 85.0] | 25.00/25.00/+0.00 | Base (d = 4, uncompensated) |" in text
    assert "paired with the uncompensated base at the same delay" in text


def test_the_governor_against_frr_mod_is_split_by_base_outcome(tmp_path):
    """Where base succeeds the governor can only undo FRR's harm, where base fails only give up its
    recovery: each side's discordant pairs counted on its own seeds."""
    ep = _episodes({"base": [True, True, True, False, False, False],
                    "frr_mod": [False, False, True, True, True, False],
                    "cerevla": [True, True, True, False, True, False]})
    summary = write_report(tmp_path, "so101_orange_basket", ep, ["base", "frr_mod", "cerevla"], [], None, "H5")
    split = summary["vs_frr_mod"]["cerevla"]["by_base"]
    assert split["succeeds"] == {"n": 3, "n01": 2, "n10": 0, "mcnemar_p": 0.5}
    assert split["fails"] == {"n": 3, "n01": 0, "n10": 1, "mcnemar_p": 1.0}
    assert "| 2/1 | 6 | 2/0 of 3 (0.500) | 0/1 of 3 (1.000) |" in (tmp_path / "report.md").read_text()


def test_a_row_on_its_own_schedule_is_paired_with_base_at_that_schedule(tmp_path):
    ep = _episodes({"base": [True] * 4, "base_r10": [False, False, True, True],
                    "vla_corrector_r10": [True, False, True, False], "frequent": [True] * 4})
    rows = {r["mode"]: r for r in paired_table(ep, ["base", "base_r10", "vla_corrector_r10", "frequent"]).iter_rows(named=True)}
    assert rows["vla_corrector_r10"]["reference"] == "base_r10" and (rows["vla_corrector_r10"]["n01"], rows["vla_corrector_r10"]["n10"]) == (1, 1)
    assert rows["base_r10"]["reference"] == "base" and rows["frequent"]["reference"] == "base"
    alone = paired_table(ep.filter(pl.col("mode") != "base_r10"), ["base", "vla_corrector_r10"])
    assert alone.filter(pl.col("mode") == "vla_corrector_r10")["reference"].item() == "base"
    three = ["base", "base_r10", "vla_corrector_r10"]
    write_report(tmp_path, "so101_orange_basket", ep.filter(pl.col("mode").is_in(three)), three, [], None, "H5")
    text = (tmp_path / "report.md").read_text()
    assert "paired with base at that R" in text and "same delay" not in text


def test_source_agreement_pairs_the_two_perception_runs_seed_by_seed():
    stand_in = _episodes({"base": [True, False, True, True], "cerevla": [True, True, False, False]})
    # the rendered run misses seed 3 of cerevla (unfinished): only the seeds both ran are compared
    rendered = _episodes({"base": [True, True, True, False], "cerevla": [True, True, True]})
    out = source_agreement(stand_in, rendered)
    assert out["base"]["n"] == 4 and out["base"]["agreement"] == 50.0
    assert out["base"]["stand_in_success"] == 75.0 and out["base"]["rendered_success"] == 75.0
    assert out["base"]["rendered_vs_stand_in"]["n01"] == 1 and out["base"]["rendered_vs_stand_in"]["n10"] == 1
    assert out["cerevla"]["n"] == 3 and np.isclose(out["cerevla"]["agreement"], 200 / 3)
    assert out["cerevla"]["rendered_vs_stand_in"]["net"] > 0
