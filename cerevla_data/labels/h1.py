"""H1 (eq:h1_score): providers of one-step relation changes, and the score built from them.

A provider predicts, per tick, the relation change d_r^N of the nominal action and d_r^S of the
native one. `score_h1` turns the pair into q_H1 = U_t(r_t + d_r^S) - U_t(r_t + d_r^N) and the
counterfactual change d_r^CF = d_r^S - d_r^N (eq:cf_relation), identically for every provider,
so the geometric predictor here and the learned RSSM (cerevla_models) are interchangeable.
"""

from __future__ import annotations

from functools import cached_property
from importlib.metadata import entry_points
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import mujoco
import numpy as np
import polars as pl

from cerevla_data.errors import InputError
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.scene import ARM_JOINTS, build_model
from cerevla_data.sim.tasks.base import PLACE, RELATION_DIM, REL_CLOSURE, REL_OBJ_EEF, REL_OBJ_GOAL, utility
from cerevla_data.sim.units import JointUnits, clip_units
from cerevla_data.tables import STAGES
from cerevla_data.tables_io import column_matrix

# Columns r_t is built from (`relations`): grasp point, and orange xyz + goal xyz.
RELATION_COLUMNS = ("eef_pos", "env_state")
FK_CHUNK = 8_192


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


def relations(eef_pos: np.ndarray, env_state: np.ndarray, closure_error: np.ndarray | None = None) -> np.ndarray:
    """r_t (..., RELATION_DIM) from the grasp point (..., 3), object+goal positions (..., 6) and
    the articulated-joint error (...,) where a frames table carries one (0 otherwise: the twin's
    task has no articulated object)."""
    eef, env = np.asarray(eef_pos, np.float64), np.asarray(env_state, np.float64)
    r = np.zeros((*eef.shape[:-1], RELATION_DIM))
    r[..., REL_OBJ_EEF] = env[..., 0:3] - eef
    r[..., REL_OBJ_GOAL] = env[..., 0:3] - env[..., 3:6]
    if closure_error is not None:
        r[..., REL_CLOSURE] = closure_error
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


