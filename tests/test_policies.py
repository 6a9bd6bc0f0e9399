"""Twin policies: expert succeeds, the nominal is imperfect and seeded, chunks have the right shape."""

from __future__ import annotations

import numpy as np
import pytest

from cerevla_data.sim.policies import CHUNK, Expert, NominalConfig, ScriptedNominal
from cerevla_data.sim.rollout import Runner
from cerevla_data.sim.twin import Twin


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


def test_chunks_are_50_actions_in_range(twin):
    obs = twin.reset(0)
    for policy in (Expert(twin), ScriptedNominal(twin)):
        policy.reset(0)
        chunk = policy.plan(obs)
        assert chunk.shape == (CHUNK, 6) and np.all(np.isfinite(chunk))
        assert np.all(chunk[:, :5] >= -100) and np.all(chunk[:, :5] <= 100)


def test_nominal_noise_is_seeded_and_knob_scales_it(twin):
    obs = twin.reset(0)
    nom = ScriptedNominal(twin)
    nom.reset(4)
    a = nom.plan(obs)
    nom.reset(4)
    assert np.array_equal(a, nom.plan(obs))
    perfect = ScriptedNominal(twin, NominalConfig(imperfection=0.0))
    perfect.reset(4)
    assert np.allclose(perfect.estimate(obs), obs.env_state[:3])


@pytest.mark.slow
def test_expert_succeeds_on_9_of_10_seeds_and_base_on_fewer(twin):
    runner = Runner(twin)
    seeds = range(100, 110)
    expert = [runner.run(s, "expert").success for s in seeds]
    base = [runner.run(s, "base").success for s in seeds]
    assert sum(expert) >= 9
    assert sum(base) < sum(expert)
