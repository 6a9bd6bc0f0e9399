"""One configuration system across the four tools: every command a draccus dataclass, one flag
style (LeRobot's: underscores, dots between section and field), one spelling per concept, one
precedence rule for the governor's thresholds; old spellings parse for one release behind a
deprecation line."""

from __future__ import annotations

import json
import re

import pytest

from cerevla_data.cli import TOOL as DATA
from cerevla_data.config.parse import CommandConfig, flags_of, normalize, parse
from cerevla_data.config.sections import GovernorSection
from cerevla_data.errors import InputError
from cerevla_deploy.control.cli import TOOL as DEPLOY
from cerevla_deploy.evaluation.cli import TOOL as EVAL
from cerevla_models.cli import TOOL as MODELS

TOOLS = {"data": DATA, "models": MODELS, "eval": EVAL, "deploy": DEPLOY}
COMMANDS = [(t, c) for t, tool in TOOLS.items() for c in tool.commands]


def _flags(command) -> frozenset[str]:
    return flags_of(command.load().CONFIG).names


@pytest.mark.parametrize("tool, command", COMMANDS, ids=[f"{t}-{c.name}" for t, c in COMMANDS])
def test_every_command_is_a_config_dataclass_with_underscores_and_dots(tool, command):
    module = command.load()
    assert issubclass(module.CONFIG, CommandConfig) and callable(module.handle) and module.__doc__
    names = _flags(command)
    assert "json" in names
    assert not [f for f in names if not re.fullmatch(r"[a-z0-9_]+(\.[a-z0-9_]+)*", f)]


@pytest.mark.parametrize("concept, flags", [
    ("residual", {"residual.type", "residual.path"}),
    ("perception", {"perception.source"}),
    ("thresholds", {"governor.thresholds"}),
])
def test_a_concept_has_one_spelling_in_every_command_that_takes_it(concept, flags):
    takers = [c for _, c in COMMANDS if flags & _flags(c)]
    assert len(takers) >= 3, concept  # collect, eval, deploy at least
    for c in takers:
        assert flags <= _flags(c), (c.name, concept)
    old = {"residual": "residual", "perception": "perception", "thresholds": "thresholds"}[concept]
    assert not [c.name for _, c in COMMANDS if old in _flags(c)]  # no bare `--residual SPEC` flag left


def test_help_lists_every_subcommand_with_its_whole_summary(capsys):
    for tool in TOOLS.values():
        assert tool.main(["--help"]) == 0
        out = capsys.readouterr().out
        for c in tool.commands:
            assert f"  {c.name}" in out
    assert "report" in EVAL.usage() and "Table III" in " ".join(EVAL.usage().split())


def test_old_hyphenated_flags_still_parse_with_a_deprecation_line(capsys):
    cfg = parse(MODELS.commands[1].load().CONFIG, ["labels.parquet", "--h5", "h5.json", "--min-br=0.8", "--d-min",
                                                   "0.1", "--out", "t.json"], "cerevla-models choose-thresholds")
    assert (cfg.min_br, cfg.d_min, str(cfg.labels)) == (0.8, 0.1, "labels.parquet")
    err = capsys.readouterr().err
    assert "--min-br is deprecated" in err and "use --min_br" in err and "--d-min is deprecated" in err


def test_old_concept_spellings_map_onto_the_sections(capsys):
    from cerevla_deploy.evaluation.evaluate import EvaluateConfig

    old = ["--out", "o", "--residual", "frr:/m/frr", "--perception", "truth", "--h1", "geometric", "--thresholds",
           "thr.json", "--governor.tauK", "-0.5"]
    cfg = parse(EvaluateConfig, old, "cerevla-eval")
    assert (cfg.residual.type, cfg.residual.spec, cfg.perception.source) == ("frr", "frr:/m/frr", "truth")
    assert (cfg.governor.h1, cfg.governor.thresholds, cfg.governor.tau_k) == ("geometric", "thr.json", -0.5)
    err = capsys.readouterr().err
    assert "--residual frr:/m/frr is deprecated" in err and "use --residual.type=frr --residual.path=/m/frr" in err
    assert len(err.strip().splitlines()) == 5