class GraspPointFK:
    """Vectorized forward kinematics of the `grasp` site over the arm's hinge chain.

    Equivalent to `Kinematics.grasp_point` (MuJoCo's mj_kinematics) to ~1e-16, but over a whole
    batch of postures in numpy. Each hinge link is one product of the stacked world rotations
    with a fixed (3, 10) matrix [rot | rot K | rot K^2 | offset] (Rodrigues with the axis' cross
    matrix K), so the per-row cost is a few dozen flops and numpy's per-call overhead is paid per
    link, not per row.
    """

    def __init__(self, model: mujoco.MjModel, site: str = "grasp"):
        site_id = model.site(site).id
        chain = []
        body = int(model.site_bodyid[site_id])
        while body != 0:  # walk up to the world, then go root -> tip
            chain.append(body)
            body = int(model.body_parentid[body])
        self.links: list[tuple[np.ndarray, int, float, np.ndarray | None]] = []
        pos, rot = np.zeros(3), np.eye(3)  # fixed transform not yet folded into a hinge link
        for body in reversed(chain):
            body_rot = np.zeros(9)
            mujoco.mju_quat2Mat(body_rot, model.body_quat[body])
            pos, rot = pos + rot @ model.body_pos[body], rot @ body_rot.reshape(3, 3)
            if model.body_jntnum[body] == 0:
                continue
            joint = int(model.body_jntadr[body])
            if model.body_jntnum[body] > 1 or model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"body {model.body(body).name!r}: chain FK needs exactly one hinge per moving body")
            k = _skew(model.jnt_axis[joint] / np.linalg.norm(model.jnt_axis[joint]))
            anchor = model.jnt_pos[joint].copy()
            m = np.concatenate([rot, rot @ k, rot @ k @ k, (pos + rot @ anchor)[:, None]], axis=1)
            index = ARM_JOINTS.index(model.joint(joint).name)  # position in the 6-d posture vector
            qpos0 = float(model.qpos0[model.jnt_qposadr[joint]])  # MuJoCo rotates hinges by q - qpos0
            self.links.append((m, index, qpos0, anchor if anchor.any() else None))
            pos, rot = np.zeros(3), np.eye(3)
        self.site_offset = pos + rot @ model.site_pos[site_id]

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Grasp points (n, 3) in metres for postures `q` (n, 6) in radians."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, len(ARM_JOINTS))
        # Chunks keep the temporaries in cache (about 1.6x faster than one pass at 1M rows).
        return np.concatenate([self._chain(q[i : i + FK_CHUNK]) for i in range(0, len(q), FK_CHUNK)] or [np.zeros((0, 3))])

    def _chain(self, q: np.ndarray) -> np.ndarray:
        n = len(q)
        p = np.zeros((n, 3))
        r = np.broadcast_to(np.eye(3), (n, 3, 3))
        for m, index, qpos0, anchor in self.links:
            # Stacked (n, 3, 3) @ (3, 10); reshaping to one (3n, 3) BLAS product is ~15x slower here.
            rm = r @ m
            angle = q[:, index] - qpos0
            s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
            r = rm[:, :, 0:3] + s * rm[:, :, 3:6] + (1.0 - c) * rm[:, :, 6:9]
            p = p + rm[:, :, 9]
            if anchor is not None:  # rotation about an axis off the body origin
                p = p - r @ anchor
        return p + r @ self.site_offset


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
    postures = ("state", "action_nominal", "action_native")  # follower units
    requires = (*postures, "stage")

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
        cols = [column_matrix(frames, c) for c in self.postures]
        return self.changes(*cols, frames.get_column("stage").to_numpy())

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    def relation_change_tick(self, row: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        cols = [np.asarray(row[c], dtype=np.float64)[None] for c in self.postures]
        d_nominal, d_native = self.changes(*cols, np.array([row["stage"]]))
        return d_nominal[0], d_native[0]

    def record_executed(self, action: np.ndarray) -> None:
        """Stateless: the executed action does not matter to kinematics."""


# Spec kind -> factory(argument after the colon). cerevla_models registers "rssm" on import
# (cerevla_data must not import it: dependencies point deploy -> models -> data).
_FACTORIES: dict[str, Callable[[str], H1Provider]] = {}


def register_h1(kind: str, factory: Callable[[str], H1Provider]) -> None:
    _FACTORIES[kind] = factory


def _geometric(arg: str, task: str | None = None) -> H1Provider:
    if arg:
        raise InputError(None, f"H1 provider 'geometric' takes no argument, got 'geometric:{arg}'")

    if task is not None and is_libero_name(task):  # OSC deltas: the kinematics of that action space
        from cerevla_data.labels.libero_h1 import LiberoGeometricH1  # the LIBERO backend's modules: only here

        return LiberoGeometricH1()
    return GeometricH1()


register_h1("geometric", _geometric)


def _plugin(kind: str) -> Callable[[str], H1Provider] | None:
    """Providers of other packages, declared as entry points (group `cerevla.h1_providers`):
    cerevla_models declares "rssm" there, so this package never imports it by name."""
    for ep in entry_points(group="cerevla.h1_providers", name=kind):
        return ep.load()
    return None


def make_h1(spec: str, task: str | None = None) -> H1Provider:
    """A provider from a spec: "geometric", or "rssm:DIR" (a checkpoint of `cerevla-models train-rssm`).
    `task` picks the geometric provider of its backend (the twin's by default)."""
    kind, _, arg = spec.partition(":")
    try:
        factory = _FACTORIES.get(kind) or _plugin(kind)
    except ImportError as err:  # e.g. "rssm" on a core install without torch
        raise InputError(None, f"H1 provider {spec!r} needs the models extra (pip install -e .[models]): {err}") from None
    if factory is None:
        raise InputError(None, f"unknown H1 provider {spec!r}; known: {', '.join(sorted(_FACTORIES))}, rssm:DIR")
    return factory(arg, task) if factory is _geometric else factory(arg)
