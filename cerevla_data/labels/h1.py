"""H1 (eq:h1_score): providers of one-step relation changes, and the score built from them.

A provider predicts, per tick, the relation change d_r^N of the nominal action and d_r^S of the
native one. `score_h1` turns the pair into q_H1 = U_t(r_t + d_r^S) - U_t(r_t + d_r^N) and the
counterfactual change d_r^CF = d_r^S - d_r^N (eq:cf_relation), identically for every provider,
so the geometric predictor here and the learned RSSM (cerevla_models) are interchangeable.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import mujoco
import numpy as np
import polars as pl

from cerevla_data.errors import InputError
from cerevla_data.sim.scene import ARM_JOINTS, build_model
from cerevla_data.sim.tasks.base import PLACE, REL_OBJ_EEF, REL_OBJ_GOAL, RELATION_DIM, utility
from cerevla_data.sim.units import JointUnits, clip_units
from cerevla_data.tables import STAGES

# Columns r_t is built from (`relations`): grasp point, and orange xyz + goal xyz.
RELATION_COLUMNS = ("eef_pos", "env_state")
FK_CHUNK = 32_768


@runtime_checkable
class H1Provider(Protocol):
    """Predicts one-step relation changes for the nominal and the native action of each tick.

    Batch use (labelling, features): `relation_change(frames)`. Per-tick use (deploy loop):
    `reset()` at episode start, then each tick `relation_change_tick(row)` before the governor
    decides and `record_executed(action)` after, so a recurrent belief advances on the actions
    actually executed (paper, "Interval-Level Counterfactual Supervision").
    """

    name: str
    requires: tuple[str, ...]  # frames columns the provider reads

    def relation_change(self, frames: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        """(d_r^N, d_r^S), each (len(frames), RELATION_DIM) float64, aligned with the rows.

        `frames` holds whole episodes sorted by (episode_index, frame_index), so a recurrent
        provider can filter each episode from its first tick using the executed `action`s.
        """
        ...

    def reset(self) -> None:
        """Start a new episode in per-tick use (drop any belief)."""
        ...

    def relation_change_tick(self, row: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(d_r^N, d_r^S), each (RELATION_DIM,), for the current tick.

        `row` maps frames column names to this tick's values; `action` (the executed one) is not
        known yet and is not read.
        """
        ...

    def record_executed(self, action: np.ndarray) -> None:
        """The action executed this tick (after the governor's choice)."""
        ...


def relations(eef_pos: np.ndarray, env_state: np.ndarray) -> np.ndarray:
    """r_t (..., RELATION_DIM) from the grasp point (..., 3) and orange+goal positions (..., 6).

    The closure error stays 0: the twin's task has no articulated object and no frames column
    carries one yet.
    """
    eef, env = np.asarray(eef_pos, np.float64), np.asarray(env_state, np.float64)
    r = np.zeros((*eef.shape[:-1], RELATION_DIM))
    r[..., REL_OBJ_EEF] = env[..., 0:3] - eef
    r[..., REL_OBJ_GOAL] = env[..., 0:3] - env[..., 3:6]
    return r


def _stage_utility(relation: np.ndarray, stage: np.ndarray) -> np.ndarray:
    u = np.stack([utility(relation, s) for s in range(len(STAGES))], axis=-1)
    return np.take_along_axis(u, stage[..., None], axis=-1)[..., 0]


