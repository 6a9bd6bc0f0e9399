"""The RSSM H1 provider's per-tick computation as two ONNX graphs, run by onnxruntime.

`rssm_tick.onnx` is `RSSMModel.tick` (normalize x_t, encode, posterior mean, both branches'
GRU step, prior, the 4 shared noise draws, relation-change head, mean), `rssm_advance.onnx` is
`RSSMModel.advance` (the GRU step for an executed action that was neither branch; a tick that
executed a_N or a_S needs no second call). Both record the SHA-256 of the checkpoint files they
were traced from (weights, config, normalization statistics), so a retrained folder's stale
graphs are not used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cerevla_data.errors import InputError
from cerevla_models.onnx_runtime import check_source, save_graph, session, source_digest
from cerevla_models.pretrained import CONFIG_NAME, STATS_NAME, WEIGHTS_NAME
from cerevla_models.rssm.modeling_rssm import RSSMModel

TICK_NAME, ADVANCE_NAME = "rssm_tick.onnx", "rssm_advance.onnx"
TICK_IO = (("obs", "h", "q", "a_n", "a_s"), ("e", "z", "d_n", "d_s", "h_n", "h_s"))
ADVANCE_IO = (("h", "e", "z", "q", "a"), ("h_next",))


class _Method(torch.nn.Module):
    def __init__(self, model: RSSMModel, method: str):
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *tensors: torch.Tensor):
        return getattr(self.model, self.method)(*tensors)


def _sources(path: Path) -> tuple[Path, ...]:
    return path / WEIGHTS_NAME, path / CONFIG_NAME, path / STATS_NAME


def export(path: str | Path) -> list[Path]:
    """Trace the checkpoint in `path` into `path/rssm_tick.onnx` and `path/rssm_advance.onnx`."""
    path = Path(path)
    model = RSSMModel.from_pretrained(path)
    c = model.cfg
    row = lambda d: torch.zeros(1, d)  # noqa: E731
    tick_in = (row(c.raw_obs_dim), row(c.hidden_dim), row(c.action_dim), row(c.action_dim), row(c.action_dim))
    advance_in = (row(c.hidden_dim), row(c.embed_dim), row(c.latent_dim), row(c.action_dim), row(c.action_dim))
    digest = source_digest(_sources(path))
    return [save_graph(_Method(model, "tick"), tick_in, *TICK_IO, path / TICK_NAME, digest),
            save_graph(_Method(model, "advance"), advance_in, *ADVANCE_IO, path / ADVANCE_NAME, digest)]


def usable(path: Path) -> bool:
    """The folder has both graphs, traced from its current checkpoint."""
    return all(check_source(path / name, _sources(path)) is None for name in (TICK_NAME, ADVANCE_NAME))


class OnnxTick:
    """`provider.TorchTick`'s interface on the exported graphs (numpy float32 in and out)."""

    name = "onnx"

    def __init__(self, path: Path, threads: int = 1):
        self.tick_session = session(path / TICK_NAME, threads)
        self.advance_session = session(path / ADVANCE_NAME, threads)

    @classmethod
    def load(cls, path: Path, threads: int = 1) -> "OnnxTick":
        for name in (TICK_NAME, ADVANCE_NAME):
            problem = check_source(path / name, _sources(path))
            if problem:
                raise InputError(path / name, f"{problem}; run `cerevla-models export {path}`")
        return cls(path, threads)

    def tick(self, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(self.tick_session.run(None, dict(zip(TICK_IO[0], arrays))))

    def advance(self, *arrays: np.ndarray) -> np.ndarray:
        return self.advance_session.run(None, dict(zip(ADVANCE_IO[0], arrays)))[0]
