"""Perception on the twin: the orange estimator's accuracy and cost, rendering speed, calibration.

    python benchmarks/bench_perception.py [--placements 500 --episodes 20 --stride 3] [--samples 0 --table-grid 0.05] [--json]

- Accuracy: >= 500 random placements (orange anywhere in the task's spawn region or in the
  basket; arm at its start posture, at random postures, or hovering 4-20 cm above the orange,
  which occludes it) plus whole expert episodes (approach, grasp, carry, release), rendered from
  the recorded sim_state (every `--stride`-th frame). Images 640x480, the twin's true calibration.
  "Visible" (ground truth from MuJoCo's segmentation rendering, at 320x240): at least half of the
  orange's silhouette shows in some camera; "absent": no orange pixel in any camera.
- Side by side, the same frames through a plain front-camera table-plane estimator (centroid ray
  onto z = radius; what one writes first), to show what the basket plane and the held test buy.
- Estimator ms per camera frame and per two-camera tick at 640x480 and 320x240, one thread.
- Render fps per camera, 320x240 and 640x480, decimated vs the full 322k-triangle meshes: wall
  clock and per CPU-second of this process (llvmpipe's threads included; robust to a loaded
  machine). And both cameras per tick at 320x240, wall ms (per camera) and CPU ms, today's
  render beside the one before (MuJoCo's default 4-sample multisampling, the table drawn as the
  physics scene's 1 cm grid) and multisampling off alone, alternately. For one core run it as
  `LP_NUM_THREADS=0 taskset -c 0 python ...` (llvmpipe then rasterizes in the calling thread).
  `--samples` / `--table-grid` set the accuracy cameras' looks (today's by default).
- Calibration: intrinsics + pose recovered from rendered ChArUco views (3 seeds) vs the truth.
- The held orange's offset from the grasp site (what `PerceptionConfig.held_offset` holds).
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

from cerevla_data.perception.board import BoardConfig, calibrate, detect
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.twin import basket_goal, twin_perception_config
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.render import RenderModelConfig, TwinCameras
from cerevla_data.sim.render.cameras import CAMERAS, BoardCameras
from cerevla_data.sim.twin import Twin

VISIBLE_FRACTION = 0.5


def placements(twin: Twin, n: int, seed: int):
    """(label, MjData) random scenes: orange on the table or in the basket, arm posed three ways."""
    rng = np.random.default_rng(seed)
    task, m = twin.task, twin.model
    kin = Kinematics(m)
    oq = m.joint("orange").qposadr[0]
    goal = basket_goal(task.scene)
    rng_lo, rng_hi = kin.range[:, 0], kin.range[:, 1]
    for i in range(n):
        twin.reset(int(rng.integers(1 << 30)))
        d = twin.physics.data
        in_basket = rng.uniform() < 0.25
        if in_basket:
            half = task.scene.basket_inner_half - task.scene.orange_radius
            xyz = np.array([*(goal[:2] + rng.uniform(-half, half, 2)), goal[2]])
        else:
            xyz = np.array([*rng.uniform(task.spawn_low, task.spawn_high), task.scene.orange_radius])
        kind = ("start", "random", "above")[i % 3]
        q = task.start_q.copy()
        if kind == "random":
            q = rng.uniform(0.6 * rng_lo, 0.6 * rng_hi)
        elif kind == "above":
            q = kin.solve(xyz + [0, 0, rng.uniform(0.04, 0.20)], task.start_q, iters=60)
        q[5] = rng.uniform(0.3, 1.5)  # gripper open
        d.qpos[twin.physics.qpos_ids] = q
        absent = i % 10 == 9  # no orange in any view: what the estimator must not invent
        d.qpos[oq : oq + 3] = [xyz[0], xyz[1], -0.2] if absent else xyz  # absent: under the table
        mujoco.mj_forward(m, d)
        where = "absent" if absent else "basket" if in_basket else "table"
        yield f"{where}/{kind}", d


def episode_frames(twin: Twin, episodes: int, stride: int):
    runner = Runner(twin)
    for seed in range(episodes):
        log = runner.run(1000 + seed, "expert", record=True).log.arrays()
        for state in log["sim_state"][::stride]:
            twin.physics.set_state(state)
            held = twin.task.is_grasped(twin.physics)
            yield ("episode/held" if held else "episode/free"), twin.physics.data


def plain_front(est: OrangeEstimator, image: np.ndarray) -> np.ndarray:
    """The baseline: the front blob's centroid ray onto the table plane z = radius, nothing else."""
    calib = est.config.cameras["front"]
    blobs = est._blobs(image, calib)
    if not blobs:
        return np.full(3, np.nan)
    blob = blobs[0]
    ray = calib.pose.rotation @ calib.rays(blob.centre)[0]
    c = calib.pose.translation
    return c + (est.config.orange_radius - c[2]) / ray[2] * ray


