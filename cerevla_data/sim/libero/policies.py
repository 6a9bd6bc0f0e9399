"""Chunked policies for LIBERO: the privileged expert and the nominal "VLA" stand-in.

Both turn the skills' poses (`skills.plan`) into a chunk of CHUNK OSC actions by rolling a
simple model of the OSC response forward: in steady state robosuite's OSC (kp 150, critically
damped, output scale 0.05 m / 0.5 rad) moves the EEF about `POS_RATE` m and turns it about
`ROT_RATE` rad per 20 Hz tick per unit action; the gripper ramps 0.25 of its range per tick.
The expert reads the true state and replans every tick. The nominal is built like the twin's
(`cerevla_data.sim.policies.nominal`): it sees the object through a stale (lag ticks), biased
(per episode) and noisy (per replan) estimate, runs its chunks open loop and replans every R = 5.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.sim.libero.env import LiberoEnv, quat_to_axisangle
from cerevla_data.sim.libero.geometry import collision_geoms, own_surface
from cerevla_data.sim.libero.goals import PLACE_KINDS
from cerevla_data.sim.libero.physics import POS_RATE, ROT_RATE
from cerevla_data.sim.libero.skills import Pose, View, plan, rotvec
from cerevla_data.sim.policies.base import CHUNK, ChunkPolicy
from cerevla_data.sim.policies.noisy_expert import NoisyExpertConfig
from cerevla_data.sim.policies.nominal import NominalConfig, StaleEstimate

GRIP_RATE = 0.25  # gripper command per tick (robosuite: 0.01 per 2 ms substep)
K_POS = 12.0  # 1/m: action per metre of position error
K_ROT = 2.0  # 1/rad
ROT_TOL = 0.08  # rad: orientation close enough for a pose to count as reached


def exp_rot(v: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def actions_for(poses: list[Pose], eef: np.ndarray, rot: np.ndarray, grip: float, n: int = CHUNK) -> np.ndarray:
    """(n, 7) actions that follow `poses` under the OSC response model, holding the last pose."""
    p, r, g, i = eef.copy(), rot.copy(), grip, 0
    out = np.empty((n, 7))
    for k in range(n):
        while i < len(poses) - 1 and _reached(poses[i], p, r, g):
            i += 1
        pose = poses[i]
        d = K_POS * (pose.pos - p)
        d /= max(1.0, np.abs(d).max())
        rv = rotvec(pose.rot @ r.T)
        dr = np.clip(K_ROT * rv, -1.0, 1.0)
        out[k, :3], out[k, 3:6], out[k, 6] = d, dr, pose.grip
        p = p + POS_RATE * d
        r = exp_rot(ROT_RATE * dr) @ r
        g = float(np.clip(g + GRIP_RATE * np.sign(pose.grip), -1.0, 1.0))
    return out


def _reached(pose: Pose, p: np.ndarray, r: np.ndarray, g: float) -> bool:
    return (np.linalg.norm(pose.pos - p) < pose.tol and np.linalg.norm(rotvec(pose.rot @ r.T)) < ROT_TOL
            and abs(g - pose.grip) < 1e-6)


def view(env: LiberoEnv) -> View:
    """The active subgoal as the skills read it, from the simulator's present state."""
    p, task = env.physics, env.task
    gm, sg = task.active(p)
    m, d = p.model, p.data
    if sg.kind in PLACE_KINDS:
        body = p.env.obj_body_id[sg.obj]
        corners = _corners(m, d, collision_geoms(m, body))
        floor = own_surface(m, d, np.array([*d.xpos[body][:2], corners[:, 2].max()]), body)
        axis = anchor = None
        slide = True
    else:  # the moving part's collision geom centres (a knob's tabs)
        corners = d.geom_xpos[collision_geoms(m, int(m.jnt_bodyid[sg.joint]))].copy()
        slide = m.jnt_type[sg.joint] == 2  # mjJNT_SLIDE
        axis = gm.opening(sg) if slide else d.xaxis[sg.joint].copy()  # a slide's axis points the opening way
        anchor = d.xanchor[sg.joint].copy()
        floor = float(corners[:, 2].max())
    eef = task.eef_position(p)
    goal, entry = gm.place_targets(sg) if sg.kind == "pick" else (gm.goal_point(sg), None)
    return View(
        kind=sg.kind, eef=eef, rot=d.site_xmat[p.robot.eef_site_id].reshape(3, 3).copy(),
        grip=float(np.broadcast_to(p.robot.gripper.current_action, 2)[1]), grasped=gm.held(sg),
        touching=gm.touching(sg), obj=gm.object_point(sg), goal=goal,
        corners=corners, floor=floor, axis=axis, anchor=anchor, slide=slide, closure=gm.closure_error(sg),
        satisfied=gm.satisfied(sg), headroom=gm.headroom(sg) if sg.kind == "pick" else 1.0,
        place_tol=gm.place_tolerance(sg) if sg.kind == "pick" else 0.012,
        region=gm.region_half_size(sg) if sg.kind == "push" else None,
        neighbours=gm.neighbours(sg) if sg.kind in PLACE_KINDS else None,
        hand_on_target=gm.hand_on_target(sg) if sg.kind == "pick" else False,
        entry=entry,
    )


