"""Scripted skills for LIBERO's Panda: the poses that finish the active subgoal, read off a view.

A skill is memoryless, like the twin's planner: each call reads where things are (`View`) and
returns the remaining plan as EEF poses (position, orientation, gripper command). The expert
gives it the true state; the nominal stand-in a stale, biased, noisy estimate of the object.
Families: `pick` (top-down, across the narrowest width at which the hand's body clears the taller
neighbours; wider than the hand, by the rim if hollow, by the handle if solid; set down from above,
or, where something hangs over the goal, down beside it and slid in under it), `push` (flat objects
pushed into the goal region the way that shoves the other objects least; a dish from inside its
rim), `articulate` (grasp a drawer handle from the front and pull it open along the slide; push a
drawer shut from in front of its handle; push a knob's tab around its axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OPEN, CLOSE = -1.0, 1.0
DOWN = np.array([0.0, 0.0, -1.0])
TRAVEL_ABOVE = 0.22  # m: EEF height for carrying, above the lower of the object and its goal (clears the scene)
CLEARANCE = 0.08  # m above a grasp or place pose before descending to it
HAND_WIDTH = 0.075  # widest grasp, m
RIM_DEPTH = 0.015  # m below a rim the fingertips close
HOLLOW = 0.02  # m: an object whose own floor lies this far below its top is hollow (taken by the rim)
HANDLE_REACH = 0.05  # m (plan) from a handle's outermost box to the others that are part of it
RELEASE_HEIGHT = 0.05  # m above its goal point an object already in its goal region may be let go
LIFT_HEADROOM = 0.12  # m of free space above a held object before it is lifted straight up
GRASP_ROT_TOL = 0.05  # rad: close only once the hand is turned to the grasp (a tilted rim grasp slips)
PUSH_GAP = 0.02  # m between a pushed object's edge and the fingers before the push
RECESS = 0.008  # m: an object whose top is this much above its floor (a plate) is pushed from inside its rim
PUSH_STEP = 0.04  # m: a push aims this far ahead at most (slow enough for the hand to stay low)
VIA_TOL = 0.01  # m: a push this close to its turn goes straight for the aim
AIM_GRID = 5  # candidate aims per axis over the (shrunk) goal region
SWEEP_LENGTH_COST = 0.05  # per metre of push, against the overlap depth (m) it shoves through, summed per cm
RIM_CATCH = 0.008  # m: the EEF below the rim top plus this, the fingertips are below the rim
OVERSHOOT = 0.025  # m a handle is moved past its goal before it is let go
# The Panda hand about the EEF (robosuite's model): its body spans +-0.105 m along the fingers and
# +-0.032 across from 0.026 m above the EEF up; the open fingers +-0.068 along, +-0.011 across, from
# 0.012 below it.
HAND_BODY = (0.105, 0.032, 0.026)
FINGERS_OPEN = (0.068, 0.011, -0.012)
SHUT_GAP = 0.03  # m in front of a drawer's handle the closed hand comes down to push it shut
SHUT_PITCH = np.radians(35)  # the pushing hand's tilt from vertical toward the drawer
HANDLE_PITCH = np.radians(20)  # the hand meets a drawer handle from the front and this much above:
# the Panda hand is ~0.2 m wide along its fingers, so level and upright it hits what stands below


def frame(approach: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """EEF orientation with its z-axis along `approach` and the fingers closing along `fingers`
    (robosuite's Panda EEF frame: columns [fingers, approach x fingers, approach])."""
    a = approach / np.linalg.norm(approach)
    f = fingers - a * (fingers @ a)
    f /= np.linalg.norm(f)
    return np.column_stack([f, np.cross(a, f), a])


def rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if np.pi - angle < 1e-6:  # 180 degrees: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        return axis * angle
    return w / (2.0 * np.sin(angle)) * angle


def closest_fingers(rot: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """The hand is symmetric: of +-fingers, the one nearer the present finger axis."""
    return fingers if fingers @ rot[:, 0] >= 0 else -fingers


@dataclass(frozen=True)
class Pose:
    pos: np.ndarray
    rot: np.ndarray
    grip: float
    tol: float = 0.01  # m: reached once within this (the plan moves on)


@dataclass(frozen=True)
class View:
    """What a skill reads about the active subgoal (true state, or an estimate of it)."""

    kind: str
    eef: np.ndarray
    rot: np.ndarray  # EEF orientation (3, 3)
    grip: float  # the gripper's own command state: -1 open ... +1 closed
    grasped: bool
    touching: bool
    obj: np.ndarray  # object origin, or the handle of the articulated part
    goal: np.ndarray  # where `obj` should end
    corners: np.ndarray  # (n, 3) corners of the object's collision boxes (place subgoals)
    floor: float = 0.0  # height of the object's own top surface at its origin (a plate's floor inside the rim)
    axis: np.ndarray | None = None  # articulated joint axis (world; a slide's points the opening way)
    anchor: np.ndarray | None = None  # a point on that axis
    slide: bool = True
    closure: float = 0.0  # joint error (joint value minus goal)
    satisfied: bool = False  # LIBERO's predicate of this subgoal holds
    headroom: float = 1.0  # m of free space above the moved object
    place_tol: float = 0.012  # m (xy) from the goal point within which the object may be let go
    region: np.ndarray | None = None  # (x, y) half-size of the goal region about `goal` (push subgoals)
    neighbours: np.ndarray | None = None  # (k, 2, 3) boxes (lo, hi) of the other movable objects (pick, push)
    hand_on_target: bool = False  # the hand touches the place target (a basket's rim: it can go no lower)
    entry: np.ndarray | None = None  # where a placed object comes down, when not over its goal (it slides in)

    @property
    def travel_z(self) -> float:
        """Carrying height: above the table the object stands on (scenes differ: LIBERO-10's living room is low)."""
        return float(min(self.corners[:, 2].min(), self.goal[2])) + TRAVEL_ABOVE


def plan(v: View) -> list[Pose]:
    if v.kind == "pick":
        return pick(v)
    if v.kind == "push":
        return push(v)
    if v.slide:
        return push_shut(v) if v.kind == "close" else articulate(v)
    return turn(v)


def _rise(v: View, to: np.ndarray, z: float) -> list[Pose]:
    """Go up first when the EEF is low and the next pose is elsewhere (no dragging through things)."""
    if v.eef[2] < z - 0.03 and np.linalg.norm(to[:2] - v.eef[:2]) > 0.03:
        return [Pose(np.array([v.eef[0], v.eef[1], z]), v.rot, v.grip, tol=0.03)]
    return []


def _descend(v: View, pos: np.ndarray, rot: np.ndarray, grip: float, height: float = CLEARANCE,
             travel: float = 0.0) -> list[Pose]:
    """Travel above `pos`, then straight down to it. Once the EEF is over it, the via pose above
    is done (memoryless: read off the state, not remembered)."""
    above = pos + [0, 0, height]
    if np.linalg.norm(v.eef[:2] - pos[:2]) < 0.012 and v.eef[2] < above[2] + 0.015:
        return [Pose(pos, rot, grip, tol=0.006)]
    return _rise(v, above, max(above[2], travel)) + [Pose(above, rot, grip, tol=0.01), Pose(pos, rot, grip, tol=0.006)]


# -- pick and place ----------------------------------------------------------------------
def grasp_pose(v: View) -> tuple[np.ndarray, np.ndarray]:
    """(EEF position, orientation) that grasps the object: across its narrowest horizontal width;
    wider than the hand, by its handle when it is solid and has one (a moka pot), else by the rim
    on the side facing the robot."""
    c = v.corners
    if _widths(c).min() <= HAND_WIDTH - 0.01:
        return _top_grasp(v, c, v.neighbours)
    handle = _handle(v)
    if handle is not None:
        part, rest = handle
        others = rest if v.neighbours is None else np.concatenate([v.neighbours, rest])
        return _top_grasp(v, part, others)
    lo, hi = c.min(axis=0), c.max(axis=0)
    fingers = np.array([-1.0, 0.0, 0.0])  # by the rim: the edge towards the robot (-x), fingers across the wall
    pos = np.array([lo[0] + 0.004, (lo[1] + hi[1]) / 2, hi[2] - RIM_DEPTH])
    return pos, frame(DOWN, closest_fingers(v.rot, fingers))


_ANGLES = np.linspace(0.0, np.pi, 12, endpoint=False)
_DIRS = np.stack([np.cos(_ANGLES), np.sin(_ANGLES), np.zeros_like(_ANGLES)], axis=1)


def _widths(c: np.ndarray) -> np.ndarray:
    """Horizontal widths of the points `c` along 12 directions over half a turn."""
    return np.ptp(c @ _DIRS.T, axis=0)


def _top_grasp(v: View, c: np.ndarray, others: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Top-down across the narrowest width of the points `c` at which the hand's body clears the
    taller `others` (the narrowest if none is clear), 2 cm below their top."""
    lo, hi = c.min(axis=0), c.max(axis=0)
    widths = _widths(c)
    pos = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] - min(0.02, 0.5 * (hi[2] - lo[2]))])
    # a flat box: the open fingertips stay above what it stands on (they would drag on it)
    pos[2] = max(pos[2], lo[2] - FINGERS_OPEN[2] + 0.003)
    ways = [i for i in np.argsort(widths, kind="stable") if widths[i] <= HAND_WIDTH - 0.01]
    fingers = _DIRS[min(ways, key=lambda i: _hand_overlap(pos, _DIRS[i], others))]
    return pos, frame(DOWN, closest_fingers(v.rot, fingers))


def _handle(v: View) -> tuple[np.ndarray, np.ndarray] | None:
    """(corners of the handle, (k, 2, 3) boxes of the rest) of a solid object too wide to grasp, or
    None. The object's collision boxes (`v.corners`, 8 per box) that stand outside its widest box
    (the body) in plan; the handle is the outermost of them and those within HANDLE_REACH of it
    (a spout on the other side is not). A hollow object (its own floor well below its top: a mug,
    a bowl) has a rim to take instead, and a handle thinner than the hand must fit in."""
    boxes = v.corners.reshape(-1, 8, 3)
    top = v.corners[:, 2].max()
    if len(boxes) < 2 or top - v.floor > HOLLOW:
        return None
    lo, hi = boxes.min(axis=1), boxes.max(axis=1)
    body = int(np.argmax(np.prod(hi[:, :2] - lo[:, :2], axis=1)))
    centre = (lo + hi)[:, :2] / 2
    outside = np.any((centre < lo[body, :2]) | (centre > hi[body, :2]), axis=1)
    if not outside.any():
        return None
    dist = np.linalg.norm(centre - centre[body], axis=1)
    tip = int(np.argmax(np.where(outside, dist, -1.0)))
    part = outside & (np.linalg.norm(centre - centre[tip], axis=1) < HANDLE_REACH)
    if _widths(boxes[part].reshape(-1, 3)).min() > HAND_WIDTH - 0.01:
        return None
    return boxes[part].reshape(-1, 3), np.stack([lo[~part], hi[~part]], axis=1)


def _hand_overlap(pos: np.ndarray, fingers: np.ndarray, boxes: np.ndarray | None) -> int:
    """How many points of the open hand's footprint at `pos` (fingers along `fingers`) lie in a
    neighbour box tall enough to meet that part of the hand."""
    if boxes is None or not len(boxes):
        return 0
    across = np.array([-fingers[1], fingers[0]])
    hits = 0
    for along_half, across_half, above in (HAND_BODY, FINGERS_OPEN):
        grid = np.stack(np.meshgrid(np.linspace(-along_half, along_half, 9), np.linspace(-across_half, across_half, 3)), -1)
        xy = pos[:2] + grid.reshape(-1, 2) @ np.stack([fingers[:2], across])
        tall = boxes[boxes[:, 1, 2] > pos[2] + above]
        inside = (xy[:, None, :] >= tall[None, :, 0, :2]) & (xy[:, None, :] <= tall[None, :, 1, :2])
        hits += int(inside.all(axis=2).any(axis=1).sum())
    return hits


def pick(v: View) -> list[Pose]:
    height = np.ptp(v.corners[:, 2])
    # Once on the way down it may drift a little: twice the tolerance then, so it does not go back up.
    lowering = v.obj[2] < v.travel_z - CLEARANCE
    over_goal = np.linalg.norm(v.obj[:2] - v.goal[:2]) < v.place_tol * (2.0 if lowering else 1.0)
    dz = v.obj[2] - v.goal[2]
    # Set down, or already in the goal region and low, or as low as the hand can take it into the
    # target (its rim stops the hand); a region's predicate can hold well above it, and dropped from
    # higher it bounces out.
    if v.grasped and over_goal and (dz < 0.02 or (v.satisfied and (dz < RELEASE_HEIGHT or v.hand_on_target))):
        return [Pose(v.eef, v.rot, OPEN)]
    if v.grasped and v.grip < 0.99:  # squeeze fully before lifting (a rim grasp slips otherwise)
        return [Pose(v.eef, v.rot, CLOSE)]
    if v.grasped and v.headroom < LIFT_HEADROOM:  # something hangs over it: slide out toward the robot first
        return [Pose(v.eef + [-0.05, 0.0, 0.005], v.rot, CLOSE, tol=0.01)]
    if v.grasped:
        offset = v.eef - v.obj  # carry: the EEF keeps its offset to the object
        place = v.goal + offset + [0, 0, 0.01]
        travel = max(v.travel_z, place[2] + CLEARANCE)
        above = np.array([place[0], place[1], travel])
        if over_goal:
            return [Pose(place, v.rot, CLOSE, tol=0.006), Pose(place, v.rot, OPEN)]
        if v.entry is not None and np.linalg.norm(v.entry[:2] - v.goal[:2]) > v.place_tol:
            return _slide_in(v, offset, travel)
        return _rise(v, above, travel) + [Pose(above, v.rot, CLOSE, tol=0.015), Pose(place, v.rot, CLOSE, tol=0.006),
                                          Pose(place, v.rot, OPEN)]
    pos, rot = grasp_pose(v)
    above = pos + [0, 0, max(CLEARANCE, height)]
    if v.grip > 0.0 and not _at_grasp(v.eef, pos, slack=0.004) or v.grip > 0.95:
        up = v.eef + [0, 0, 0.02]
        return [Pose(up, v.rot, OPEN, tol=0.02)]  # closed on nothing, or missed: open up and retry
    if _at_grasp(v.eef, pos) and np.linalg.norm(rotvec(rot @ v.rot.T)) < GRASP_ROT_TOL:
        return [Pose(pos, rot, CLOSE)]
    xy = np.linalg.norm(v.eef[:2] - pos[:2])
    if xy < 0.01 and v.eef[2] < above[2] + 0.01:
        return [Pose(pos, rot, OPEN, tol=0.006), Pose(pos, rot, CLOSE)]
    return _rise(v, above, max(above[2], v.travel_z)) + [Pose(above, rot, OPEN, tol=0.008), Pose(pos, rot, OPEN, tol=0.006),
                                                        Pose(pos, rot, CLOSE)]


def _at_grasp(eef: np.ndarray, pos: np.ndarray, slack: float = 0.0) -> bool:
    """Close enough to the grasp pose to close: within 8 mm, or down at its height and within 14 mm
    across (low and near the robot's base the arm stalls about a centimetre short)."""
    return bool(np.linalg.norm(eef - pos) < 0.008 + slack
                or (abs(eef[2] - pos[2]) < 0.005 + slack and np.linalg.norm(eef[:2] - pos[:2]) < 0.014 + slack))


def _slide_in(v: View, offset: np.ndarray, travel: float) -> list[Pose]:
    """Down at the entry to its height, then across to over the goal (something hangs over the
    goal itself: the object passes under it low), where the place proper lets it down."""
    dest = v.entry + offset
    span = v.goal[:2] - v.entry[:2]
    t = np.clip((v.obj[:2] - v.entry[:2]) @ span / (span @ span), 0.0, 1.0)
    on_path = np.linalg.norm(v.obj[:2] - (v.entry[:2] + t * span)) < 0.015
    across = np.array([*(v.goal[:2] + offset[:2]), dest[2]])
    if on_path and v.obj[2] < v.entry[2] + 0.01:
        return [Pose(across, v.rot, CLOSE, tol=0.006)]
    return _descend(v, dest, v.rot, CLOSE, height=max(travel - dest[2], CLEARANCE)) + [Pose(across, v.rot, CLOSE, tol=0.006)]


# -- push --------------------------------------------------------------------------------
def push(v: View) -> list[Pose]:
    """Closed hand behind the object on the line to its aim (`push_aim`), then along that line; a
    dish (its top well above its floor) from inside, against the rim on the aim's side."""
    to_goal = push_aim(v) - v.obj[:2]
    dist = np.linalg.norm(to_goal)
    if dist < 1e-6:  # there: hold (no direction to push along)
        return [Pose(v.eef, v.rot, CLOSE)]
    u = np.append(to_goal / dist, 0.0)
    if v.corners[:, 2].max() - v.floor > RECESS:
        return push_inside(v, u, dist)
    reach = np.max(v.corners[:, :2] @ u[:2]) - v.obj[:2] @ u[:2]  # object edge beyond its origin, along u
    z = v.corners[:, 2].max() + 0.005
    behind = np.array([*(v.obj[:2] - u[:2] * (reach + PUSH_GAP)), z])
    rot = frame(DOWN, closest_fingers(v.rot, np.array([-u[1], u[0], 0.0])))
    rel = v.eef - behind
    along, across = rel @ u, np.linalg.norm(rel[:2] - (rel @ u) * u[:2])
    if across < 0.015 and -0.03 < along < PUSH_GAP + 0.01 and abs(rel[2]) < 0.02:
        return [Pose(behind + u * (PUSH_GAP + min(dist, 0.04)), rot, CLOSE, tol=0.004)]
    return _descend(v, behind, rot, CLOSE)


def push_aim(v: View) -> np.ndarray:
    """(x, y) a push heads for next: on the way into the goal region (shrunk to half) that shoves
    the other objects least, straight or with one axis-aligned turn; the shorter on a tie."""
    if v.region is None:
        return v.goal[:2]
    half = v.region / 2.0
    start = v.obj[:2]
    radius = 0.5 * np.ptp(v.corners[:, :2], axis=0).max()
    best, best_cost = v.goal[:2], np.inf
    for fx in np.linspace(-1.0, 1.0, AIM_GRID):
        for fy in np.linspace(-1.0, 1.0, AIM_GRID):
            aim = v.goal[:2] + half * [fx, fy]
            for via in (aim, np.array([start[0], aim[1]]), np.array([aim[0], start[1]])):
                if np.linalg.norm(via - start) < VIA_TOL:  # at the turn already: straight on
                    via = aim
                path = np.concatenate([_segment(start, via), _segment(via, aim)])
                cost = _sweep(path, radius, v.neighbours) + SWEEP_LENGTH_COST * (
                    np.linalg.norm(via - start) + np.linalg.norm(aim - via))
                if cost < best_cost - 1e-9:
                    best, best_cost = via, cost
    return best


def _segment(a: np.ndarray, b: np.ndarray, step: float = 0.01) -> np.ndarray:
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
    return a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a)


def _sweep(points: np.ndarray, radius: float, boxes: np.ndarray | None) -> float:
    """How deep a disc of `radius` moved through `points` (xy) cuts into the boxes (their xy), summed (m * points)."""
    if boxes is None or not len(boxes):
        return 0.0
    near = np.clip(points[:, None, :], boxes[None, :, 0, :2], boxes[None, :, 1, :2])  # closest box point
    return float(np.maximum(radius - np.linalg.norm(points[:, None, :] - near, axis=2), 0.0).sum())


def push_inside(v: View, u: np.ndarray, dist: float) -> list[Pose]:
    """Closed fingers down on the dish's floor at its centre, then along the line to the goal: they
    meet the rim on the goal side and carry it along, kept on the line through the dish's centre
    (so it heads for the goal). Nothing has to fit behind the dish."""
    rot = frame(DOWN, closest_fingers(v.rot, u))  # the hand's long side along the way: it sweeps less
    z = v.floor  # the EEF to the floor: the fingertips reach 0.013 below it and press on it
    rel = v.eef - v.obj
    inner = 0.5 * np.ptp(v.corners[:, :2], axis=0).min() - PUSH_GAP  # within the rim, short of it
    if np.linalg.norm(rel[:2]) < inner and v.eef[2] < v.corners[:, 2].max() + RIM_CATCH:
        side = rel[:2] - (rel[:2] @ u[:2]) * u[:2]  # off the line through the centre: slide back onto it
        return [Pose(np.array([*(v.eef[:2] + u[:2] * min(dist, PUSH_STEP) - side), z]), rot, CLOSE, tol=0.004)]
    return _descend(v, np.array([v.obj[0], v.obj[1], z]), rot, CLOSE)


# -- articulated -------------------------------------------------------------------------
def articulate(v: View) -> list[Pose]:
    """A drawer: grasp its handle from the front (fingers closing vertically), move it to the goal."""
    out = v.goal - v.obj  # where the handle must go
    face = v.axis  # the slide's opening direction: the handle's front, away from the cabinet
    approach = -face * np.cos(HANDLE_PITCH) + DOWN * np.sin(HANDLE_PITCH)
    bar = np.cross(face, [0.0, 0.0, 1.0])  # the handle bar's long axis (horizontal)
    rot = frame(approach, closest_fingers(v.rot, np.cross(bar, approach)))
    pre = v.obj - approach * 0.08
    if v.satisfied:  # done: back off while letting go (the opening rear finger would push the face)
        return [Pose(v.eef + face * 0.04, v.rot, OPEN, tol=0.01)]
    if v.touching and v.grip > 0.9:  # holding the handle: take it to the goal
        # Past the goal: letting go of the handle pushes it back a little (the rear finger opens onto the face).
        return [Pose(v.goal + out / max(np.linalg.norm(out), 1e-9) * OVERSHOOT, rot, CLOSE, tol=0.004)]
    rel = v.eef - v.obj
    if np.linalg.norm(rel) < 0.008:
        return [Pose(v.obj, rot, CLOSE)]
    along = rel @ -approach  # on the approach line, between the pre-grasp pose and the handle
    if v.grip < 0.0 and -0.01 < along < 0.09 and np.linalg.norm(rel + along * approach) < 0.012:
        return [Pose(v.obj, rot, OPEN, tol=0.006), Pose(v.obj, rot, CLOSE)]
    return [Pose(pre, rot, OPEN, tol=0.008), Pose(v.obj, rot, OPEN, tol=0.006), Pose(v.obj, rot, CLOSE)]


def push_shut(v: View) -> list[Pose]:
    """A drawer to close: the closed hand comes down in front of its handle and pushes it in. No
    grasp: the hand stays in front of the drawer, where the handle's pre-grasp pose, level and
    further out, may be out of the arm's reach (something stands before the cabinet)."""
    face = v.axis  # the opening direction: in front of the handle
    if v.satisfied:  # shut: lift off
        return [Pose(v.eef + [0, 0, 0.05], v.rot, CLOSE, tol=0.01)]
    contact = v.obj + face * SHUT_GAP
    # Fingertips tilted toward the push: the wrist and forearm stay back and up, off the cabinet.
    approach = DOWN * np.cos(SHUT_PITCH) - face * np.sin(SHUT_PITCH)
    rot = frame(approach, closest_fingers(v.rot, np.cross(face, [0.0, 0.0, 1.0])))  # the hand's narrow side to the face
    rel = v.eef - contact
    if np.linalg.norm(rel) < 0.012 or (v.touching and rel @ face < 0.01):
        return [Pose(contact - face * 0.03, rot, CLOSE, tol=0.004)]
    return _descend(v, contact, rot, CLOSE)


def turn(v: View) -> list[Pose]:
    """A knob: the closed hand pushes a tab tangentially around the axis until the goal angle.

    Of the knob's outer geoms (tabs) it takes the one at hand, or else the one furthest from the
    robot (+x): the arm cannot reach low near its own base.
    """
    radial = v.corners - v.anchor
    radial -= np.outer(radial @ v.axis, v.axis)
    dist = np.linalg.norm(radial, axis=1)
    outer = np.nonzero(dist > 0.7 * dist.max())[0]
    near = np.linalg.norm(v.corners[outer] - v.eef, axis=1)
    # Keep pushing the tab at hand; otherwise take the one furthest from the robot.
    k = outer[np.argmin(near)] if near.min() < 0.04 else outer[np.argmax(v.corners[outer, 0])]
    tab, out = v.corners[k], radial[k] / dist[k]
    tangent = np.cross(v.axis, out) * (-np.sign(v.closure) or 1.0)  # where the tab must go
    contact = tab - tangent * 0.02 + [0, 0, 0.005]
    rot = frame(DOWN, closest_fingers(v.rot, tangent))
    rel = v.eef - contact
    if v.satisfied:  # done: lift off the knob
        return [Pose(v.eef + [0, 0, 0.05], v.rot, CLOSE, tol=0.01)]
    if np.linalg.norm(rel) < 0.012 or (v.touching and rel @ tangent > -0.01):
        return [Pose(contact + tangent * 0.03, rot, CLOSE, tol=0.004)]
    return _descend(v, contact, rot, CLOSE)
