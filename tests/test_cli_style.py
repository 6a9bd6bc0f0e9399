"""One flag style across the four tools (LeRobot's: underscores, dots between section and field),
with the old hyphenated spellings accepted for one release behind a deprecation line."""

from __future__ import annotations

import re

import pytest

from cerevla_data.cli import build as build_data
from cerevla_data.cli.runner import modern_spellings
from cerevla_deploy.evaluation.evaluate import build as build_eval
from cerevla_models.cli import build as build_models


@pytest.mark.parametrize("build", [build_data, build_models, build_eval], ids=["data", "models", "eval"])
def test_every_flag_is_spelled_with_underscores_and_dots(build):
    from cerevla_data.cli.runner import _option_strings

    flags = {f for f in _option_strings(build()) if f.startswith("--")}
    assert flags and not [f for f in flags if not re.fullmatch(r"--[a-z0-9_]+(\.[a-z0-9_]+)*", f)]


def test_old_hyphenated_flags_still_parse_with_a_deprecation_line(capsys):
    parser = build_models()
    argv = modern_spellings(parser, ["choose-thresholds", "labels.parquet", "--h5", "h5.json", "--min-br=0.8",
                                     "--d-min", "0.1", "--out", "t.json"])
    assert argv == ["choose-thresholds", "labels.parquet", "--h5", "h5.json", "--min_br=0.8", "--d_min", "0.1",
                    "--out", "t.json"]
    err = capsys.readouterr().err
    assert "--min-br is deprecated" in err and "use --min_br" in err and "--d-min is deprecated" in err
    args = parser.parse_args(argv)
    assert (args.min_br, args.d_min) == (0.8, 0.1)


def test_values_and_unknown_flags_are_left_alone(capsys):
    parser = build_data()
    argv = ["label", "in.parquet", "--out", "--my-file", "--no-such-flag"]
    assert modern_spellings(parser, argv) == argv
    assert capsys.readouterr().err == ""


def test_deploy_takes_the_governor_flags_as_eval_spells_them(tmp_path, capsys):
    from cerevla_deploy.control.cli import _normalize, governor_config
    from cerevla_deploy.control.configuration_deploy import GovernorSection

    assert _normalize(["--governor.tauK=0.3", "--json"]) == ["--governor.tau_k=0.3", "--json=true"]
    assert "--governor.tauK is deprecated; use --governor.tau_k" in capsys.readouterr().err
    thresholds = tmp_path / "thr.json"
    thresholds.write_text('{"governor": {"tau1": 1.0, "tauK": 2.0, "delta": 3.0, "d_min": 0.0}}')
    cfg = governor_config(GovernorSection(tau_k=0.5, thresholds=str(thresholds)), explicit={"governor.tau_k"})
    assert (cfg.tau1, cfg.tauK, cfg.delta) == (1.0, 0.5, 3.0)  # the explicit flag wins over the file
