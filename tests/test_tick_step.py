"""The one tick step (`cerevla_data.runtime.tick.TickStep`) and its users: every mode's decision,
and the same seed and mode executing the same actions in `cerevla-eval` and `cerevla-deploy run`."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from cerevla_data.errors import InputError
from cerevla_data.runtime.modes import MODES, get_mode
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.runtime.tick import TickStep


class Ramp:
    """A nominal whose chunk k is present + k + row index (so replans are visible)."""

    name = "ramp"

    def reset(self, seed):
        self.calls = 0

    def chunk(self, obs):
        self.calls += 1
        return obs.state + self.calls + np.arange(50)[:, None] * 0.1 * np.ones(6)


class Fixed:
    name = "fixed"

    def __init__(self, delta, alpha=0.5):
        self.delta, self.alpha = delta, alpha

    def reset(self, seed):
        pass

    def propose(self, obs, chunk, age):
        return self.delta, self.alpha


class Vetoes:
    """An evaluator that vetoes every tick with an even index, or raises."""

    def __init__(self, fail=False):
        self.fail, self.executed = fail, []

    def reset(self):
        self.executed.clear()

    def step(self, tick):
        if self.fail:
            raise RuntimeError("broken model")
        veto = tick.frame_index % 2 == 0
        return SimpleNamespace(veto=veto, action=tick.action_nominal if veto else tick.action_native, reason="r")

    def record_executed(self, action):
        self.executed.append(action)


def _obs(q=0.0):
    return RobotObs(np.full(6, 50.0 + q), {})


def _run(step, n=12):
    step.reset(0)
    return [step.decide(t, _obs(), step.propose(_obs())) for t in range(n)]


def test_base_replans_every_r_and_frequent_every_tick():
    base = _run(TickStep(MODES["base"], Ramp(), replan_every=5))
    assert [t.replanned for t in base] == [True, False, False, False, False] * 2 + [True, False]
    assert [t.plan_age for t in base] == [0, 1, 2, 3, 4] * 2 + [0, 1]
    assert all(np.array_equal(t.action, t.a_nom) for t in base)
    frequent = _run(TickStep(MODES["frequent"], Ramp(), replan_every=5))
    assert all(t.replanned and t.plan_age == 0 for t in frequent)


def test_frr_fixes_alpha_and_frr_mod_keeps_the_residuals():
    frr = _run(TickStep(MODES["frr"], Ramp(), Fixed(np.full(6, 2.0), alpha=0.25)), 3)
    mod = _run(TickStep(MODES["frr_mod"], Ramp(), Fixed(np.full(6, 2.0), alpha=0.25)), 3)
    for t in frr:
        assert t.alpha == 1.0 and np.allclose(t.action, t.a_nom + 2.0)
    for t in mod:
        assert t.alpha == 0.25 and np.allclose(t.action, t.a_nom + 0.5)


def test_every_command_is_a_float32_value():
    ticks = _run(TickStep(MODES["frr_mod"], Ramp(), Fixed(np.full(6, 1 / 3), alpha=1 / 7)), 4)
    for t in ticks:
        for a in (t.a_nom, t.a_nat, t.action):
            np.testing.assert_array_equal(a, a.astype(np.float32).astype(np.float64))


@pytest.mark.parametrize("delta, alpha", [(np.full(6, np.nan), 0.5), (np.ones(3), 0.5), (np.ones(6), math.inf),
                                          ("junk", 0.5)])
def test_non_finite_or_malformed_residual_executes_the_nominal(delta, alpha):
    step = TickStep(MODES["cerevla"], Ramp(), Fixed(delta, alpha), Vetoes())
    ticks = _run(step, 3)
    for t in ticks:
        assert np.all(np.isnan(t.a_nat)) and np.array_equal(t.action, t.a_nom)
    assert step.counts["nonfinite_native"] == 3


def test_non_finite_nominal_holds_the_present_position():
    class NaNs(Ramp):
        def chunk(self, obs):
            return np.full((50, 6), np.nan)

    step = TickStep(MODES["frr"], NaNs(), Fixed(np.ones(6)))
    for t in _run(step, 3):
        np.testing.assert_array_equal(t.action, _obs().state)
    assert step.counts["nonfinite_nominal"] == 3


def test_governed_mode_executes_the_governor_and_reports_what_ran():
    ev = Vetoes()
    step = TickStep(MODES["cerevla"], Ramp(), Fixed(np.full(6, 3.0), alpha=1.0), ev)
    step.reset(0)
    for t in range(6):
        tick = step.decide(t, _obs(), step.propose(_obs()))
        step.executed(tick.action)
        assert tick.veto == (t % 2 == 0)
        np.testing.assert_array_equal(tick.action, tick.a_nom if tick.veto else tick.a_nat)
    assert step.counts["vetoes"] == 3 and len(ev.executed) == 6


def test_a_failing_evaluator_fails_closed():
    step = TickStep(MODES["cerevla"], Ramp(), Fixed(np.full(6, 3.0)), Vetoes(fail=True))
    ticks = _run(step, 4)
    assert all(t.veto and t.reason == "evaluator_error" and np.array_equal(t.action, t.a_nom) for t in ticks)
    assert step.counts["evaluator_errors"] == 4 and "broken model" in step.first_evaluator_error


def test_shadow_mode_logs_vetoes_without_applying_them():
    step = TickStep(MODES["frr_mod"], Ramp(), Fixed(np.full(6, 3.0), alpha=1.0), Vetoes())
    ticks = _run(step, 4)
    assert not any(t.veto for t in ticks) and all(np.array_equal(t.action, t.a_nat) for t in ticks)
    assert step.counts["shadow_vetoes"] == 2 and step.counts["vetoes"] == 0


def test_safety_layer_applies_in_every_mode():
    step = TickStep(MODES["frr"], Ramp(), Fixed(np.full(6, 500.0)), safety=SafetyLayer.default())
    for t in _run(step, 3):
        assert np.all(np.abs(t.action - _obs().state) <= SafetyLayer.default().max_step)
        assert t.safety.step_clipped


def test_modes_that_need_parts_refuse_to_start():
    with pytest.raises(ValueError, match="residual"):
        TickStep(MODES["frr"], Ramp())
    with pytest.raises(ValueError, match="evaluator"):
        TickStep(MODES["cerevla"], Ramp(), Fixed(np.ones(6)))
    with pytest.raises(InputError, match="unknown mode"):
        get_mode("fast")


# ------------------------------------------------------------------ eval == deploy on the twin
@pytest.fixture(scope="module")
def h5_path(tmp_path_factory):
    from synthetic_labels import synthetic_labels

    from cerevla_data.tables import FEATURE_NAMES
    from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights
    from cerevla_models.h5.artifact import save_h5

    table = synthetic_labels(seed=5)
    model = H5Classifier(alpha=1.0).fit(table.select(FEATURE_NAMES).to_numpy(), table["label"].to_numpy(),
                                        h5_sample_weights(table))
    return save_h5(model, tmp_path_factory.mktemp("h5") / "h5.json")


@pytest.mark.parametrize("mode, seed", [("base", 3), ("frequent", 4), ("frr", 2), ("frr_mod", 5), ("cerevla", 2),
                                        ("h1_only", 2), ("h5_only", 6), ("h1_h5", 2), ("vla_corrector", 3),
                                        ("vla_corrector_ogg", 1), ("future_rtc@2", 3), ("future_rtc_oracle@4", 5),
                                        ("rtc@2", 4), ("base@3", 3)])
def test_eval_and_deploy_execute_the_same_actions(tmp_path, h5_path, peer_models, mode, seed, capsys):
    """`cerevla-eval`'s worker and `cerevla-deploy run --robot.type=sim` on one seed and mode (the
    full governor with the estimator on rendered frames, the others with the truth stand-in)."""
    from cerevla_data.runtime.future_rtc import FutureRTCConfig
    from cerevla_data.runtime.planners import PlanningConfig
    from cerevla_data.runtime.vla_corrector import VLACorrectorConfig
    from cerevla_deploy.control.cli import main
    from cerevla_deploy.evaluation.evaluate import EvalConfig, _Worker
    from cerevla_deploy.control.runlog import read_ticks
    from cerevla_models.consequence.governor import GovernorConfig

    gov = GovernorConfig(delta=1e-3)
    governed = get_mode(mode).governed
    perception = "estimator" if mode == "cerevla" else "truth"
    planning = PlanningConfig(vla_corrector=VLACorrectorConfig(dynamics=str(peer_models["dynamics"])),
                              future_rtc=FutureRTCConfig(handoff=str(peer_models["handoff"])))
    worker = _Worker(EvalConfig("so101_orange_basket", "noisy_expert", str(h5_path) if governed else None,
                                "geometric", gov, perception, planning=planning))
    ref = worker.episode(mode, seed, max_ticks=150)
    argv = ["run", "--robot.type=sim", f"--seed={seed}", f"--mode={mode}", "--residual.type=noisy_expert",
            "--realtime=false", "--max_ticks=150", f"--log.dir={tmp_path}", "--log.name=run", "--governor.delta=1e-3",
            f"--perception.source={perception}",
            f"--vla_corrector.dynamics={peer_models['dynamics']}", f"--future_rtc.handoff={peer_models['handoff']}",
            "--safety.policy_deadline_s=60"]  # a loaded CI box must not turn this equality test into a stall
    if governed:
        argv.append(f"--h5={h5_path}")
    assert main(argv) == 0
    capsys.readouterr()
    render = json.loads((tmp_path / "run.summary.json").read_text())["render_ms"]  # the cameras' time, if rendered
    assert (render is not None) == (perception == "estimator")
    assert render is None or 0 < render["p50"] <= render["p99"]
    ticks = read_ticks(tmp_path / "run.mcap")
    sent = np.array([t["a_exec"] for t in ticks])
    np.testing.assert_array_equal(sent, ref.log.arrays()["action"])
    assert sum(t["replanned"] for t in ticks) == ref.counts["replans"]
    if governed:
        vetoes = [t["veto"] for t in ticks]
        assert sum(vetoes) == ref.counts["vetoes"] and 0 < sum(vetoes)
        assert mode != "cerevla" or sum(vetoes) < len(vetoes)
