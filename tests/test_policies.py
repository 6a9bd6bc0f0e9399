"""Twin policies: expert succeeds, the nominal is imperfect and seeded, chunks have the right shape."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.policies import CHUNK, Expert, NominalConfig, ScriptedNominal
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.view import TwinView


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


def test_chunks_are_50_actions_in_range(twin):
    obs = TwinView()(twin.reset(0))
    for policy in (Expert(twin), ScriptedNominal(twin)):
        policy.reset(0)
        chunk = policy.chunk(obs)
        assert chunk.shape == (CHUNK, 6) and np.all(np.isfinite(chunk))
        assert np.all(chunk[:, :5] >= -100) and np.all(chunk[:, :5] <= 100)


def test_nominal_noise_is_seeded_and_knob_scales_it(twin):
    obs = TwinView()(twin.reset(0))
    nom = ScriptedNominal(twin)
    nom.reset(4)
    a = nom.chunk(obs)
    nom.reset(4)
    assert np.array_equal(a, nom.chunk(obs))
    perfect = ScriptedNominal(twin, NominalConfig(imperfection=0.0))
    perfect.reset(4)
    assert np.allclose(perfect.estimate(obs), obs.env_state[:3])


def test_nominal_plans_from_perception_not_truth(twin):
    """The VLA stand-in reads the robot's view (RobotObs.env_state), never the twin's true state."""
    obs = TwinView()(twin.reset(0))
    nom = ScriptedNominal(twin, NominalConfig(imperfection=0.0))
    nom.reset(1)
    seen = nom.chunk(obs)
    shifted = replace(obs, env_state=obs.env_state + np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0]))
    nom.reset(1)
    assert not np.allclose(nom.chunk(shifted), seen)  # it follows what it perceives
    unseen = replace(obs, env_state=np.r_[np.full(3, np.nan), obs.env_state[3:]])
    nom.reset(1)
    nom.observe(obs)
    nom.observe(unseen)
    np.testing.assert_array_equal(nom.estimate(unseen), obs.env_state[:3])  # unseen: keeps its last estimate


@pytest.mark.parametrize("mode", ["base", "frequent", "base@2"])
def test_nominal_staleness_is_counted_in_ticks_not_calls(twin, mode):
    """Whatever the replan schedule (every 5 ticks, every tick, a delayed query), the object the
    nominal plans from is the one perceived `lag` = 6 ticks before the observation it plans on."""
    from cerevla_data.runtime.modes import get_mode
    from cerevla_data.runtime.tick import TickStep

    obs0 = TwinView()(twin.reset(0))
    nom = ScriptedNominal(twin, NominalConfig(imperfection=0.0))
    planned = []
    real = nom.planner.chunk
    nom.planner.chunk = lambda state, eef, goal, obj, held: planned.append(obj.copy()) or real(state, eef, goal, obj, held)
    m = get_mode(mode)
    step = TickStep(m, nom, replan_every=5)
    step.reset(0)
    observations = [replace(obs0, env_state=obs0.env_state + np.r_[0.001 * t, 0, 0, 0, 0, 0]) for t in range(21)]
    ticks = []
    for t, obs in enumerate(observations):
        before = len(planned)
        step.decide(t, obs, step.propose(obs))
        if len(planned) > before:
            ticks.append(t)
    delay = m.delay or 0
    # the tick of the observation each chunk was planned from, then lag ticks before it
    seen_at = [max(t - (delay if i else 0) - 6, 0) for i, t in enumerate(ticks)]
    np.testing.assert_allclose([p[0] for p in planned], [observations[s].env_state[0] for s in seen_at])
    assert ticks[-1] >= 15


def test_expert_reads_the_truth_and_plans_once_per_tick(twin):
    truth = twin.reset(2)
    obs = TwinView()(truth)
    expert = Expert(twin)
    expert.reset(2)
    first = expert.chunk(obs)
    assert expert.chunk(replace(obs, env_state=obs.env_state + 1.0)) is first  # same true state: the same plan
    with pytest.raises(RuntimeError):
        expert.chunk(replace(obs, sim=None))


@pytest.mark.slow
def test_expert_succeeds_on_9_of_10_seeds_and_base_on_fewer(twin):
    runner = Runner(twin)
    seeds = range(100, 110)
    expert = [runner.run(s, "expert").success for s in seeds]
    base = [runner.run(s, "base").success for s in seeds]
    assert sum(expert) >= 9
    assert sum(base) < sum(expert)
