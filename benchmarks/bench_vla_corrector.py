"""VLA-Corrector on its own evidence: how far OGG's guided replan moves the first action beside the
nominal's own per-tick motion, and how often the detector fires on undisturbed episodes.

    python benchmarks/bench_vla_corrector.py [--train-episodes 6 40] [--steps 2000] [--eta 1.0] [--replan-every 5]
        [--task libero_goal/open_the_middle_drawer_of_the_cabinet]   (LIBERO: in .venv-libero)

For each training size N, f is `cerevla-models train-dynamics` on N base twin episodes (seeds
900...; the tests fit it on 6 for 600 steps), the nominal replanning every `--replan-every` ticks
(5: the twin's; 10: the original's open loop, n_action_steps = k). On held-out base episodes (seeds 950-969, nothing
disturbs them but the nominal's own imperfection), open loop on the recorded ticks:
- E = 1 - cos(dz_hat, dz) wherever a 10-tick prediction falls due (median, share above the
  detector's noise floor 0.25), fed tick by tick to the original's threshold machine
  (`ErrorDetector`, published defaults): fires per 100 ticks, on the episodes the nominal
  succeeds in (every fire there is a false trigger) and on those it fails (a drop, a miss: a fire
  there may be a true one);
- every checkable tick gets OGG's target (predicted minus observed change) and its first action
  is guided as `vla_corrector_ogg` does (`DynamicsPredictor.guide`, 0.55 eta on f's standardized
  increment): per joint median / p90 of |shift|, beside the nominal's per-tick |a_t - a_{t-1}|.
With `--task` a LIBERO task (the original's own benchmark, OSC-delta actions): the episodes are
`cerevla-data collect --mode base` (`base_r10` at `--replan-every 10`) -> `convert`, training seeds
1000... (init states 0...), held out seeds 40-49 and 90-99 (init states 40-49, twice), 20 episodes.
A JSON line comes last; its `false_triggers_per_100` and `ogg_shift_median_units` (per joint) are
those of f on the most episodes.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.rollout.runner import Runner
from cerevla_data.seeds import ranges
from cerevla_data.runtime.vla_corrector import DetectorConfig, ErrorDetector, VLACorrectorConfig, consequence_error
from cerevla_data.sim.policies import NominalConfig, ScriptedNominal
from cerevla_data.sim.twin import Twin
from cerevla_data.tables_io import column_matrix
from cerevla_models.cli import main as models_main
from cerevla_models.dynamics import DynamicsPredictor
from cerevla_models.dynamics.training import prepare

HELD_OUT = range(950, 970)
LIBERO_HELD_OUT = [*range(40, 50), *range(90, 100)]


def libero_frames(task: str, seeds: list[int], replan_every: int, folder: Path) -> Path:
    """Base episodes of a LIBERO task through the commands a user runs; seeds as contiguous runs."""
    mode = {5: "base", 10: "base_r10"}[replan_every]
    tables = []
    for first, last in ranges(seeds):
        out = folder / f"collect_{first}"
        for cmd in (["collect", "--task", task, "--mode", mode, "--episodes", str(last - first + 1), "--seed", str(first),
                     "--out", str(out), "--workers", "2"], ["convert", str(out), "--out", f"{out}.parquet"]):
            subprocess.run(["cerevla-data", *cmd, "--json"], check=True, stdout=subprocess.DEVNULL)
        tables.append(f"{out}.parquet")
    merged = folder / f"frames_{seeds[0]}_{len(seeds)}.parquet"
    subprocess.run(["cerevla-data", "merge", *tables, "--out", str(merged), "--json"], check=True, stdout=subprocess.DEVNULL)
    return merged


def per_episode(path: Path) -> list[pl.DataFrame]:
    return pl.read_parquet(path).partition_by("episode_index", maintain_order=True)


def stats(x: np.ndarray) -> dict:
    return {"median": np.round(np.median(x, axis=0), 3).tolist(), "p90": np.round(np.percentile(x, 90, axis=0), 3).tolist()}


def evidence(f: DynamicsPredictor, episodes: list, eta: float) -> dict:
    """Per episode once: f's prediction at every checkable tick, its E fed to the threshold
    machine, and OGG's guided first action."""
    step = VLACorrectorConfig().guidance_effective * eta
    fires, ticks = {True: 0, False: 0}, {True: 0, False: 0}
    errors, shifts, per_tick = [], [], []
    for frames in episodes:
        ok = bool(frames.get_column("success").any())
        data = prepare(frames, f.model.cfg)
        detector = ErrorDetector(DetectorConfig())
        for z, a, c, dz in zip(data["z"], data["a"], data["c"], data["dz"]):
            predicted = f.predict(z, a, c)
            e = consequence_error(predicted, dz, f.scale)
            fires[ok] += detector.update(e)
            if not math.isnan(e):
                errors.append(e)
            shifts.append(f.guide(z, a, c, predicted - dz, step) - a)
        ticks[ok] += frames.height
        per_tick.append(np.abs(np.diff(column_matrix(frames.sort("frame_index"), "action"), axis=0)))
    n = {ok: sum(bool(e.get_column("success").any()) == ok for e in episodes) for ok in (True, False)}
    rate = {ok: f"{100 * fires[ok] / ticks[ok]:.2f} ({n[ok]} episodes)" if n[ok] else "-" for ok in (True, False)}
    errors, per_tick, shift = np.array(errors), np.concatenate(per_tick), np.abs(np.array(shifts))
    return {"E_median": round(float(np.median(errors)), 3),
            "E_above_floor": round(float(np.mean(errors > DetectorConfig().base_noise_floor)), 3),
            "fires_per_100_ticks_succeeded": rate[True], "fires_per_100_ticks_failed": rate[False],
            # every fire on an episode the nominal succeeds in is false (nothing disturbed it)
            "false_triggers_per_100": round(100 * fires[True] / ticks[True], 2) if n[True] else None,
            "nominal_per_tick": stats(per_tick), "ogg_shift": stats(shift),
            "shift_over_per_tick": round(float(np.median(shift) / np.median(per_tick)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train-episodes", type=int, nargs="+", default=[6, 40])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--replan-every", type=int, default=5)
    ap.add_argument("--eta", type=float, default=1.0)
    ap.add_argument("--task", default=None, help="a LIBERO task (default: the twin)")
    args = ap.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.task:
            held_out = per_episode(libero_frames(args.task, LIBERO_HELD_OUT, args.replan_every, Path(tmp)))
        else:
            twin = Twin()
            runner = Runner(twin, "noisy_expert", nominal=ScriptedNominal(twin, NominalConfig(replan_every=args.replan_every)))
            held_out = [frames_from_runs(twin, [s], "base", runner=runner) for s in HELD_OUT]
        for n in args.train_episodes:
            frames, folder = Path(tmp) / f"frames{n}.parquet", Path(tmp) / f"dynamics{n}"
            if args.task:
                frames = libero_frames(args.task, list(range(1000, 1000 + n)), args.replan_every, Path(tmp))
            else:
                frames_from_runs(twin, range(900, 900 + n), "base", runner=runner).write_parquet(frames)
            assert models_main(["train-dynamics", str(frames), "--out", str(folder), "--steps", str(args.steps), "--json"]) == 0
            out[f"train_{n}"] = row = evidence(DynamicsPredictor.load(folder), held_out, args.eta)
            print(f"f on {n} episodes: E median {row['E_median']}, {row['E_above_floor']:.0%} above the floor; fires / 100 "
                  f"ticks: {row['fires_per_100_ticks_succeeded']} succeeded, {row['fires_per_100_ticks_failed']} failed; "
                  f"OGG shift {row['ogg_shift']['median']} vs per tick {row['nominal_per_tick']['median']}", flush=True)
    last = out[f"train_{args.train_episodes[-1]}"]  # the figures: f on the most episodes
    held = LIBERO_HELD_OUT if args.task else list(HELD_OUT)
    print(json.dumps({"task": args.task or "so101_orange_basket", "held_out_seeds": ranges(held), "steps": args.steps, "eta": args.eta,
                      "replan_every": args.replan_every, "false_triggers_per_100": last["false_triggers_per_100"],
                      "ogg_shift_median_units": last["ogg_shift"]["median"], **out}))


if __name__ == "__main__":
    main()