def object_at(v: View, point: np.ndarray) -> View:
    """`v` with the object (its point and its collision boxes) moved to `point`: an estimate."""
    shift = np.asarray(point, dtype=np.float64) - v.obj
    return replace(v, obj=v.obj + shift, corners=v.corners + shift, floor=v.floor + shift[2])


def posed(v: View, obs: RobotObs) -> View:
    """`v` with the EEF pose `obs` reports. It is the pose of `v`'s own tick unless `obs` carries a
    prediction (FutureRTC's handoff): then the EEF sits at the predicted point, turned by the
    predicted change of the state's axis-angle (the site keeps its fixed offset to the hand)."""
    frame = quat_to_axisangle(obs.raw["robot_state"]["eef"]["quat"])
    if np.array_equal(obs.state[3:6], frame) and np.array_equal(obs.eef_pos, v.eef):
        return v
    turn = exp_rot(np.asarray(obs.state[3:6], dtype=np.float64)) @ exp_rot(frame).T
    return replace(v, eef=np.asarray(obs.eef_pos, dtype=np.float64).copy(), rot=turn @ v.rot)


def _corners(m, d, geoms: np.ndarray) -> np.ndarray:
    """World corners (8 per geom) of the geoms' bounding boxes."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    mat = d.geom_xmat[geoms].reshape(-1, 3, 3)
    local = m.geom_aabb[geoms, None, :3] + signs[None] * m.geom_aabb[geoms, None, 3:]  # (g, 8, 3)
    return (d.geom_xpos[geoms, None, :] + np.einsum("gij,gcj->gci", mat, local)).reshape(-1, 3)


class LiberoExpert(ChunkPolicy):
    """Privileged: the true state, closed loop (replans every tick)."""

    name = "expert"
    replan_every = 1
    # The stand-in residual's noise in this action space (OSC deltas in [-1, 1], not follower units).
    stand_in = NoisyExpertConfig(bias_std=0.05, noise_std=0.05, max_delta=1.0, alpha=0.7)

    def __init__(self, env: LiberoEnv):
        self.env = env
        self._last: tuple[object, np.ndarray] | None = None

    def reset(self, seed: int) -> None:
        self._last = None

    def chunk(self, obs: RobotObs) -> np.ndarray:
        """Planned once per true observation: the recorder and the stand-in residual ask for the same tick."""
        if obs.sim is None:
            raise RuntimeError("the expert reads the simulator's true state; this observation has none")
        if self._last is None or self._last[0] is not obs.sim:
            v = obs.raw["scene"]  # the view read it from the simulator this tick (`LiberoView.raw`)
            self._last = (obs.sim, actions_for(plan(v), v.eef, v.rot, v.grip))
        return self._last[1]


class LiberoNominal(ChunkPolicy):
    """The scripted nominal "VLA" stand-in: stale, biased, noisy object estimate; chunks of 50; R = 5.

    Its object position comes from what the robot perceives (`RobotObs.env_state`, truth as a named
    perception stand-in), degraded as the twin's nominal degrades it; the rest of the scene it reads
    as a policy that learned the scene would know it (shapes, the joint's axis), from the simulator
    as of the observation's tick (`raw["scene"]`), and the EEF pose from the observation.
    """

    name = "scripted"

    def __init__(self, env: LiberoEnv, cfg: NominalConfig = NominalConfig()):
        self.env, self.cfg = env, cfg
        self.replan_every = cfg.replan_every
        self.reset(0)

    def reset(self, seed: int) -> None:
        # A stream of its own, as the twin's nominal: its noise never depends on the env's seeding.
        self.rng = np.random.default_rng([seed, 0x4E4F4D])
        self.bias = np.zeros(3)
        self.bias[:2] = self.rng.normal(0.0, self.cfg.bias_std * self.cfg.imperfection, 2)
        self.stale = StaleEstimate(self.cfg.lag)

    def observe(self, obs: RobotObs) -> None:
        self.stale.observe(obs)

    def chunk(self, obs: RobotObs) -> np.ndarray:
        noise = np.zeros(3)
        noise[:2] = self.rng.normal(0.0, self.cfg.noise_std * self.cfg.imperfection, 2)
        # The scene as of the observation's own tick (stale under a simulated delay), the EEF
        # where the observation puts it, the object at the degraded estimate.
        v = object_at(posed(obs.raw["scene"], obs), self.stale.at(obs) + self.bias + noise)
        return actions_for(plan(v), v.eef, v.rot, v.grip)
