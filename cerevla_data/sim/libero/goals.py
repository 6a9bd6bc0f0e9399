"""The BDDL goal of a LIBERO task as an ordered list of subgoals, each with its relation map.

LIBERO's goal is a conjunction of predicates (`env.parsed_problem["goal_state"]`):
`On/In(object, target)` -> a *place* subgoal (pick and place, or a push for objects too wide to
grasp); `Open/Close(region or fixture)`, `Turnon/Turnoff(fixture)` -> an *articulate* subgoal on
that fixture's joint. `In(object, drawer region)` implies opening that drawer first. Order:
opening first, then the goal's own order, closing last ("put the bowl in the drawer and close it").
The active subgoal is the first one LIBERO's own predicate says is not yet satisfied, or that the
hand is still on (so a drawer just opened is let go and backed off before the next subgoal starts);
an implied subgoal no longer counts once what it was for holds.

Per subgoal (paper's Phi_k, metres and radians):
- object point: the object's body origin (place) or the handle of the joint's moving part;
- goal point: where that point should end: on/in the target's surface, found by a ray cast, under
  the target's centre, a slot of a region several objects are placed on, or the region's point the
  object can slide to under an overhang (place, `place_points`), or the handle moved to the joint's
  goal value (articulate);
- closure error: joint value minus the nearest value inside the goal range, shrunk by a margin
  (0 for place subgoals).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cerevla_data.sim.libero.geometry import (RAY_CLEARANCE, clearance_above, collision_geoms, geom_boxes, handle_geom,
                                              rotate_about, surface_below, world_box)

PLACE_KINDS = ("pick", "push")
ARTICULATE = {"open": "default_open_ranges", "close": "default_close_ranges",
              "turnon": "default_turnon_ranges", "turnoff": "default_turnoff_ranges"}
MAX_GRASP_WIDTH = 0.075  # m: the Panda opens to 0.08; wider objects are taken by the rim or pushed
FLAT = 0.03  # m: objects too wide to grasp and lower than this (plates) are pushed
RANGE_MARGIN = 0.2  # fraction of a goal range kept clear at each end
RELEASE_CLEARANCE = 0.05  # m: a handle let go counts as left once the EEF is this far from it
PLACE_COLUMN = 0.2  # m of free height over a placed object's footprint: it comes down from its carrying height
SLOT_SPREAD = 0.6  # objects sharing a region are placed evenly along its longer side, within this fraction of its half-size
PLACE_STEP = 0.005  # m between the region points tried when its centre is overhung
PLACE_MARGIN = 0.01  # m: what counts as standing over a placed object's footprint, and clearing it


@dataclass(frozen=True)
class Subgoal:
    predicate: tuple[str, ...]  # LIBERO's, lower case: ("on", "akita_black_bowl_1", "plate_1")
    kind: str  # pick | push | open | close | turnon | turnoff
    obj: str  # the object moved, or the region / fixture articulated
    target: str | None = None  # place target (object or region site)
    joint: int = -1  # articulate: MuJoCo joint id
    goal_range: tuple[float, float] = (0.0, 0.0)  # articulate: joint values that satisfy the goal
    implied: bool = False  # not in the BDDL goal, needed to reach it (open a drawer first)


def _joint_goal(env, name: str, kind: str) -> tuple[int, tuple[float, float]]:
    """The joint and goal range of an articulate predicate on a region site or a fixture."""
    site = env.object_sites_dict.get(name)
    if site is not None:
        joints, owner = site.joints, env.get_object(site.parent_name)
    else:
        owner = env.get_object(name)
        joints = owner.joints
    if not joints:
        raise ValueError(f"{name!r} has no joint to {kind}")
    ranges = owner.object_properties["articulation"][ARTICULATE[kind]]
    return env.sim.model.joint_name2id(joints[0]), (float(min(ranges)), float(max(ranges)))


def _drawer_of(env, target: str) -> str | None:
    site = env.object_sites_dict.get(target)
    return target if site is not None and site.joints else None


def subgoals(env) -> list[Subgoal]:
    """Ordered subgoals of the task's BDDL goal (see the module docstring)."""
    model, out = env.sim.model._model, []
    for pred in env.parsed_problem["goal_state"]:
        pred = tuple(p.lower() for p in pred)
        op = pred[0]
        if op in ("on", "in"):
            obj, target = pred[1], pred[2]
            drawer = _drawer_of(env, target) if op == "in" else None
            if drawer and not any(s.kind == "open" and s.obj == drawer for s in out):
                joint, rng = _joint_goal(env, drawer, "open")
                out.append(Subgoal(("open", drawer), "open", drawer, joint=joint, goal_range=rng, implied=True))
            body = env.obj_body_id[obj]
            lo, hi = world_box(model, env.sim.data._data, collision_geoms(model, body))
            size = hi - lo
            kind = "push" if min(size[:2]) > MAX_GRASP_WIDTH and size[2] < FLAT else "pick"
            out.append(Subgoal(pred, kind, obj, target))
        elif op in ARTICULATE:
            joint, rng = _joint_goal(env, pred[1], op)
            out.append(Subgoal(pred, op, pred[1], joint=joint, goal_range=rng))
        else:
            raise ValueError(f"BDDL goal predicate {pred!r} is not supported by the relation map")
    rank = {"open": 0, "close": 2}
    return sorted(out, key=lambda s: rank.get(s.kind, 1))  # stable: the goal's own order otherwise


