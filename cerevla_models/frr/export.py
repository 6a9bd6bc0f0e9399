"""FRR's whole per-tick proposal as one ONNX graph, run by onnxruntime on one CPU thread.

`export(dir)` traces `decision.decide` (encode, heads, generation mode, 4 candidates x 4 Heun
steps, residual scaling, clipping, reference selection, alpha, the non-finite fallback) for batch
1 into `DIR/frr.onnx`, next to the checkpoint. The sampling noise is a graph input, drawn by the
residual's seeded torch generator as on the eager path, so both select the same candidate. The
graph records the SHA-256 of the checkpoint files it was traced from; a graph whose checkpoint
has changed since is not used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cerevla_data.errors import InputError
from cerevla_models.frr.dataset import Context
from cerevla_models.frr.decision import Proposal, decide
from cerevla_models.frr.modeling_frr import FRRModel
from cerevla_models.onnx_runtime import check_source, save_graph, session, source_digest
from cerevla_models.pretrained import CONFIG_NAME, WEIGHTS_NAME

ONNX_NAME = "frr.onnx"
INPUTS = (*Context._fields, "noise")
OUTPUTS = ("delta", "alpha", "choice", "a_ref", "mode")


def _sources(path: Path) -> tuple[Path, Path]:
    return path / WEIGHTS_NAME, path / CONFIG_NAME  # the action bounds come from the config


class _Propose(torch.nn.Module):
    def __init__(self, model: FRRModel):
        super().__init__()
        self.model = model

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return decide(self.model, Context(*tensors[:-1]), tensors[-1])


def example_inputs(model: FRRModel) -> tuple[torch.Tensor, ...]:
    """A batch-1 context of the model's shapes (values do not matter for tracing)."""
    c = model.cfg
    return (torch.zeros(1, c.history, c.state_dim), torch.zeros(1, c.action_dim), torch.zeros(1, c.chunk_len, c.action_dim),
            torch.ones(1, c.chunk_len, dtype=torch.bool), torch.zeros(1, dtype=torch.long), torch.zeros(1),
            torch.zeros(1, c.visual_dim), torch.zeros(1, c.n_candidates, c.chunk_len, c.action_dim))


def export(path: str | Path) -> Path:
    """Trace the checkpoint in `path` into `path/frr.onnx` (atomically); returns the graph's path."""
    path = Path(path)
    model = FRRModel.from_pretrained(path).float().eval()
    return save_graph(_Propose(model), example_inputs(model), INPUTS, OUTPUTS, path / ONNX_NAME,
                      source_digest(_sources(path)))


def usable(path: Path) -> bool:
    """The folder has a graph traced from its current weights."""
    return check_source(path / ONNX_NAME, _sources(path)) is None


class OnnxBackend:
    """`inference.Backend` running `frr.onnx`; returns the same `Proposal` as the eager path."""

    name = "onnx"

    def __init__(self, graph: Path, threads: int = 1):
        self.session = session(graph, threads)
        self.inputs = [i.name for i in self.session.get_inputs()]  # an empty z_vis may be folded away

    @classmethod
    def load(cls, path: Path, threads: int = 1) -> "OnnxBackend":
        problem = check_source(path / ONNX_NAME, _sources(path))
        if problem:
            raise InputError(path / ONNX_NAME, f"{problem}; run `cerevla-models export {path}`")
        return cls(path / ONNX_NAME, threads)

    def __call__(self, ctx: Context, noise: torch.Tensor) -> Proposal:
        arrays = dict(zip(INPUTS, (*ctx, noise)))
        out = self.session.run(None, {k: np.ascontiguousarray(arrays[k].cpu().numpy()) for k in self.inputs})
        return Proposal(*(torch.from_numpy(o) for o in out))
