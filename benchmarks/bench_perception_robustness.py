"""The orange estimator in conditions nobody tuned it for: what a real table does to perception.

    python benchmarks/bench_perception_robustness.py [--placements 100 --runs 20 --ticks 3000]

Every condition perturbs the twin's render model after calibration (`PerturbedCameras`): the
estimator keeps the calibration of the unperturbed cameras, as a calibration file would.
- Scenes (`--placements` per condition, 640x480; visibility from 320x240 segmentation renders): the random placements of `bench_perception.py`
  (orange on the table or in the basket, the arm at its start posture, at random or hovering;
  one in ten with the orange hidden) plus held frames of expert episodes. Conditions: nominal;
  light x0.6 / x1.3; orange radius 20 / 22 / 28 / 30 mm (nominal 25); an orange-coloured 40 mm
  cube, 15 mm and 30 mm balls on the table; the open jaw between the orange and the front
  camera; the front camera shifted 1 / 2 cm or turned 1 / 2 degrees, the wrist camera shifted
  1 / 2 cm along its image axes (a random direction per scene). Both cameras and front-only.
  Per condition: detect rate where at least half of the orange shows (MuJoCo segmentation, ground
  truth only), median / p95 error, errors > 20 mm, false detections (orange hidden), wrong-object
  estimates (nearer a look-alike than the orange), false "held".
- Sequences (`--runs` expert episodes per moved-camera condition, first 2 s = 60 ticks at 30 Hz,
  320x240; and `--ticks` unmoved ticks): does `CalibrationMonitor` notice within 2 s, and does it
  stay quiet on unmoved cameras.
- Continuity (`--continuity-runs` whole expert episodes per condition, 320x240): the estimator
  alone beside `OrangeTracker` with no look-alike and with a ball of the orange's own size and
  colour on the table (from the start; set down at tick 30): known rate, wrong-object ticks, error.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import cerevla_data  # noqa: F401, I001  (first: it picks the GL backend before mujoco loads)
import cv2
import mujoco
import numpy as np

from bench_perception import episode_frames, placements
from cerevla_data.perception.monitor import CalibrationMonitor
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.tracking import OrangeTracker
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.render.perturb import PerturbedCameras
from cerevla_data.sim.twin import Twin

LOOKALIKES = (("box", 0.02), ("sphere", 0.0075), ("sphere", 0.015))  # 40 mm cube, 15 / 30 mm balls
MOVES = {"front_shift_1cm": ("front", 0.01, 0.0), "front_shift_2cm": ("front", 0.02, 0.0),
         "front_turn_1deg": ("front", 0.0, 1.0), "front_turn_2deg": ("front", 0.0, 2.0),
         "wrist_shift_1cm": ("wrist", 0.01, 0.0), "wrist_shift_2cm": ("wrist", 0.02, 0.0)}
CONDITIONS = ("nominal", "light_0.6", "light_1.3", "radius_20", "radius_22", "radius_28", "radius_30",
              "cube_40mm", "ball_15mm", "ball_30mm", "jaw", *MOVES)
VISIBLE = 0.5
TICKS_2S = 60


def random_move(rng, shift: float, turn_deg: float, camera: str) -> dict:
    """A shift in a random direction (in the image plane for the wrist camera) or a turn about a
    random axis, of the given size."""
    d = rng.normal(size=3)
    if camera == "wrist":
        d[2] = 0.0
    d /= np.linalg.norm(d)
    return {"shift": d * shift} if shift else {"turn": d * np.deg2rad(turn_deg)}


def scenes(twin: Twin, n: int, seed: int):
    """(label, MjData): n - n // 5 placements, then n // 5 held frames of expert episodes."""
    held = (s for s in episode_frames(twin, 40, 2) if s[0] == "episode/held")
    yield from itertools.islice(placements(twin, n - n // 5, seed), n - n // 5)
    yield from itertools.islice(held, n // 5)


def jaw_scene(twin: Twin, kin: Kinematics, cam_pos: np.ndarray, rng) -> None:
    """The open gripper 5-12 cm in front of the orange, on its line of sight to the front camera."""
    d = twin.physics.data
    orange = d.xpos[twin.model.body("orange").id].copy()
    toward = (cam_pos - orange) / np.linalg.norm(cam_pos - orange)
    q = kin.solve(orange + toward * rng.uniform(0.05, 0.12), twin.task.start_q, iters=60)
    q[5] = rng.uniform(0.3, 1.5)
    d.qpos[twin.physics.qpos_ids] = q
    mujoco.mj_forward(twin.model, d)


def setup(cams: tuple[PerturbedCameras, ...], twin: Twin, condition: str, data, rng) -> np.ndarray | None:
    """Applies the condition to the scene and every one of `cams`; returns a look-alike's centre
    (None: no look-alike)."""
    for c in cams:
        c.reset_perturbations()
    oq = twin.model.joint("orange").qposadr[0]
    if condition.startswith("light_"):
        for c in cams:
            c.set_light(float(condition.split("_")[1]))
    elif condition.startswith("radius_"):
        r = int(condition.split("_")[1]) / 1000
        for c in cams:
            c.set_orange_radius(r)
        data.qpos[oq + 2] += r - twin.task.scene.orange_radius  # still resting on its plane
        mujoco.mj_forward(twin.model, data)
    elif condition in MOVES:
        camera, shift, turn = MOVES[condition]
        move = random_move(rng, shift, turn, camera)
        for c in cams:
            c.move_camera(camera, **move)
    elif condition in ("cube_40mm", "ball_15mm", "ball_30mm"):
        i = ("cube_40mm", "ball_15mm", "ball_30mm").index(condition)
        size = LOOKALIKES[i][1]
        orange = data.qpos[oq : oq + 3]
        for _ in range(100):  # on the table in the workspace, clear of the orange and the basket
            xy = rng.uniform([0.12, -0.18], [0.32, 0.12])
            if np.linalg.norm(xy - orange[:2]) > 0.07 and np.linalg.norm(xy - [0.2, 0.17]) > 0.1:
                break
        centre, yaw = np.array([*xy, size]), float(rng.uniform(0, np.pi))
        for c in cams:
            c.place_lookalike(i, centre, yaw)
        return centre
    return None


def scene_rows(args) -> dict:
    twin = Twin()
    kin = Kinematics(twin.model)
    cams = PerturbedCameras(width=640, height=480, lookalikes=LOOKALIKES)
    truth = PerturbedCameras(width=320, height=240, lookalikes=LOOKALIKES)  # visibility: ground truth only
    both = OrangeEstimator(twin_perception_config(cams))
    front_only = OrangeEstimator(twin_perception_config(PerturbedCameras(("front",), 640, 480)))
    units = twin.units
    out = {}
    front_pos = cams.calibration("front").pose.translation
    for condition in args.conditions:
        rng = np.random.default_rng(7)
        rows = []
        for label, data in scenes(twin, args.placements, 0):
            if condition == "jaw" and not label.startswith("episode"):
                jaw_scene(twin, kin, front_pos, rng)
            if condition.startswith("radius_") and label.startswith("episode"):
                continue  # held frames simulate the nominal orange
            look = setup((cams, truth), twin, condition, data, rng)
            images = cams.render(data)
            joints = units.from_radians(data.qpos[twin.physics.qpos_ids])
            truth.set_state(data)
            fracs = []
            for cam in ("front", "wrist"):
                seen, alone = truth.orange_pixels(cam)
                fracs.append(seen / alone if alone else 0.0)
            orange = data.xpos[twin.model.body("orange").id].copy()
            held = twin.task.is_grasped(twin.physics) if label.startswith("episode") else False
            for name, est, fr in (("both", both, max(fracs)), ("front_only", front_only, fracs[0])):
                e = est.estimate(images if name == "both" else {"front": images["front"]}, joints)
                err = np.linalg.norm(e.xyz - orange) * 1e3
                wrong = look is not None and e.known and np.linalg.norm(e.xyz - look) < np.linalg.norm(e.xyz - orange)
                rows.append((name, label, fr, e.known, err, wrong, e.held and not held))
        out[condition] = {name: summarize([r for r in rows if r[0] == name]) for name in ("both", "front_only")}
        print(condition, json.dumps(out[condition]), flush=True)
    cams.close(), truth.close()
    return out


def summarize(rows) -> dict:
    vis = np.array([r[2] for r in rows])
    known = np.array([r[3] for r in rows])
    err = np.array([r[4] for r in rows])
    visible, absent = vis >= VISIBLE, vis == 0
    ok = visible & known
    return {"scenes": len(rows), "visible": int(visible.sum()),
            "detect_rate": round(float(known[visible].mean()), 4) if visible.any() else None,
            "median_err_mm": round(float(np.median(err[ok])), 2) if ok.any() else None,
            "p95_err_mm": round(float(np.percentile(err[ok], 95)), 2) if ok.any() else None,
            "over_20mm": int((err[ok] > 20).sum()), "false_detections": int(known[absent].sum()),
            "absent": int(absent.sum()), "wrong_object": int(sum(r[5] for r in rows)),
            "false_held": int(sum(r[6] for r in rows))}


def sequences(args) -> dict:
    """Ticks until CalibrationMonitor fires, per moved-camera run; fires on unmoved cameras."""
    twin = Twin()
    runner = Runner(twin)
    cams = PerturbedCameras(width=320, height=240)
    est = OrangeEstimator(twin_perception_config(cams))
    monitor = CalibrationMonitor(est.config)
    logs = {}

    def run(seed: int, ticks: int) -> int | None:
        if seed not in logs:
            logs[seed] = runner.run(seed, "expert", record=True).log.arrays()
        log = logs[seed]
        monitor.reset()
        for t in range(min(ticks, len(log["sim_state"]))):
            if monitor.update(est.estimate(cams.render(log["sim_state"][t]), log["state"][t])):
                return t
        return None

    out = {}
    rng = np.random.default_rng(11)
    for condition, (camera, shift, turn) in MOVES.items():
        fired = []
        for k in range(args.runs):
            cams.reset_perturbations()
            cams.move_camera(camera, **random_move(rng, shift, turn, camera))
            fired.append(run(3000 + k, TICKS_2S))
        ticks = [t for t in fired if t is not None]
        out[condition] = {"runs": args.runs, "noticed_within_2s": round(len(ticks) / args.runs, 3),
                          "median_ticks": float(np.median(ticks)) if ticks else None}
        print(condition, json.dumps(out[condition]), flush=True)
    cams.reset_perturbations()
    total, false_alarms, seed = 0, 0, 3000
    while total < args.ticks:
        false_alarms += run(seed, args.ticks - total) is not None
        total += min(len(logs[seed]["sim_state"]), args.ticks - total)
        seed += 1
    out["unmoved"] = {"ticks": total, "episodes": seed - 3000, "false_alarms": false_alarms}
    print("unmoved", json.dumps(out["unmoved"]), flush=True)
    cams.close()
    return out


def continuity(args) -> dict:
    """The estimator alone vs `OrangeTracker` over whole expert episodes (320x240, every tick): no
    look-alike, and a ball of the orange's size and colour on the table from the start or set down
    at tick 30. Per tick: known, wrong object (nearer the ball than the orange), error."""
    twin = Twin()
    runner = Runner(twin)
    cams = PerturbedCameras(width=320, height=240, lookalikes=(("sphere", twin.task.scene.orange_radius),))
    est = OrangeEstimator(twin_perception_config(cams))
    tracker = OrangeTracker(est)
    rng = np.random.default_rng(13)
    out = {}
    for condition, appears in (("none", None), ("ball_from_start", 0), ("ball_at_tick_30", 30)):
        rows = {"alone": [], "tracked": []}
        for k in range(args.continuity_runs):
            log = runner.run(5000 + k, "expert", record=True).log.arrays()
            orange0 = log["env_state"][0, :3]
            while True:  # on the table in the workspace, clear of the orange and the basket
                xy = rng.uniform([0.12, -0.18], [0.32, 0.12])
                if np.linalg.norm(xy - orange0[:2]) > 0.07 and np.linalg.norm(xy - [0.2, 0.17]) > 0.1:
                    break
            ball = np.array([*xy, twin.task.scene.orange_radius])
            cams.reset_perturbations()
            tracker.reset()
            for t in range(len(log["sim_state"])):
                if appears is not None and t == appears:
                    cams.place_lookalike(0, ball)
                images = cams.render(log["sim_state"][t])
                orange = log["env_state"][t, :3]
                for name, e in (("alone", est.estimate(images, log["state"][t])),
                                ("tracked", tracker.estimate(images, log["state"][t]))):
                    err = float(np.linalg.norm(e.xyz - orange)) * 1e3 if e.known else np.nan
                    wrong = appears is not None and t >= appears and e.known and np.linalg.norm(e.xyz - ball) < np.linalg.norm(e.xyz - orange)
                    rows[name].append((e.known, wrong, err))
        out[condition] = {}
        for name, r in rows.items():
            known = np.array([x[0] for x in r])
            err = np.array([x[2] for x in r])
            ok = err[known]
            out[condition][name] = {"ticks": len(r), "known_rate": round(float(known.mean()), 4),
                                    "wrong_object": int(sum(x[1] for x in r)),
                                    "median_err_mm": round(float(np.median(ok)), 2) if ok.size else None,
                                    "over_20mm": int((ok > 20).sum())}
        print("continuity", condition, json.dumps(out[condition]), flush=True)
    cams.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--placements", type=int, default=100)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--skip-scenes", action="store_true")
    ap.add_argument("--skip-sequences", action="store_true")
    ap.add_argument("--continuity-runs", type=int, default=50, help="expert episodes per continuity condition (0: none)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="scene conditions, comma-separated")
    args = ap.parse_args()
    args.conditions = [c for c in args.conditions.split(",") if c]
    if unknown := sorted(set(args.conditions) - set(CONDITIONS)):
        ap.error(f"unknown condition(s) {', '.join(unknown)}; known: {', '.join(CONDITIONS)}")
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    seq = {"unmoved": {"false_alarms": None, "ticks": 0}} if args.skip_sequences else sequences(args)
    rows = {} if args.skip_scenes else scene_rows(args)
    cont = continuity(args) if args.continuity_runs else {}
    summary = {"conditions": {c: {k: v["both"][k] for k in ("detect_rate", "median_err_mm", "p95_err_mm", "over_20mm",
                                                              "false_detections", "wrong_object", "false_held")}
                              for c, v in rows.items()},
               "noticed_within_2s": {c: v["noticed_within_2s"] for c, v in seq.items() if c in MOVES},
               "unmoved_false_alarms": seq["unmoved"]["false_alarms"], "unmoved_ticks": seq["unmoved"]["ticks"],
               "continuity": {c: {n: v[n]["wrong_object"] for n in v} for c, v in cont.items()},
               "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
