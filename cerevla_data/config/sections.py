"""The config sections several commands share, so a concept has one spelling in every tool.

| section | flags | used by |
| --- | --- | --- |
| `ResidualConfig` | `--residual.type=none\\|frr\\|noisy_expert`, `--residual.path=DIR` (frr) | collect, calibrate-error-model, cerevla-eval (+ tune), cerevla-deploy run |
| `PerceptionSection` | `--perception.source=estimator\\|truth\\|error_model:FILE`, `--perception.config=FILE` | collect, perceive, cerevla-eval, cerevla-deploy run |
| `GovernorSection` | `--governor.h1`, `--governor.thresholds`, `--governor.tau1`, `--governor.tau_k`, `--governor.delta`, `--governor.d_min` | collect, calibrate-error-model, label, cerevla-eval, cerevla-deploy run |
| `PolicySection` | `--policy.path`, `--policy.device` | cerevla-eval (cerevla-deploy's `--policy` has the same fields and more) |
| `Planning` | `--delay`, `--vla_corrector.*`, `--future_rtc.*`, `--rtc.*` | cerevla-eval, cerevla-deploy run |
| `Executor` | `--workers`, `--executor=local\\|ray`, `--address` | collect, calibrate-error-model, label, cerevla-eval |

`LEGACY` maps the spellings of earlier releases (`--residual frr:DIR`, `--perception truth`,
`--h1 SPEC`, `--thresholds FILE`, `--governor.tauK`) onto these, for one release.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import draccus

from cerevla_data.errors import InputError
from cerevla_data.rollout.pool import EXECUTORS
from cerevla_data.runtime.future_rtc import FutureRTCConfig
from cerevla_data.runtime.planners import PlanningConfig
from cerevla_data.runtime.rtc import RTCConfig
from cerevla_data.runtime.sources import STAND_IN
from cerevla_data.runtime.vla_corrector import VLACorrectorConfig
from cerevla_data.sim.policies.noisy_expert import NoisyExpertConfig
from cerevla_data.sim.view import PERCEPTION_DEFAULT, check_source

class Choice:
    """What a choice section adds to `draccus.ChoiceRegistry` (listed beside it: draccus reads a
    section as a choice only when the registry is a direct base): `--SECTION.type=NAME` as `.type`,
    and `DEFAULT`, the choice when none is given."""

    DEFAULT: ClassVar[str]

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    @classmethod
    def default_choice_name(cls) -> str:
        return cls.DEFAULT


@dataclass
class ResidualConfig(Choice, draccus.ChoiceRegistry):
    """The residual proposal: `--residual.type=none | frr | noisy_expert` (the twin's named stand-in)."""

    DEFAULT = "none"

    @property
    def spec(self) -> str | None:
        """The residual source spec `make_residual` reads (`frr:DIR`, `noisy_expert`), None for none."""
        return None


@ResidualConfig.register_subclass("none")
@dataclass
class NoResidualConfig(ResidualConfig):
    """No residual: only the modes without one (base, frequent, the peers) run."""


@ResidualConfig.register_subclass("frr")
@dataclass
class FRRResidualConfig(ResidualConfig):
    """A trained FRR (`cerevla-models train-frr`)."""

    path: str | None = None
    device: str = "cpu"

    @property
    def spec(self) -> str | None:
        if not self.path:
            raise InputError(None, "--residual.type=frr needs --residual.path=DIR")
        return f"frr:{self.path}"


@ResidualConfig.register_subclass(STAND_IN)
@dataclass
class NoisyExpertResidualConfig(ResidualConfig):
    """The twin's stand-in: the privileged expert's correction plus noise (`cerevla_data.sim.policies.noisy_expert`).
    Its parameters are read by `cerevla-deploy run`; collection and evaluation run the defaults."""

    bias_std: float = NoisyExpertConfig.bias_std
    noise_std: float = NoisyExpertConfig.noise_std
    max_delta: float = NoisyExpertConfig.max_delta
    alpha: float = NoisyExpertConfig.alpha

    @property
    def spec(self) -> str | None:
        return STAND_IN


def residual_flags(spec: str) -> list[str]:
    """An old `--residual SPEC` as today's flags."""
    kind, _, path = spec.partition(":")
    if kind == "stand_in":
        kind = STAND_IN
    return [f"--residual.type={kind}"] + ([f"--residual.path={path}"] if path else [])


@dataclass
class PerceptionSection:
    """Where the robot's view of the object comes from."""

    # the twin's: estimator (the orange estimator on its rendered cameras, what the arm has), truth (the
    # simulator's state, a named stand-in) or error_model:FILE (a calibrated stand-in for the estimator)
    source: str = PERCEPTION_DEFAULT
    # a real camera setup's calibrations and scene (`cerevla-deploy calibrate-camera --out`): the estimator
    # on recorded videos (perceive) or on the arm's cameras (cerevla-deploy run)
    config: str | None = None

    def check(self) -> "PerceptionSection":
        check_source(self.source)
        return self


@dataclass
class GovernorSection:
    """The consequence layer: its H1, and eq:veto's thresholds (flags > `--governor.thresholds` file > defaults)."""

    h1: str | None = None  # H1 provider: geometric | rssm:DIR (default: the one the H5 was fitted with)
    thresholds: str | None = None  # JSON of `choose-thresholds` / `cerevla-eval tune`; explicit flags still win
    tau1: float | None = None  # H1 threshold (default 0.0)
    tau_k: float | None = None  # H5 margin threshold, tauK of eq:veto (default 0.0)
    delta: float | None = None  # min ||dr_CF|| for a veto, m (default 0.0)
    d_min: float | None = None  # min ||a_S - a_N|| that counts as a difference (default 0.0)

    def explicit(self) -> dict[str, float]:
        """The thresholds given as flags, by `GovernorConfig` field name."""
        names = {"tau1": "tau1", "tau_k": "tauK", "delta": "delta", "d_min": "d_min"}
        return {names[k]: float(v) for k in names if (v := getattr(self, k)) is not None}


@dataclass
class PolicySection:
    """A LeRobot policy folder as the frozen nominal (default: the scripted stand-in)."""

    path: str | None = None  # `save_pretrained` / `lerobot-train` checkpoint folder
    device: str = "cpu"  # torch device it runs on


@dataclass(kw_only=True)
class Planning:
    """The comparison modes' planning parameters (defaults in their dataclasses)."""

    delay: int = PlanningConfig.delay  # simulated inference delay of future_rtc / rtc, ticks (1..R)
    vla_corrector: VLACorrectorConfig = field(default_factory=VLACorrectorConfig)
    future_rtc: FutureRTCConfig = field(default_factory=FutureRTCConfig)
    rtc: RTCConfig = field(default_factory=RTCConfig)

    @property
    def planning(self) -> PlanningConfig:
        return PlanningConfig(self.delay, self.vla_corrector, self.future_rtc, self.rtc)


@dataclass(kw_only=True)
class Executor:
    """Where episodes run (`cerevla_data.rollout.pool`)."""

    workers: int = 1  # processes (spawn; one env each), or the CPUs of a local Ray
    executor: str = "local"  # local: this process or a process pool; ray: Ray tasks (the same output)
    address: str | None = None  # a Ray cluster (--executor ray; default: a local Ray with --workers CPUs)

    def check_executor(self) -> None:
        if self.executor not in EXECUTORS:
            raise InputError(None, f"--executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.workers < 1:
            raise InputError(None, f"--workers must be at least 1, got {self.workers}")
        if self.address and self.executor != "ray":
            raise InputError(None, "--address names a Ray cluster: it needs --executor ray")


def image_size_flags(flag: str):
    """An old `--image_size WxH` as today's `--image_size=[W,H]`."""
    def translate(value: str) -> list[str]:
        w, _, h = value.lower().partition("x")
        return [f"--{flag}=[{w},{h}]"]
    return translate


def _one(flag: str):
    return lambda value: [f"{flag}={value}"]


# Spellings of earlier releases, by the sections a command has.
LEGACY = {
    "residual": {"residual": residual_flags},
    "perception": {"perception": _one("--perception.source")},
    "governor": {"h1": _one("--governor.h1"), "thresholds": _one("--governor.thresholds"),
                 "governor.tauK": _one("--governor.tau_k")},
}