def accuracy(args) -> dict:
    twin = Twin()
    looks = {"samples": args.samples, "model_cfg": RenderModelConfig(table_grid_m=args.table_grid)}
    cams = TwinCameras(width=640, height=480, **looks)
    truth_cams = TwinCameras(width=320, height=240, **looks)
    est = OrangeEstimator(twin_perception_config(cams))
    small = OrangeEstimator(twin_perception_config(truth_cams))  # the same scenes at 320x240
    units = twin.units
    rows, small_err = [], []
    for label, data in itertools.chain(placements(twin, args.placements, 0), episode_frames(twin, args.episodes, args.stride)):
        images = cams.render(data)
        joints = units.from_radians(data.qpos[twin.physics.qpos_ids])
        e = est.estimate(images, joints)
        e_small = small.estimate(truth_cams.render(data), joints)
        fractions = []
        for cam in ("front", "wrist"):
            seen, alone = truth_cams.orange_pixels(cam)
            fractions.append(seen / alone if alone else 0.0)
        orange = data.xpos[twin.model.body("orange").id].copy()
        base = plain_front(est, images["front"])
        rows.append((label, max(fractions), fractions[0], e.known, np.linalg.norm(e.xyz - orange) * 1e3,
                     np.linalg.norm(base - orange) * 1e3))
        small_err.append(np.linalg.norm(e_small.xyz - orange) * 1e3)
    cams.close(), truth_cams.close()
    out = summarize(rows)
    vis = np.array([r[1] for r in rows]) >= VISIBLE_FRACTION
    err = np.array(small_err)[vis]
    out["at_320x240"] = {"detect_rate": round(float(np.isfinite(err).mean()), 4),
                         "median_err_mm": round(float(np.nanmedian(err)), 2),
                         "p95_err_mm": round(float(np.nanpercentile(err, 95)), 2)}
    return out


def summarize(rows) -> dict:
    labels = np.array([r[0] for r in rows])
    vis = np.array([r[1] for r in rows])
    known = np.array([r[3] for r in rows])
    err = np.array([r[4] for r in rows])
    base = np.array([r[5] for r in rows])
    visible, absent = vis >= VISIBLE_FRACTION, vis == 0
    ok = visible & known
    out = {
        "frames": len(rows), "visible_frames": int(visible.sum()), "absent_frames": int(absent.sum()),
        "partial_frames": int((~visible & ~absent).sum()),
        "detect_rate": round(float(known[visible].mean()), 4),
        "false_detections": int(known[absent].sum()),
        "median_err_mm": round(float(np.median(err[ok])), 2), "p95_err_mm": round(float(np.percentile(err[ok], 95)), 2),
        "partial_detect_rate": round(float(known[~visible & ~absent].mean()), 4) if (~visible & ~absent).any() else None,
    }
    bok = visible & np.isfinite(base)
    out["baseline_front_plane"] = {"detect_rate": round(float(np.isfinite(base[visible]).mean()), 4),
                                   "median_err_mm": round(float(np.median(base[bok])), 2),
                                   "p95_err_mm": round(float(np.percentile(base[bok], 95)), 2)}
    out["by_kind"] = {}
    for kind in sorted(set(labels)):
        sel = ok & (labels == kind)
        v = visible & (labels == kind)
        out["by_kind"][kind] = {"frames": int((labels == kind).sum()), "visible": int(v.sum()),
                                "detect_rate": round(float(known[v].mean()), 4) if v.any() else None,
                                "median_err_mm": round(float(np.median(err[sel])), 2) if sel.any() else None,
                                "p95_err_mm": round(float(np.percentile(err[sel], 95)), 2) if sel.any() else None}
    return out


