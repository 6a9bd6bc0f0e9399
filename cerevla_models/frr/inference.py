"""FRR at run time: candidates, reference-based selection, modulation (eq:frr_residual_scale,
eq:frr_selection, eq:native_action), and the per-tick residual on top.

Per tick: encode the context once, draw `n_candidates` residual chunks with `heun_steps` Heun
steps (all candidates in one batched forward per velocity evaluation), scale them by s_Delta,
clip the corrected plans to the action bounds, add the zero-residual candidate, and keep the
candidate whose first action is closest to the reference head. `decide` is that whole
computation as one tensor function of the context and the sampling noise: the eager path calls
it, and `cerevla-models export` traces it into one ONNX graph (frr/export.py), so both paths run
the same operations on the same noise, drawn by the residual's seeded torch generator.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from cerevla_data.execution.observation import RobotObs
from cerevla_data.execution.tick import shifted_plan
from cerevla_models.frr.arm_state import ArmState
from cerevla_models.frr.configuration_frr import FRRConfig
from cerevla_models.frr.dataset import Context
from cerevla_models.frr.modeling_frr import CONFIG_NAME, FRRModel

VARIANTS = ("frr", "frr_mod")
BACKENDS = ("auto", "torch", "onnx")


@dataclass
class Proposal:
    delta: torch.Tensor  # (B, A) first-action residual, follower units (0 where non-finite)
    alpha: torch.Tensor  # (B,) sigmoid(f_alpha) (0 where non-finite)
    choice: torch.Tensor  # (B,) selected candidate; 0 = the zero residual
    a_ref: torch.Tensor  # (B, A) reference head, normalized action units
    mode: torch.Tensor  # (B,) generation mode m_t the heads chose


def draw_noise(cfg: FRRConfig, batch: int, generator: torch.Generator) -> torch.Tensor:
    """The Heun integration's starting point, (batch, n_candidates, chunk, A), float32."""
    return torch.randn((batch, cfg.n_candidates, cfg.chunk_len, cfg.action_dim), generator=generator,
                       device=generator.device)


