"""`RSSMH1`: the learned RSSM as an H1 provider (cerevla_data.labels.h1.H1Provider).

Batch (`relation_change`) and per-tick (`reset` / `relation_change_tick` / `record_executed`)
use run the same filter: at tick t, x_t is built with the previous executed action (the
episode's first tick uses the current joint posture), z_t = mu_q(h_t, e_t), both branches are
scored from (h_t, e_t, z_t) with the checkpoint's fixed prior-noise draws, and the belief
advances with the executed action, h_{t+1} = GRU([e_t, z_t, a_t^exec], h_t) (eq:belief).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import polars as pl
import torch

from cerevla_data.errors import InputError
from cerevla_data.labels.h1 import column_matrix
from cerevla_models.rssm.modeling_rssm import RSSMModel, row_observation
from cerevla_models.rssm.training import build_inputs


class RSSMH1:
    name = "rssm"
    requires = ("state", "eef_pos", "env_state", "action", "action_nominal", "action_native", "stage")

    def __init__(self, model: RSSMModel, path: str | None = None):
        self.model = model.eval()
        self.cfg = model.cfg
        self.path = path
        self.reset()

    @classmethod
    def from_dir(cls, path: str | Path) -> "RSSMH1":
        if not str(path):
            raise InputError(None, "H1 provider 'rssm' needs a checkpoint folder: --h1 rssm:DIR")
        path = Path(path)
        if not path.is_dir():
            raise InputError(path, "no such RSSM checkpoint folder")
        return cls(RSSMModel.from_pretrained(path), str(path))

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
                z, rn, rs = m.filter_and_predict(ha, e, act_n[rows], act_s[rows])
                d_n[rows], d_s[rows] = rn, rs
                h[torch.as_tensor(alive)] = m.step(ha, e, z, act_x[rows])
        return d_n.double().numpy(), d_s.double().numpy()

    # -- per tick -------------------------------------------------------------------------------
    def reset(self) -> None:
        self._h = self.model.initial(1)
        self._a_prev: np.ndarray | None = None
        self._pending: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # (e, z, q) of this tick

    def relation_change_tick(self, row: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        if self._pending is not None:  # the caller skipped record_executed: assume the nominal action ran
            self.record_executed(self._pending_nominal)
        m = self.model
        obs = row_observation(self.cfg, row, self._a_prev)
        with torch.no_grad():
            e = m.encoder(m.norm_obs(torch.as_tensor(obs, dtype=torch.float32)))
            q = torch.as_tensor(np.asarray(row["state"], np.float64).reshape(1, -1), dtype=torch.float32)
            a_n = torch.as_tensor(np.asarray(row["action_nominal"], np.float64).reshape(1, -1), dtype=torch.float32)
            a_s = torch.as_tensor(np.asarray(row["action_native"], np.float64).reshape(1, -1), dtype=torch.float32)
            z, rn, rs = m.filter_and_predict(self._h, e, m.action_features(a_n, q), m.action_features(a_s, q))
        self._pending = (e, z, q)
        self._pending_nominal = np.asarray(row["action_nominal"], np.float64)
        return rn[0].double().numpy(), rs[0].double().numpy()

    def record_executed(self, action: np.ndarray) -> None:
        if self._pending is None:
            return  # nothing scored this tick: no observation to advance the belief with
        e, z, q = self._pending
        a = np.asarray(action, np.float64).reshape(1, -1)
        with torch.no_grad():
            self._h = self.model.step(self._h, e, z, self.model.action_features(torch.as_tensor(a, dtype=torch.float32), q))
        self._a_prev = a
        self._pending = None
