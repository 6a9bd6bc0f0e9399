"""FRR as the tick step's residual source (`FRRResidual`): the robot's joints, the cached nominal
chunk and the perception vector in, (delta, alpha) out, on the eager checkpoint or its exported
graph. The proposal itself (candidates, selection, modulation) is `decision.decide`.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import torch

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.tick import shifted_plan
from cerevla_models.frr.arm_state import ArmState
from cerevla_models.frr.configuration_frr import FRRConfig
from cerevla_models.frr.dataset import Context, plan_anchor
from cerevla_models.frr.decision import Backend, Proposal, TorchBackend, draw_noise
from cerevla_models.frr.modeling_frr import FRRModel
from cerevla_models.pretrained import CONFIG_NAME

VARIANTS = ("frr", "frr_mod")
BACKENDS = ("auto", "torch", "onnx")


class FRRResidual:
    """The trained FRR as a per-tick residual (a `cerevla_data.runtime.tick.ResidualSource`).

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

    def select_task(self, instruction: str) -> None:
        """Condition on the task with this instruction; a single-task model keeps its one task
        (whatever the instruction is worded as), a multi-task one refuses a task it never saw."""
        if self.cfg.n_tasks == 1:
            return
        if instruction not in self.cfg.tasks:
            raise ValueError(f"this FRR learned the tasks {list(self.cfg.tasks)}, not {instruction!r}")
        self.task = torch.tensor([self.cfg.tasks.index(instruction)], device=self.device)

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
            joints=to(plan_anchor(joints, cfg)),
            plan=to(shifted_plan(chunk, plan_age)),
            valid=torch.from_numpy(np.arange(cfg.chunk_len) < cfg.chunk_len - plan_age).to(self.device)[None],
            task=self.task,
            age=torch.tensor([plan_age / max(cfg.replan_every - 1, 1)], dtype=torch.float32, device=self.device),
            visual=to(visual),
        )

    def step(self, joints: np.ndarray, nominal_chunk: np.ndarray, plan_age: int,
             perception: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(delta, alpha) for this tick: the state reading (the SO-101's 6 joints in follower units;
        LIBERO's 8 values), the whole cached nominal chunk (shifted here by `plan_age`), and the
        visual context if the model reads one."""
        ctx = self.context(joints, nominal_chunk, plan_age, perception)
        self.last = self.backend(ctx, draw_noise(self.cfg, 1, self.generator))
        alpha = 1.0 if self.variant == "frr" else float(self.last.alpha[0])
        return self.last.delta[0].double().cpu().numpy(), alpha

    def propose(self, obs: RobotObs, nominal_chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        """The tick step's residual protocol: the robot's joints and its perception features
        (`VisualContext.visual_reading`), never the simulator's state."""
        return self.step(obs.state, nominal_chunk, plan_age, self.cfg.visual_reading(obs))