def decide(model: FRRModel, ctx: Context, noise: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(delta, alpha, choice, a_ref, mode) of `Proposal` from a context and its noise."""
    enc = model.encode(ctx)
    heads = model.head_outputs(enc.c, ctx, model.INFERENCE_HEADS)
    mode = model.generation_mode(heads)
    r_hat = model.sample(enc, mode, noise)  # (B, n, chunk, A)
    a_n = ctx.a_nominal[:, None]
    # eq:frr_residual_scale on the first row (the only one that executes or is compared), with
    # the corrected action clipped to the bounds as a clip of the residual itself: the same
    # action, but delta keeps the precision of the residual instead of the action's
    step = r_hat[:, :, 0].clamp(-1, 1) * model.residual_scale
    step = torch.minimum(torch.maximum(step, model.action_low - a_n), model.action_high - a_n)
    steps = torch.cat([torch.zeros_like(a_n), step], dim=1)  # (B, 1 + n, A), zero residual first
    dist = ((model.to_unit(a_n + steps) - heads["a_ref"][:, None]) ** 2).sum(-1)
    choice = dist.argmin(1)  # ties go to the zero residual; a NaN candidate that wins is caught below
    delta = torch.gather(steps, 1, choice[:, None, None].expand(-1, 1, steps.shape[-1]))[:, 0]
    alpha = torch.sigmoid(heads["alpha"][:, 0])
    ok = torch.isfinite(delta).all(1) & torch.isfinite(alpha)
    delta = torch.where(ok[:, None], delta, torch.zeros_like(delta))
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    return delta, alpha, choice, heads["a_ref"], mode


@torch.inference_mode()
def propose(model: FRRModel, ctx: Context, generator: torch.Generator) -> Proposal:
    """Eager proposal for a batch of contexts."""
    return Proposal(*decide(model, ctx, draw_noise(model.cfg, len(ctx.task), generator)))


class Backend(Protocol):
    name: str

    def __call__(self, ctx: Context, noise: torch.Tensor) -> Proposal: ...


class TorchBackend:
    name = "torch"

    def __init__(self, model: FRRModel):
        self.model = model.eval()

    @torch.inference_mode()
    def __call__(self, ctx: Context, noise: torch.Tensor) -> Proposal:
        return Proposal(*decide(self.model, ctx, noise))


class FRRResidual:
    """The trained FRR as a per-tick residual (and a `cerevla_data.sim.residual.ResidualSource`).

    Per tick the caller hands in what the real arm has: the joint reading, the nominal chunk
    with its plan age, and, for a model with visual context, the perception vector
    (cerevla_models/perception.py). s_t comes from the joints and their forward kinematics; the residual keeps its
    own s_t history (the first frame repeated at episode start) and its own noise generator,
    reseeded by `reset(seed)`, so an episode is reproducible on either backend.
    """

    def __init__(self, model: FRRModel | None = None, variant: str = "frr_mod", task_index: int = 0,
                 device: str = "cpu", backend: Backend | None = None, cfg: FRRConfig | None = None):
        if variant not in VARIANTS:
            raise ValueError(f"unknown FRR variant {variant!r}; known: {', '.join(VARIANTS)}")
        if backend is None:
            if model is None:
                raise ValueError("FRRResidual needs a model or a backend")
            backend = TorchBackend(model.to(device))
        self.backend = backend
        self.model = model
        self.cfg = cfg or model.cfg
        self.variant = variant
        self.device = torch.device(device)
        self.task = torch.tensor([task_index], device=self.device)
        self.arm = ArmState()
        self.generator = torch.Generator(device=self.device)
        self.history: deque[np.ndarray] = deque(maxlen=self.cfg.history)
        self.last: Proposal | None = None
        self.reset(0)

    @classmethod
    def load(cls, path: str | Path, variant: str = "frr_mod", task_index: int = 0, device: str = "cpu",
             backend: str = "auto", threads: int = 1) -> "FRRResidual":
        """From a `train-frr` folder. backend "onnx" runs the exported graph (`cerevla-models
        export DIR`) on `threads` onnxruntime threads, "torch" the checkpoint (torch's own thread
        setting), "auto" the graph when the folder has one that matches its checkpoint (and the
        device is the CPU), else the checkpoint."""
        from cerevla_models.frr import export  # onnxruntime: only when a graph may be used

        path = Path(path)
        if backend not in BACKENDS:
            raise ValueError(f"unknown FRR backend {backend!r}; known: {', '.join(BACKENDS)}")
        if backend == "onnx" or (backend == "auto" and device == "cpu" and export.usable(path)):
            cfg = FRRConfig.load(path / CONFIG_NAME)
            return cls(None, variant, task_index, device, export.OnnxBackend.load(path, threads), cfg)
        return cls(FRRModel.from_pretrained(path, device), variant, task_index, device)

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.history.clear()
        self.last = None

    def context(self, joints: np.ndarray, nominal_chunk: np.ndarray, plan_age: int,
                perception: np.ndarray | None) -> Context:
        cfg = self.cfg
        if cfg.visual_dim and perception is None:
            raise ValueError(f"this FRR reads the visual context {cfg.visual_column!r} ({cfg.visual_dim} values): "
                             "pass perception=...")
        s = self.arm.state(joints, cfg.state).astype(np.float32)
        while len(self.history) < cfg.history - 1:  # episode start: repeat the first frame
            self.history.append(s)
        self.history.append(s)
        chunk = np.asarray(nominal_chunk, dtype=np.float32).reshape(cfg.chunk_len, cfg.action_dim)
        visual = perception if cfg.visual_dim else np.zeros(0)
        # numpy first, then zero-copy into torch: a tick's context is a handful of small arrays
        to = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(self.device)[None]  # noqa: E731
        return Context(
            history=to(np.stack(self.history)),
            joints=to(joints),
            plan=to(shifted_plan(chunk, plan_age)),
            valid=torch.from_numpy(np.arange(cfg.chunk_len) < cfg.chunk_len - plan_age).to(self.device)[None],
            task=self.task,
            age=torch.tensor([plan_age / max(cfg.replan_every - 1, 1)], dtype=torch.float32, device=self.device),
            visual=to(visual),
        )

    def step(self, joints: np.ndarray, nominal_chunk: np.ndarray, plan_age: int,
             perception: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(delta, alpha) for this tick: joints (6,) in follower units, the whole cached nominal
        chunk (shifted here by `plan_age`), and the perception vector (9,) if the model reads it."""
        ctx = self.context(joints, nominal_chunk, plan_age, perception)
        self.last = self.backend(ctx, draw_noise(self.cfg, 1, self.generator))
        alpha = 1.0 if self.variant == "frr" else float(self.last.alpha[0])
        return self.last.delta[0].double().cpu().numpy(), alpha

    def propose(self, obs: RobotObs, nominal_chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        """The tick step's residual protocol: the robot's joints and its perception features
        (`RobotObs.perception`), never the simulator's state."""
        return self.step(obs.state, nominal_chunk, plan_age, obs.perception)