class GoalMap:
    """Relation terms, satisfaction and contacts for the subgoals of one task's env."""

    def __init__(self, env):
        self.env = env
        self.subgoals = subgoals(env)
        m = self.model
        names = [m.body(b).name for b in range(m.nbody)]
        self._hand = np.array([b for b, n in enumerate(names) if n.startswith("gripper0_")])
        self._robot = np.array([b for b, n in enumerate(names) if n.startswith(("gripper0_", "robot0_", "mount0_"))])

    @property
    def model(self) -> mujoco.MjModel:
        return self.env.sim.model._model

    @property
    def data(self) -> mujoco.MjData:
        return self.env.sim.data._data

    # -- which subgoal -------------------------------------------------------------------
    def satisfied(self, sg: Subgoal) -> bool:
        return bool(self.env._eval_predicate(list(sg.predicate)))

    def active(self) -> int:
        """Index of the first subgoal not yet done: unsatisfied, or satisfied with the hand still
        on it (a drawer just opened is let go before the next subgoal starts). The last one
        once all are done."""
        last = len(self.subgoals) - 1
        for i, sg in enumerate(self.subgoals):
            if sg.implied and self.served(sg):
                continue
            if not self.satisfied(sg) or (i < last and self.engaged(sg)):
                return i
        return last

    def served(self, sg: Subgoal) -> bool:
        """An implied subgoal is done once what it was for holds: a drawer opened for an object is
        left alone once the object is in (closing it is the goal's own subgoal, and a closing
        drawer would otherwise be opened again)."""
        return any(s.target == sg.obj and s.kind in PLACE_KINDS and self.satisfied(s) for s in self.subgoals)

    def engaged(self, sg: Subgoal) -> bool:
        """The hand is still on the subgoal: touching it, or (articulated) not yet backed off its handle."""
        if self.touching(sg):
            return True
        if sg.kind in PLACE_KINDS:
            return False
        eef = self.data.site_xpos[self.env.robots[0].eef_site_id]
        return bool(np.linalg.norm(eef - self.object_point(sg)) < RELEASE_CLEARANCE)

    # -- points --------------------------------------------------------------------------
    def object_point(self, sg: Subgoal) -> np.ndarray:
        if sg.kind in PLACE_KINDS:
            return self.data.xpos[self.env.obj_body_id[sg.obj]].copy()
        return self.data.geom_xpos[self._handle(sg)].copy()

    def goal_point(self, sg: Subgoal) -> np.ndarray:
        m, d = self.model, self.data
        if sg.kind in PLACE_KINDS:
            return self.place_targets(sg)[0]
        handle = self.object_point(sg)
        q = self.joint_value(sg)
        goal = q - self.closure_error(sg)
        axis = d.xaxis[sg.joint]
        if m.jnt_type[sg.joint] == mujoco.mjtJoint.mjJNT_SLIDE:
            return handle + axis * (goal - q)
        return rotate_about(handle, d.xanchor[sg.joint], axis, goal - q)

    def place_targets(self, sg: Subgoal) -> tuple[np.ndarray, np.ndarray]:
        """(goal, entry) of a place subgoal from one `place_points`: the object's origin resting at
        the goal, and where it comes down (its origin at the entry, the lift above resting there)."""
        entry, goal, lift = self.place_points(sg)
        at_goal = self.resting_at(sg, goal)
        if lift == 0.0 and np.array_equal(entry, goal):
            return at_goal, at_goal.copy()
        return at_goal, self.resting_at(sg, entry) + [0.0, 0.0, lift]

    def resting_at(self, sg: Subgoal, xy: np.ndarray) -> np.ndarray:
        """The object's origin resting on what is under `xy`."""
        m, d = self.model, self.data
        body = self.env.obj_body_id[sg.obj]
        lo, _ = world_box(m, d, collision_geoms(m, body))
        bottom = d.xpos[body][2] - lo[2]  # origin height above the object's lowest point
        return np.array([xy[0], xy[1], self._floor(sg, xy, body) + bottom])

    def _floor(self, sg: Subgoal, xy: np.ndarray, body: int) -> float:
        """What the object would rest on at `xy`: for `In` a region, the first surface down from
        the region's centre (a microwave's floor, not its roof, which the region's box reaches
        into); else the first down from above the target."""
        m, d = self.model, self.data
        point = np.array([xy[0], xy[1], self._target_centre(sg.target)[2]])
        inside = sg.predicate[0] == "in" and self.region_half_size(sg) is not None
        return surface_below(m, d, point, body, self._robot, start=0.0 if inside else RAY_CLEARANCE)

    def _movable(self, sg: Subgoal) -> np.ndarray:
        """Bodies of the movable objects other than the moved one and the place target."""
        site = self.env.object_sites_dict.get(sg.target)
        target = site.parent_name if site is not None else sg.target
        return np.array([b for n, b in self.env.obj_body_id.items()
                         if n in self.env.objects_dict and n not in (target, sg.obj)], dtype=self._robot.dtype)

    def place_tolerance(self, sg: Subgoal) -> float:
        """How far (xy, m) from the goal point the object may be let go: a third of a target region's
        half-size (up to 3 cm); 1.2 cm on another object (LIBERO's On wants the centres within 3 cm)."""
        site = self.env.object_sites_dict.get(sg.target)
        if site is None or site.size is None:
            return 0.012
        return float(np.clip(min(np.abs(site.size[:2])) / 3.0, 0.008, 0.03))

    def region_half_size(self, sg: Subgoal) -> np.ndarray | None:
        """(x, y) half-size of the target region (LIBERO's `in_box` and `under` tests: a box about
        the site), or None when the target is an object."""
        site = self.env.object_sites_dict.get(sg.target)
        if site is None or site.size is None:
            return None
        mat = self.data.site_xmat[self.model.site(sg.target).id].reshape(3, 3)
        return (np.abs(mat) @ np.abs(np.asarray(site.size, dtype=float)))[:2]

    def neighbours(self, sg: Subgoal) -> np.ndarray:
        """(k, 2, 3) world boxes (lo, hi) of the other movable objects: what a pick's hand must clear,
        what a push would shove along."""
        m, d = self.model, self.data
        boxes = []
        for name in self.env.objects_dict:
            geoms = collision_geoms(m, self.env.obj_body_id[name])
            if name != sg.obj and len(geoms):
                boxes.append(world_box(m, d, geoms))
        return np.array(boxes).reshape(-1, 2, 3)

    def headroom(self, sg: Subgoal) -> float:
        """Free height above the moved object's top (something may hang over it: an open drawer)."""
        m, d = self.model, self.data
        body = self.env.obj_body_id[sg.obj]
        lo, hi = world_box(m, d, collision_geoms(m, body))
        top = [[x, y, hi[2] + 0.002] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])] + [[*d.xpos[body][:2], hi[2] + 0.002]]
        return clearance_above(m, d, np.array(top), body, self._robot)

    def place_points(self, sg: Subgoal) -> tuple[np.ndarray, np.ndarray, float]:
        """(entry, goal, lift) of a place subgoal: xy where the object comes down, xy where it is let
        go, and how far above its resting height it comes down at the entry.

        Entry and goal are the target's centre, lift 0, unless something hangs over the object's
        footprint there (a drawer's region runs on under the cabinet, beneath the upper drawer's
        handle). Then the entry is the region's point nearest the centre where nothing reaching
        above the placed object's top stands over its footprint, the lift clears the lower things
        there (the drawer's front wall), and the goal is the first point from the entry toward the
        centre with the footprint inside the region and clear of what stands there (the entry if
        none): the object comes down at the entry, slides in under the overhang and is let down.
        Something standing in the region moves the entry aside. Objects placed on one region (both
        moka pots on the stove) take a slot each, spread along its longer side, in place of the
        centre; objects put in one (a basket's) may rest on each other and share its centre."""
        body = self.env.obj_body_id[sg.obj]
        centre = self._target_centre(sg.target)
        half = self.region_half_size(sg)
        c = region = centre[:2]
        if half is None:
            return c, c, 0.0
        sharing = [s for s in self.subgoals if s.kind in PLACE_KINDS and s.target == sg.target]
        if len(sharing) > 1 and sg.predicate[0] == "on":  # several objects on one region: a slot each (in a basket they may pile)
            axis = int(half[1] > half[0])
            c = c.copy()
            c[axis] += np.linspace(-1.0, 1.0, len(sharing))[sharing.index(sg)] * SLOT_SPREAD * half[axis]
        m, d = self.model, self.data
        lo, hi = world_box(m, d, collision_geoms(m, body))
        floor = self._floor(sg, c, body)
        top = floor + (hi[2] - lo[2]) + PLACE_MARGIN
        lo, hi = lo[:2] - d.xpos[body][:2], hi[:2] - d.xpos[body][:2]  # the footprint about the origin
        geoms = self._scenery(body)
        boxes = geom_boxes(m, d, geoms)
        near = (boxes[:, 1, 2] > floor + PLACE_MARGIN) & (boxes[:, 0, 2] < floor + PLACE_COLUMN)
        boxes, movable = boxes[near], np.isin(m.geom_bodyid[geoms[near]], self._movable(sg))

        def under(xy: np.ndarray, which: np.ndarray) -> np.ndarray:  # (n, 2) points -> (n, boxes): over the footprint
            return np.all((which[None, :, 1, :2] > xy[:, None] + lo) & (which[None, :, 0, :2] < xy[:, None] + hi), axis=2)

        # Another object in the way counts however low (it is not passed over); the scene's own
        # parts count when they reach above the placed object's top.
        tall = movable | (boxes[:, 1, 2] > top)
        over, low = boxes[tall], boxes[~tall]
        solid = over[over[:, 0, 2] < top]  # standing below its top: not slid under either
        if not under(c[None], over).any():
            return c, c, 0.0
        axes = [np.concatenate([-np.arange(PLACE_STEP, h, PLACE_STEP)[::-1], np.arange(0.0, h, PLACE_STEP)]) for h in half]
        points = region + np.array([[x, y] for x in axes[0] for y in axes[1]])  # origins inside the region
        points = points[~under(points, over).any(axis=1)]
        if not len(points):
            return c, c, 0.0
        entry = points[np.argmin(np.linalg.norm(points - c, axis=1))]
        walls = low[under(entry[None], low)[0]]
        lift = float(walls[:, 1, 2].max() - floor) + PLACE_MARGIN if len(walls) else PLACE_MARGIN
        path = entry + np.linspace(0.0, 1.0, 21)[:, None] * (c - entry)
        inside = np.all((path + lo >= region - half + PLACE_STEP) & (path + hi <= region + half - PLACE_STEP), axis=1)
        inside &= ~under(path, solid).any(axis=1)
        return entry, (path[np.argmax(inside)] if inside.any() else entry), lift

    def _scenery(self, body: int) -> np.ndarray:
        """Collision geoms of simple shape (boxes, cylinders...) that are neither the robot nor
        `body`: a mesh's bounding box would cover its own hollows."""
        m = self.model
        geoms = np.nonzero((m.geom_contype != 0) | (m.geom_conaffinity != 0))[0]
        keep = (m.geom_type[geoms] != mujoco.mjtGeom.mjGEOM_MESH) & (m.geom_bodyid[geoms] != body)
        keep &= ~np.isin(m.geom_bodyid[geoms], self._robot) & (m.geom_bodyid[geoms] != 0)
        return geoms[keep]

    def _target_centre(self, target: str) -> np.ndarray:
        d = self.data
        if target in self.env.object_sites_dict:
            return d.site_xpos[self.model.site(target).id].copy()
        body = self.env.obj_body_id[target]
        lo, hi = world_box(self.model, d, collision_geoms(self.model, body))
        return np.array([d.xpos[body][0], d.xpos[body][1], hi[2]])

    def opening(self, sg: Subgoal) -> np.ndarray:
        """The joint's world axis, signed so that moving along it opens (the joint value heads from
        the closed range to the open one)."""
        art = self.env.get_object(self._owner(sg)).object_properties["articulation"]
        opens = np.mean(art.get("default_open_ranges") or [1.0]) - np.mean(art.get("default_close_ranges") or [0.0])
        return self.data.xaxis[sg.joint] * (np.sign(opens) or 1.0)

    def _handle(self, sg: Subgoal) -> int:
        # A drawer's handle is at its front: furthest along the opening direction.
        return handle_geom(self.model, self.data, sg.joint, self.opening(sg))

    def _owner(self, sg: Subgoal) -> str:
        site = self.env.object_sites_dict.get(sg.obj)
        return site.parent_name if site is not None else sg.obj

    # -- joint ---------------------------------------------------------------------------
    def joint_value(self, sg: Subgoal) -> float:
        return float(self.data.qpos[self.model.jnt_qposadr[sg.joint]])

    def closure_error(self, sg: Subgoal) -> float:
        """Joint value minus the nearest value in the goal range shrunk by RANGE_MARGIN (0 inside)."""
        if sg.kind in PLACE_KINDS:
            return 0.0
        lo, hi = sg.goal_range
        pad = RANGE_MARGIN * (hi - lo)
        q = self.joint_value(sg)
        return q - float(np.clip(q, lo + pad, hi - pad))

    # -- contacts ------------------------------------------------------------------------
    def grasped(self, sg: Subgoal) -> bool:
        if sg.kind in PLACE_KINDS:
            return bool(self.env._check_grasp(self.env.robots[0].gripper, self.env.get_object(sg.obj)))
        return False

    def held(self, sg: Subgoal) -> bool:
        """Grasped, or touched by a closed hand: contact on one pad flickers while a rim is carried."""
        if sg.kind not in PLACE_KINDS:
            return False
        closed = float(np.broadcast_to(self.env.robots[0].gripper.current_action, 2)[1]) > 0.9
        return self.grasped(sg) or (closed and self.touching(sg))

    def touching(self, sg: Subgoal) -> bool:
        """Any gripper geom in contact with the moved object or the articulated part."""
        body = self.env.obj_body_id[sg.obj] if sg.kind in PLACE_KINDS else int(self.model.jnt_bodyid[sg.joint])
        return self._hand_on(body)

    def hand_on_target(self, sg: Subgoal) -> bool:
        """A gripper geom in contact with the place target (the object a target region belongs to):
        the hand can take what it carries no lower."""
        site = self.env.object_sites_dict.get(sg.target)
        body = self.env.obj_body_id.get(site.parent_name if site is not None else sg.target)
        return body is not None and self._hand_on(body)

    def _hand_on(self, body: int) -> bool:
        m, d = self.model, self.data
        g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
        b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
        hand = self._hand
        return bool(np.any((b1 == body) & np.isin(b2, hand)) or np.any((b2 == body) & np.isin(b1, hand)))

