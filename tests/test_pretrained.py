"""The one model base: every trained model's folder round-trips through `save_pretrained` /
`from_pretrained` with its type recorded, and a broken folder is one InputError naming it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cerevla_data.errors import InputError
from cerevla_models.dynamics import DynamicsConfig, DynamicsModel
from cerevla_models.frr import FRRConfig, FRRModel
from cerevla_models.handoff.configuration_handoff import HandoffConfig
from cerevla_models.handoff.modeling_handoff import HandoffModel
from cerevla_models.pretrained import CONFIG_NAME, STATS_NAME, PretrainedConfig, kind_of
from cerevla_models.rssm import RSSMConfig, RSSMModel


def _stats(model):
    rng = np.random.default_rng(0)
    return {k: rng.normal(size=4) for k in model.stat_keys}


MODELS = {
    "frr": lambda: FRRModel(FRRConfig(hidden_dim=16, flow_width=8, flow_blocks=1, time_embed_dim=8)),
    "rssm": lambda: RSSMModel(RSSMConfig(embed_dim=8, hidden_dim=8, latent_dim=4, mlp_dim=8)),
    "dynamics": lambda: DynamicsModel(DynamicsConfig(width=8, blocks=1, action_embed_dim=4)),
    "handoff": lambda: HandoffModel(HandoffConfig(hidden=8, layers=1)),
}


def test_every_model_type_is_registered():
    assert set(MODELS) <= set(PretrainedConfig.registry)
    assert PretrainedConfig.registry["frr"] is FRRConfig


@pytest.mark.parametrize("kind", sorted(MODELS))
def test_round_trip_keeps_weights_config_and_stats(kind, tmp_path):
    torch.manual_seed(0)
    model = MODELS[kind]()
    if model.stat_keys:
        model.set_stats(_stats(model))
    model.save_pretrained(tmp_path)
    assert kind_of(tmp_path) == kind
    back = type(model).from_pretrained(tmp_path)
    assert back.cfg == model.cfg
    for (name, a), (_, b) in zip(model.state_dict().items(), back.state_dict().items()):
        assert torch.equal(a, b), name
    for k in model.stat_keys:
        np.testing.assert_allclose(np.asarray(back.get_stats()[k], np.float64),
                                   np.asarray(model.get_stats()[k], np.float64), rtol=1e-6)


def test_a_folder_written_before_the_type_was_recorded_still_loads(tmp_path):
    model = MODELS["dynamics"]()
    model.set_stats(_stats(model))
    model.save_pretrained(tmp_path)
    doc = json.loads((tmp_path / CONFIG_NAME).read_text())
    del doc["type"]
    (tmp_path / CONFIG_NAME).write_text(json.dumps(doc))
    assert DynamicsModel.from_pretrained(tmp_path).cfg == model.cfg
    assert kind_of(tmp_path) is None


def test_another_models_folder_is_refused_naming_it(tmp_path):
    model = MODELS["dynamics"]()
    model.set_stats(_stats(model))
    model.save_pretrained(tmp_path)
    with pytest.raises(InputError, match="a dynamics config, not handoff") as err:
        HandoffModel.from_pretrained(tmp_path)
    assert err.value.path == str(tmp_path)


@pytest.mark.parametrize("damage, message", [
    (lambda d: (d / STATS_NAME).unlink(), "missing normalization.json"),
    (lambda d: (d / CONFIG_NAME).write_text("{"), "unreadable dynamics checkpoint"),
    (lambda d: (d / CONFIG_NAME).write_text(json.dumps({"width": 8, "depth": 3})), "unknown dynamics config keys: depth"),
    (lambda d: (d / "model.safetensors").write_bytes(b"not safetensors"), "unreadable dynamics checkpoint"),
])
def test_a_broken_folder_is_one_input_error(tmp_path, damage, message):
    model = MODELS["dynamics"]()
    model.set_stats(_stats(model))
    model.save_pretrained(tmp_path)
    damage(tmp_path)
    with pytest.raises(InputError, match=message):
        DynamicsModel.from_pretrained(tmp_path)


def test_export_refuses_a_peer_model_by_its_recorded_type(tmp_path, capsys):
    from cerevla_models.cli import main

    model = MODELS["handoff"]()
    model.set_stats(_stats(model))
    model.save_pretrained(tmp_path)
    assert main(["export", str(tmp_path)]) == 2
    assert "a handoff checkpoint; export takes frr or rssm" in capsys.readouterr().err
