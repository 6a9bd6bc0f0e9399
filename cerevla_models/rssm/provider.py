"""`RSSMH1`: the learned RSSM as an H1 provider (cerevla_data.labels.h1.H1Provider).

Batch (`relation_change`) and per-tick (`reset` / `relation_change_tick` / `record_executed`)
use run the same filter: at tick t, x_t is built with the previous executed action (the
episode's first tick uses the current joint posture), z_t = mu_q(h_t, e_t), both branches are
scored from (h_t, e_t, z_t) with the checkpoint's fixed prior-noise draws, and the belief
advances with the executed action, h_{t+1} = GRU([e_t, z_t, a_t^exec], h_t) (eq:belief).

Neither path reads simulator truth: x_t holds the perception vector (a visual RSSM reads
`row["perception"]`, handed in by the caller) instead of the relation r_t; the caller builds
r_t from its own (perceived) object position for the score (eq:h1_score). Per tick, the
computation runs on the checkpoint or on the exported ONNX graphs (rssm/export.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import polars as pl
import torch

from cerevla_data.errors import InputError
from cerevla_data.tables_io import column_matrix
from cerevla_models.rssm.modeling_rssm import RSSMModel, row_observation
from cerevla_models.rssm.training import build_inputs


class TorchTick:
    """The per-tick computation on the checkpoint (numpy float32 in and out, like `OnnxTick`)."""

    name = "torch"

    def __init__(self, model: RSSMModel):
        self.model = model

    @torch.no_grad()
    def tick(self, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(t.numpy() for t in self.model.tick(*map(torch.from_numpy, arrays)))

    @torch.no_grad()
    def advance(self, *arrays: np.ndarray) -> np.ndarray:
        return self.model.advance(*map(torch.from_numpy, arrays)).numpy()


class RSSMH1:
    name = "rssm"
    BACKENDS = ("auto", "torch", "onnx")

    def __init__(self, model: RSSMModel, path: str | None = None, backend=None):
        self.model = model.eval()
        self.cfg = model.cfg
        self.path = path
        self.backend = backend or TorchTick(self.model)  # the per-tick path; the batch path is torch
        visual = (self.cfg.visual_column,) if self.cfg.visual_dim else ()
        # what the provider reads: no env_state, no stage (the caller's score needs those, not the RSSM)
        self.requires = ("state", "eef_pos", "action", "action_nominal", "action_native", *visual)
        self.reset()

    @classmethod
    def from_dir(cls, path: str | Path, backend: str = "auto", threads: int = 1) -> "RSSMH1":
        """A `train-rssm` folder. Per tick, backend "onnx" runs the exported graphs (`cerevla-models
        export DIR`) on `threads` onnxruntime threads, "torch" the checkpoint, "auto" the graphs when the folder has ones that match
        its checkpoint, else the checkpoint."""
        if not str(path):
            raise InputError(None, "H1 provider 'rssm' needs a checkpoint folder: --governor.h1 rssm:DIR")
        if backend not in cls.BACKENDS:
            raise InputError(None, f"unknown RSSM backend {backend!r}; known: {', '.join(cls.BACKENDS)}")
        path = Path(path)
        if not path.is_dir():
            raise InputError(path, "no such RSSM checkpoint folder")
        model = RSSMModel.from_pretrained(path)
        tick = None
        if backend == "onnx" or backend == "auto":
            from cerevla_models.rssm import export  # onnxruntime: only when a graph may be used

            if backend == "onnx" or export.usable(path):
                tick = export.OnnxTick.load(path, threads)
        return cls(model, str(path), tick)

    # -- batch ----------------------------------------------------------------------------------
    def relation_change(self, frames: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        missing = [c for c in self.requires if c not in frames.columns]
        if missing:
            raise InputError(self.path, f"H1 provider {self.name!r} needs frames columns {', '.join(missing)}")
        n = frames.height
        if n == 0:
            return np.zeros((0, self.cfg.relation_dim)), np.zeros((0, self.cfg.relation_dim))
        ep = frames.get_column("episode_index").to_numpy()
        fi = frames.get_column("frame_index").to_numpy()
        order = np.lexsort((fi, ep))
        if not (order == np.arange(n)).all():
            raise InputError(self.path, "RSSM H1 needs frames sorted by (episode_index, frame_index)")
        x = build_inputs(frames, self.cfg, self.path)
        native = column_matrix(frames, "action_native")
        starts = x["starts"]
        lengths = np.diff(np.r_[starts, n])
        m = self.model
        with torch.no_grad():
            e_all = m.encoder(m.norm_obs(torch.as_tensor(x["obs"], dtype=torch.float32)))
            q = torch.as_tensor(x["state"], dtype=torch.float32)
            act_n = m.action_features(torch.as_tensor(x["action_nominal"], dtype=torch.float32), q)
            act_s = m.action_features(torch.as_tensor(native, dtype=torch.float32), q)
            act_x = m.action_features(torch.as_tensor(x["action"], dtype=torch.float32), q)
            d_n = torch.empty(n, self.cfg.relation_dim)
            d_s = torch.empty(n, self.cfg.relation_dim)
            h = m.initial(len(starts))
            for t in range(int(lengths.max())):
                alive = np.flatnonzero(lengths > t)  # episodes still running at tick t
                rows = torch.as_tensor(starts[alive] + t)
                ha = h[torch.as_tensor(alive)]
                e = e_all[rows]
                z, rn, rs, _, _ = m.filter_and_predict(ha, e, act_n[rows], act_s[rows])
                d_n[rows], d_s[rows] = rn, rs
                h[torch.as_tensor(alive)] = m.step(ha, e, z, act_x[rows])
        return d_n.double().numpy(), d_s.double().numpy()

    # -- per tick -------------------------------------------------------------------------------
    def reset(self) -> None:
        self._h = np.zeros((1, self.cfg.hidden_dim), np.float32)
        self._a_prev: np.ndarray | None = None
        self._pending: tuple[np.ndarray, ...] | None = None  # (e, z, q, a_N, a_S, h'^N, h'^S) of this tick

    def relation_change_tick(self, row: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        if self._pending is not None:  # the caller skipped record_executed: assume the nominal action ran
            self.record_executed(self._pending[3])
        obs = row_observation(self.cfg, row, self._a_prev).astype(np.float32)
        q, a_n, a_s = (np.asarray(row[c], np.float32).reshape(1, -1) for c in ("state", "action_nominal", "action_native"))
        e, z, d_n, d_s, h_n, h_s = self.backend.tick(obs, self._h, q, a_n, a_s)
        self._pending = (e, z, q, a_n, a_s, h_n, h_s)
        return d_n[0].astype(np.float64), d_s[0].astype(np.float64)

    def record_executed(self, action: np.ndarray) -> None:
        if self._pending is None:
            return  # nothing scored this tick: no observation to advance the belief with
        e, z, q, a_n, a_s, h_n, h_s = self._pending
        a = np.asarray(action, np.float32).reshape(1, -1)
        # the branch that ran was already imagined with the same GRU input: its h' is h_{t+1}
        if np.array_equal(a, a_n):
            self._h = h_n
        elif np.array_equal(a, a_s):
            self._h = h_s
        else:
            self._h = self.backend.advance(self._h, e, z, q, a)
        self._a_prev = np.asarray(action, np.float64).reshape(1, -1)
        self._pending = None