def test_values_are_left_alone_and_unknown_flags_are_one_line(capsys):
    from cerevla_data.cli.label import LabelCommandConfig

    tokens, _ = normalize(LabelCommandConfig, ["in.parquet", "--out", "--my-file", "--resume"], "cerevla-data label")
    assert tokens == ["--source=in.parquet", "--out=--my-file", "--resume=true"]
    assert capsys.readouterr().err == ""
    with pytest.raises(InputError, match="no-such-flag"):
        parse(LabelCommandConfig, ["in.parquet", "--out", "x", "--no-such-flag=1"], "cerevla-data label")
    with pytest.raises(InputError, match="missing --out"):
        parse(LabelCommandConfig, ["in.parquet"], "cerevla-data label")


def test_lists_take_brackets_commas_or_repeats_and_a_path_implies_its_type():
    from cerevla_data.cli.collect import CollectConfig
    from cerevla_data.cli.convert import ConvertConfig

    a = parse(ConvertConfig, ["d", "--out", "f", "--map", "state=s", "--map", "action=a"], "convert")
    b = parse(ConvertConfig, ["d", "--out", "f", "--map=[state=s,action=a]"], "convert")
    assert a.map == b.map == ["state=s", "action=a"]
    c = parse(CollectConfig, ["--mode", "frr", "--episodes", "1", "--out", "o", "--residual.path", "/x",
                              "--cameras", "front,wrist"], "collect")
    assert (c.residual.type, c.cameras) == ("frr", ("front", "wrist"))


def test_every_command_reads_a_config_file_and_flags_win(tmp_path):
    from cerevla_deploy.evaluation.evaluate import EvaluateConfig

    f = tmp_path / "eval.yaml"
    f.write_text("out: from_file\nepisodes: 7\nresidual:\n  type: noisy_expert\ngovernor:\n  tau1: 0.25\n")
    cfg = parse(EvaluateConfig, ["--config_path", str(f), "--episodes", "9"], "cerevla-eval")
    assert (str(cfg.out), cfg.episodes, cfg.residual.spec, cfg.governor.tau1) == ("from_file", 9, "noisy_expert", 0.25)
    with pytest.raises(InputError, match="no such config file"):
        parse(EvaluateConfig, ["--config_path", str(tmp_path / "none.yaml")], "cerevla-eval")


def test_one_precedence_rule_for_the_governor_in_every_tool(tmp_path):
    """Defaults, then the thresholds file (the mode's own row), then the flags: eval and deploy
    call the same function."""
    from cerevla_deploy.control import cli as deploy_cli
    from cerevla_deploy.evaluation import evaluate
    from cerevla_models.consequence.thresholds import governor_config

    assert deploy_cli.governor_config is governor_config and evaluate.governor_config is governor_config
    thresholds = tmp_path / "thr.json"
    thresholds.write_text(json.dumps({"governor": {"tau1": 1.0, "tauK": 2.0, "delta": 3.0, "d_min": 0.0},
                                      "rows": {"h5_only": {"governor": {"tauK": 7.0}}}}))
    cfg = governor_config(GovernorSection(tau_k=0.5, thresholds=str(thresholds)))
    assert (cfg.tau1, cfg.tauK, cfg.delta) == (1.0, 0.5, 3.0)
    assert governor_config(GovernorSection(thresholds=str(thresholds)), "h5_only").tauK == 7.0
    assert governor_config(GovernorSection()).tauK == 0.0


def test_the_sections_defaults_are_the_governors():
    from cerevla_models.consequence.governor import GovernorConfig
    from cerevla_models.consequence.thresholds import governor_config

    assert governor_config(GovernorSection()) == GovernorConfig()


def test_the_readme_flag_table_is_every_commands_flags():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "scripts/flag_table.py", "--check"], cwd=root, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