def estimator_ms(repeats: int = 20, frames: int = 22) -> dict:
    """CPU ms per estimate over `frames` ticks spread through an expert episode (approach, grasp,
    carry, release: every path of the estimator), at both image sizes; one thread."""
    twin = Twin()
    states = Runner(twin).run(1000, "expert", record=True).log.arrays()["sim_state"]
    states = states[:: max(1, len(states) // frames)][:frames]
    out = {}
    for w, h in ((640, 480), (320, 240)):
        cams = TwinCameras(width=w, height=h)
        est = OrangeEstimator(twin_perception_config(cams))
        front_only = OrangeEstimator(twin_perception_config(TwinCameras(("front",), w, h)))
        ticks = []
        for state in states:
            twin.physics.set_state(state)
            mujoco.mj_forward(twin.model, twin.physics.data)
            ticks.append((cams.render(twin.physics.data), twin.observe().joints))
        for name, e, front in (("tick", est, False), ("frame", front_only, True)):
            inputs = [({"front": im["front"]} if front else im, j) for im, j in ticks]
            for im, j in inputs:
                e.estimate(im, j)
            t, c = time.perf_counter(), time.process_time()
            for _ in range(repeats):
                for im, j in inputs:
                    e.estimate(im, j)
            n = repeats * len(inputs)
            out[f"{name}_{w}x{h}"] = round((time.perf_counter() - t) / n * 1e3, 3)
            out[f"{name}_{w}x{h}_cpu"] = round((time.process_time() - c) / n * 1e3, 3)
        cams.close()
    return out


def render_fps(frames: int = 40, full_frames: int = 6) -> dict:
    twin = Twin()
    log = Runner(twin).run(0, "expert", record=True).log.arrays()["sim_state"]
    out = {}
    for decimate, n in ((True, frames), (False, full_frames)):
        for w, h in ((320, 240), (640, 480)):
            for cam in ("front", "wrist"):
                cams = TwinCameras((cam,), w, h, model_cfg=RenderModelConfig(decimate=decimate))
                cams.render(log[0])
                t, c = time.perf_counter(), time.process_time()
                for k in range(n):
                    cams.render(log[(k * 7) % len(log)])
                key = f"{'decimated' if decimate else 'full'}_{cam}_{w}x{h}"
                out[key] = round(n / (time.perf_counter() - t), 1)
                out[f"{key}_cpu"] = round(n / (time.process_time() - c), 1)  # per CPU-second: robust to load
                cams.close()
    # Both cameras per tick at the twin's size, today's render beside the earlier ones,
    # alternating so that the machine's load falls on all alike: MuJoCo's default 4-sample
    # multisampling and the physics scene's 1 cm table grid (before), then each lever alone.
    variants = {"before": (4, 0.01), "samples0": (0, 0.01), "now": (0, RenderModelConfig().table_grid_m)}
    cams = {k: TwinCameras(width=320, height=240, samples=s, model_cfg=RenderModelConfig(table_grid_m=g))
            for k, (s, g) in variants.items()}
    wall = {k: {cam: [] for cam in CAMERAS} for k in cams}
    cpu = {k: [] for k in cams}
    for c in cams.values():
        c.render(log[0])
    for k in range(frames * 3):
        for name, c in cams.items():
            c.set_state(log[(k * 7) % len(log)])
            t0 = time.process_time()
            for cam in CAMERAS:
                t = time.perf_counter()
                c.renderer.update_scene(c.data, camera=cam)
                c.renderer.render()
                wall[name][cam].append((time.perf_counter() - t) * 1e3)
            cpu[name].append((time.process_time() - t0) * 1e3)
    for name, c in cams.items():
        suffix = "" if name == "now" else f"_{name}"
        per_cam = {cam: float(np.median(v)) for cam, v in wall[name].items()}
        out[f"render_ms_per_tick_320x240{suffix}"] = round(sum(per_cam.values()), 2)
        out[f"render_cpu_ms_per_tick_320x240{suffix}"] = round(float(np.median(cpu[name])), 2)
        out[f"render_fps_320x240{suffix}"] = {cam: round(1e3 / v, 1) for cam, v in per_cam.items()}
        c.close()
    out["triangles_decimated"] = int(TwinCameras(("front",), 16, 16).model.mesh_facenum.sum())
    out["triangles_full"] = int(TwinCameras(("front",), 16, 16, model_cfg=RenderModelConfig(decimate=False)).model.mesh_facenum.sum())
    return out


def calibration_error(seeds=(0, 1, 2), views: int = 12) -> dict:
    board = BoardConfig(origin=[0.14, 0.12], z=0.001)
    cams = BoardCameras(("front",), board=board)
    twin = Twin()
    twin.reset(0)
    cams.set_state(twin.physics.data)
    oq = cams.model.joint("orange").qposadr[0]
    cams.data.qpos[oq : oq + 3] = [-0.5, 0.0, 0.025]  # out of the way
    truth = cams.calibration("front")
    pos, rot, fx = [], [], []
    for seed in seeds:
        found = []
        for i, pose in enumerate(cams.tilted_poses(views, seed)):
            cams.place_board(pose)
            v = detect(board, cams.render()["front"], str(i))
            if v is not None:
                found.append(v)
        cams.place_board(board.pose_in_base())
        calib, _ = calibrate(board, found, detect(board, cams.render()["front"], "pose"), (640, 480))
        pos.append(np.linalg.norm(calib.pose.translation - truth.pose.translation) * 1e3)
        r = calib.pose.rotation.T @ truth.pose.rotation
        rot.append(np.rad2deg(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
        fx.append(abs(calib.K[0, 0] - truth.K[0, 0]) / truth.K[0, 0] * 100)
    cams.close()
    return {"position_err_mm_max": round(max(pos), 2), "rotation_err_deg_max": round(max(rot), 3),
            "focal_err_pct_max": round(max(fx), 3), "seeds": len(seeds), "views_per_seed": views}


def held_offset(episodes: int = 12) -> dict:
    twin = Twin()
    m = twin.model
    gb, ob, gs = m.body("gripper").id, m.body("orange").id, m.site("grasp").id
    offs = []
    runner = Runner(twin)
    for seed in range(episodes):
        for state in runner.run(seed, "expert", record=True).log.arrays()["sim_state"]:
            twin.physics.set_state(state)
            d = twin.physics.data
            if twin.task.is_grasped(twin.physics):
                r = d.xmat[gb].reshape(3, 3)
                offs.append(r.T @ (d.xpos[ob] - d.site_xpos[gs]))
    offs = np.array(offs)
    return {"ticks": len(offs), "mean_m": offs.mean(0).round(4).tolist(),
            "residual_median_mm": round(float(np.median(np.linalg.norm(offs - offs.mean(0), axis=1)) * 1e3), 2)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--placements", type=int, default=500)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--stride", type=int, default=3)
    ap.add_argument("--samples", type=int, default=TwinCameras.samples,
                    help="the accuracy cameras' multisampling (MuJoCo's offsamples)")
    ap.add_argument("--table-grid", type=float, default=RenderModelConfig.table_grid_m,
                    help="the accuracy cameras' table grid, m (RenderModelConfig.table_grid_m)")
    ap.add_argument("--json", action="store_true", help="(the JSON line is always printed last)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    acc = accuracy(args)
    print("accuracy:", json.dumps(acc))
    ms = estimator_ms()
    print("estimator ms:", json.dumps(ms))
    fps = render_fps()
    print("render fps per camera:", json.dumps(fps))
    print(f"decimated / full at 320x240 (front): {fps['decimated_front_320x240'] / fps['full_front_320x240']:.1f}x")
    cal = calibration_error()
    print("calibration:", json.dumps(cal))
    held = held_offset()
    print("held offset:", json.dumps(held))
    summary = {"median_err_mm": acc["median_err_mm"], "p95_err_mm": acc["p95_err_mm"], "detect_rate": acc["detect_rate"],
               "false_detections": acc["false_detections"], "ms_per_frame": ms["frame_640x480"],
               "ms_per_tick_two_cameras": ms["tick_640x480"],
               "ms_per_tick_two_cameras_320x240": ms["tick_320x240_cpu"], "render_fps_320x240": fps["decimated_front_320x240"],
               "render_fps_320x240_wrist": fps["decimated_wrist_320x240"],
               "render_ms_per_tick_320x240": fps["render_ms_per_tick_320x240"],
               "render_ms_per_tick_320x240_before": fps["render_ms_per_tick_320x240_before"],
               "render_ms_per_tick_320x240_samples0": fps["render_ms_per_tick_320x240_samples0"],
               "render_cpu_ms_per_tick_320x240": fps["render_cpu_ms_per_tick_320x240"],
               "render_cpu_ms_per_tick_320x240_before": fps["render_cpu_ms_per_tick_320x240_before"],
               "samples": args.samples, "table_grid_m": args.table_grid,
               "calib_position_err_mm": cal["position_err_mm_max"], "calib_rotation_err_deg": cal["rotation_err_deg_max"],
               "frames": acc["frames"], "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