def score_h1(
    relation: np.ndarray, stage: np.ndarray | int, d_nominal: np.ndarray, d_native: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(q_H1, d_r^CF) of eq:h1_score / eq:cf_relation, the stage frozen at t.

    Batches ((n, 7), (n,), (n, 7), (n, 7)) -> ((n,), (n, 7)); one tick ((7,), int, ...) -> ((), (7,)).
    Identical predictions give exactly 0 and a zero d_r^CF.
    """
    stage = np.asarray(stage, dtype=np.intp)
    u_native = _stage_utility(relation + d_native, stage)
    u_nominal = _stage_utility(relation + d_nominal, stage)
    return u_native - u_nominal, d_native - d_nominal


def column_matrix(frames: pl.DataFrame, name: str) -> np.ndarray:
    """A fixed-size vector column as an (n, d) float64 array (Array or equal-length List dtype)."""
    col = frames.get_column(name)
    if isinstance(col.dtype, pl.List):
        lengths = col.list.len()
        if lengths.n_unique() > 1:
            raise InputError(None, f"column {name!r} holds vectors of different lengths")
        col = col.list.to_array(int(lengths[0]) if len(col) else 0)
    return col.to_numpy().astype(np.float64, copy=False).reshape(len(frames), -1)


class GraspPointFK:
    """Vectorized forward kinematics of the `grasp` site over the arm's hinge chain.

    Equivalent to `Kinematics.grasp_point` (MuJoCo's mj_kinematics), but over a whole batch of
    postures in numpy: about two orders of magnitude faster than one MuJoCo call per row.
    """

    def __init__(self, model: mujoco.MjModel, site: str = "grasp"):
        site_id = model.site(site).id
        self.site_pos = model.site_pos[site_id].copy()
        links = []
        body = int(model.site_bodyid[site_id])
        while body != 0:  # walk up to the world, then reverse to go root -> tip
            if model.body_jntnum[body] > 1:
                raise ValueError(f"body {model.body(body).name!r} has several joints; chain FK needs one hinge")
            joint = int(model.body_jntadr[body]) if model.body_jntnum[body] else -1
            if joint >= 0 and model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"joint {model.joint(joint).name!r} is not a hinge")
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.body_quat[body])
            links.append((model.body_pos[body].copy(), rot.reshape(3, 3), joint))
            body = int(model.body_parentid[body])
        self.links = []
        for pos, rot, joint in reversed(links):
            if joint < 0:
                self.links.append((pos, rot, -1, None, None, 0.0))
                continue
            index = ARM_JOINTS.index(model.joint(joint).name)  # position in the 6-d posture vector
            qpos0 = float(model.qpos0[model.jnt_qposadr[joint]])  # MuJoCo rotates hinges by q - qpos0
            self.links.append((pos, rot, index, model.jnt_axis[joint].copy(), model.jnt_pos[joint].copy(), qpos0))

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Grasp points (n, 3) in metres for postures `q` (n, 6) in radians."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, len(ARM_JOINTS))
        # Chunks keep the temporaries in cache (about 2x faster than one pass at 1M rows).
        return np.concatenate([self._chain(q[i : i + FK_CHUNK]) for i in range(0, len(q), FK_CHUNK)] or [np.zeros((0, 3))])

    def _chain(self, q: np.ndarray) -> np.ndarray:
        n = len(q)
        p = np.zeros((n, 3))
        r = np.tile(np.eye(3), (n, 1, 1))
        for pos, rot, index, axis, anchor, qpos0 in self.links:
            p = p + _times(r, pos)
            r = _times(r, rot)
            if index < 0:
                continue
            p_anchor = p + _times(r, anchor)
            # Rodrigues, R(theta) = I + sin K + (1 - cos) K^2, applied as products with the fixed
            # K and K^2: one large matrix product each instead of n tiny ones.
            k = _skew(axis / np.linalg.norm(axis))
            angle = q[:, index] - qpos0
            s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
            r = r + s * _times(r, k) + (1.0 - c) * _times(r, k @ k)
            p = p_anchor - _times(r, anchor)
        return p + _times(r, self.site_pos)


def _times(r: np.ndarray, m: np.ndarray) -> np.ndarray:
    """r @ m for a stack of rotations r (n, 3, 3) and one fixed matrix (3, 3) or vector (3,)."""
    # einsum, not (3n, 3) @ (3, 3): BLAS is very slow on such tall, thin products.
    return np.einsum("nij,jk->nik", r, m) if m.ndim == 2 else np.einsum("nij,j->ni", r, m)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class GeometricH1:
    """Kinematics only, no learning: the relation change the commanded joint targets imply.

    For branch B the grasp point moves to FK(a_B) (the commanded posture, clipped to range as
    the arm clips it) from FK(state). In the place stage the orange is taken as held and moves
    with the grasp point; otherwise it stays put. The goal is fixed and the closure error does
    not change. Servo lag, gravity sag and contact are ignored; they are largely common to both
    branches, which is what the paired score compares (eq:paired_error). After a release in the
    basket (stage still place) the "held" assumption overstates the orange's motion.
    """

    name = "geometric"
    requires = ("state", "action_nominal", "action_native", "stage")

    def __init__(self, model: mujoco.MjModel | None = None):
        self._model = model

    @cached_property
    def _kin(self) -> tuple[GraspPointFK, JointUnits]:
        # Built on first use so a table without the needed columns never pays for the model.
        model = self._model if self._model is not None else build_model()
        return GraspPointFK(model), JointUnits.from_model(model)

    def changes(
        self, state: np.ndarray, action_nominal: np.ndarray, action_native: np.ndarray, stage: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(d_r^N, d_r^S), each (n, 7), from follower-unit postures (n, 6) and stage codes (n,)."""
        fk, units = self._kin
        n = len(state)
        q = units.to_radians(np.concatenate([state, clip_units(action_nominal), clip_units(action_native)]))
        eef = fk(q)
        held = (np.asarray(stage) == PLACE)[:, None]
        return self._change(eef[n : 2 * n] - eef[:n], held), self._change(eef[2 * n :] - eef[:n], held)

    @staticmethod
    def _change(d_eef: np.ndarray, held: np.ndarray) -> np.ndarray:
        d_obj = np.where(held, d_eef, 0.0)
        d = np.zeros((len(d_eef), RELATION_DIM))
        d[:, REL_OBJ_EEF] = d_obj - d_eef
        d[:, REL_OBJ_GOAL] = d_obj  # the goal is fixed; the closure error (REL_CLOSURE) stays 0
        return d

    def relation_change(self, frames: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        missing = [c for c in self.requires if c not in frames.columns]
        if missing:
            raise InputError(None, f"H1 provider {self.name!r} needs frames columns {', '.join(missing)}")
        cols = [column_matrix(frames, c) for c in self.requires[:3]]
        return self.changes(*cols, frames.get_column("stage").to_numpy())

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    def relation_change_tick(self, row: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        cols = [np.asarray(row[c], dtype=np.float64)[None] for c in self.requires[:3]]
        d_nominal, d_native = self.changes(*cols, np.array([row["stage"]]))
        return d_nominal[0], d_native[0]

    def record_executed(self, action: np.ndarray) -> None:
        """Stateless: the executed action does not matter to kinematics."""


# Spec kind -> factory(argument after the colon). cerevla_models registers "rssm" on import
# (cerevla_data must not import it: dependencies point deploy -> models -> data).
_FACTORIES: dict[str, Callable[[str], H1Provider]] = {}


def register_h1(kind: str, factory: Callable[[str], H1Provider]) -> None:
    _FACTORIES[kind] = factory


def _geometric(arg: str) -> H1Provider:
    if arg:
        raise InputError(None, f"H1 provider 'geometric' takes no argument, got 'geometric:{arg}'")
    return GeometricH1()


register_h1("geometric", _geometric)


def make_h1(spec: str) -> H1Provider:
    """A provider from a spec: "geometric", or "rssm:DIR" once cerevla_models has registered it."""
    kind, _, arg = spec.partition(":")
    factory = _FACTORIES.get(kind)
    if factory is None:
        hint = " (rssm:DIR needs cerevla_models: import cerevla_models to register it)" if kind == "rssm" else ""
        raise InputError(None, f"unknown H1 provider {spec!r}; known: {', '.join(sorted(_FACTORIES))}{hint}")
    return factory(arg)
