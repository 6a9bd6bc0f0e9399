"""Tables and plots of `cerevla-eval`, in the layout of the paper's Tables I and II.

Table I: success with a Wilson 95 % interval and paired R/H/Net against Base (same seeds), with
the exact McNemar p-value of each pairing.
The governor's own table: each governed mode against `frr_mod` (the same learned alpha without a
veto, so the difference is the governor's alone): R/H/Net, McNemar p and a paired bootstrap 95 %
interval of the Net.
Table II (the governed modes: the ablations h1_only, h5_only, h1_h5 and the full cerevla): local
BR/HR/veto precision on labelled anchors when given (BR / HR with episode-clustered intervals), and
steps, action D3, EEF jerk relative to frr_mod (native FRR when frr_mod did not run), plus the
evaluator's overhead per tick.
Row names are the mode registry's titles (`NAME@D` rows: the title with the delay).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl

from cerevla_data.atomic import atomic_path
from cerevla_data.errors import InputError
from cerevla_data.runtime.modes import MODES, get_mode
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_models.metrics import LocalMetrics, mcnemar_exact, paired_recovery_harm, paired_test, success_rate

REFERENCE, NATIVE, GOVERNED = "base", "frr", "cerevla"
GOVERNOR_REFERENCE = "frr_mod"  # the governed modes' own reference: the same residual and alpha, no veto


def native_reference(modes) -> str:
    """What the governed rows are measured against: frr_mod when it ran, else native FRR."""
    return GOVERNOR_REFERENCE if GOVERNOR_REFERENCE in modes else NATIVE


def reference_of(mode: str, modes) -> str | None:
    """A row's Table I reference: a delayed row (`NAME@D`) against `base@D`, the same delay with
    no compensation, where it ran (so the row shows what compensating the delay does, not what the
    delay costs); a row on its own schedule R against `base_rR` where that ran (VLA-Corrector at
    its original's open loop against the nominal at the same R); every other row, and one
    without its own base, against base."""
    try:
        m = get_mode(mode)
        delay, own_r = m.delay, m.replan_every
    except InputError:  # a name outside the registry (a hand-made table) has neither
        delay = own_r = None
    for own in ((f"{REFERENCE}@{delay}" if delay else None), (f"{REFERENCE}_r{own_r}" if own_r else None)):
        if own is not None and mode != own and own in modes:
            return own
    return REFERENCE if REFERENCE in modes and mode != REFERENCE else None


def paired_table(episodes: pl.DataFrame, modes: list[str]) -> pl.DataFrame:
    """One row per mode: n, success % and its Wilson interval, R/H/Net vs its reference
    (`reference_of`; null without one)."""
    rows = []
    for mode in modes:
        ep = episodes.filter(pl.col("mode") == mode)
        s = success_rate(ep.get_column("success").to_numpy())
        reference = reference_of(mode, modes)
        row = {"mode": mode, "n": s.n, "successes": s.successes,
               "success": 100 * s.rate, "low": 100 * s.low, "high": 100 * s.high, "reference": reference,
               "n01": None, "n10": None, "recovery": None, "harm": None, "net": None, "mcnemar_p": None}
        if reference is not None:
            p = paired_recovery_harm(episodes.filter(pl.col("mode") == reference), ep)
            row.update(n01=p.n01, n10=p.n10, recovery=p.recovery, harm=p.harm, net=p.net,
                       mcnemar_p=mcnemar_exact(p.n01, p.n10))
        rows.append(row)
    return pl.DataFrame(rows, schema_overrides={"reference": pl.String} | {k: pl.Int64 for k in ("n01", "n10")}
                        | {k: pl.Float64 for k in ("recovery", "harm", "net", "mcnemar_p")})


def governor_tests(episodes: pl.DataFrame, modes: list[str]) -> dict[str, dict]:
    """Each governed mode against frr_mod on the same seeds ({} without frr_mod); where base ran,
    also split by base's outcome (`by_base`): on the seeds base succeeds the governor can only
    undo FRR's harm, on the seeds it fails only give up FRR's recovery."""
    if GOVERNOR_REFERENCE not in modes:
        return {}
    ref = episodes.filter(pl.col("mode") == GOVERNOR_REFERENCE)
    tests = {m: paired_test(ref, episodes.filter(pl.col("mode") == m), GOVERNOR_REFERENCE).as_dict()
             for m in modes if m in MODES and MODES[m].governed}
    if REFERENCE in modes:
        base = episodes.filter(pl.col("mode") == REFERENCE).select("seed", pl.col("success").alias("base_success"))
        for m, t in tests.items():
            t["by_base"] = {}
            for side, outcome in (("succeeds", True), ("fails", False)):
                seeds = base.filter(pl.col("base_success") == outcome).select("seed")
                p = paired_recovery_harm(ref.join(seeds, on="seed"), episodes.filter(pl.col("mode") == m).join(seeds, on="seed"))
                t["by_base"][side] = {"n": p.n, "n01": p.n01, "n10": p.n10, "mcnemar_p": mcnemar_exact(p.n01, p.n10)}
    return tests


def source_agreement(stand_in: pl.DataFrame, rendered: pl.DataFrame) -> dict[str, dict]:
    """Per mode, the same seeds run under two perception sources (the error-model stand-in and the
    rendered estimator): each one's success %, the share of seeds whose outcome agreed, and the
    rendered run paired against the stand-in (McNemar p, bootstrap interval of the Net)."""
    out = {}
    for mode in rendered.get_column("mode").unique(maintain_order=True).to_list():
        a, b = (ep.filter(pl.col("mode") == mode) for ep in (stand_in, rendered))
        both = a.select("seed", pl.col("success").alias("a")).join(b.select("seed", pl.col("success").alias("b")), on="seed")
        if both.height == 0:
            continue
        out[mode] = {"n": both.height, "stand_in_success": 100 * both["a"].mean(), "rendered_success": 100 * both["b"].mean(),
                     "agreement": 100 * (both["a"] == both["b"]).mean(),
                     "rendered_vs_stand_in": paired_test(a.join(both.select("seed"), on="seed"), b, "stand_in").as_dict()}
    return out


def common_success(episodes: pl.DataFrame, modes: tuple[str, ...]) -> list[int]:
    """Seeds on which every mode of `modes` succeeded (the paper's common-success subset)."""
    ok = episodes.filter(pl.col("mode").is_in(modes) & pl.col("success"))
    counts = ok.group_by("seed").len()
    return sorted(counts.filter(pl.col("len") == len(modes)).get_column("seed").to_list())


def governed_row(episodes: pl.DataFrame, local: LocalMetrics | None, mode: str = GOVERNED,
                 reference: str = GOVERNOR_REFERENCE) -> dict | None:
    """Table II for a governed mode: percentages; steps and motion deltas relative to `reference`
    over the common-success subset of it and that mode (null without it or a common success)."""
    gov = episodes.filter(pl.col("mode") == mode)
    if gov.height == 0:
        return None
    native = episodes.filter(pl.col("mode") == reference)
    common = common_success(episodes, (reference, mode)) if native.height else []

    def delta(column: str) -> float | None:
        if not common:
            return None
        g, n = (ep.filter(pl.col("seed").is_in(common)).get_column(column).mean() for ep in (gov, native))
        return 100 * (g / n - 1)

    ticks = gov.get_column("ticks").sum()

    def pct(name: str) -> float | None:
        v = None if local is None else getattr(local, name)
        return None if v is None or not math.isfinite(v) else 100 * v

    return {
        "reference": reference,
        "common_success": len(common),
        "br": pct("br"), "br_low": pct("br_low"), "br_high": pct("br_high"),
        "hr": pct("hr"), "hr_low": pct("hr_low"), "hr_high": pct("hr_high"),
        "veto_precision": None if local is None else 100 * local.veto_precision,
        "steps_delta": delta("ticks"),
        "action_d3_delta": delta("action_d3"),
        "eef_jerk_delta": delta("eef_jerk"),
        "overhead_ms": float((gov["overhead_ms"] * gov["ticks"]).sum() / ticks),  # per tick, over all ticks
        "overhead_p50_ms": float(gov.get_column("overhead_p50_ms").median()),  # robust to preemption on a busy host
        "veto_rate": 100 * gov.get_column("vetoes").sum() / ticks,
    }


def title(mode: str) -> str:
    try:
        return get_mode(mode).title
    except InputError:
        return mode


def fmt(value: float | None, digits: int = 2, sign: bool = False) -> str:
    if value is None or not math.isfinite(value):
        return "--"
    return f"{value:+.{digits}f}" if sign else f"{value:.{digits}f}"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    align = ["---"] + ["---:"] * (len(header) - 1)
    return "\n".join("| " + " | ".join(r) + " |" for r in [header, align, *rows])


def rhn_cell(r: dict) -> str:
    """A paired row's R/H/Net cell ("--" without a reference)."""
    return "--" if r["net"] is None else f"{fmt(r['recovery'])}/{fmt(r['harm'])}/{fmt(r['net'], sign=True)}"


def table1_markdown(table: pl.DataFrame, task: str) -> str:
    own = any(r not in (None, REFERENCE) for r in table["reference"])  # a delayed row against its base@D
    rows = []
    for r in table.iter_rows(named=True):
        rhn = rhn_cell(r)
        success = f"{fmt(r['success'])} [{fmt(r['low'], 1)}, {fmt(r['high'], 1)}]"
        vs = [] if not own else ["--" if r["reference"] is None else title(r["reference"])]
        rows.append([title(r["mode"]), success, rhn, *vs, fmt_p(r["mcnemar_p"]), str(r["n"])])
    header = ["R/H/Net vs reference", "Reference"] if own else ["R/H/Net vs Base"]
    return markdown_table(["Method", f"{task} success (%) [95% CI]", *header, "McNemar p", "n"], rows)


def fmt_p(value: float | None) -> str:
    return "--" if value is None else f"{value:.3f}" if value >= 0.001 else f"{value:.1e}"


def governor_markdown(tests: dict[str, dict]) -> str:
    def split(t: dict, side: str) -> list[str]:
        b = t.get("by_base")
        return [] if b is None else [f"{b[side]['n01']}/{b[side]['n10']} of {b[side]['n']} ({fmt_p(b[side]['mcnemar_p'])})"]

    rows = [[title(m), f"{fmt(t['recovery'])}/{fmt(t['harm'])}/{fmt(t['net'], sign=True)}",
             f"[{fmt(t['net_low'], 1, sign=True)}, {fmt(t['net_high'], 1, sign=True)}]", fmt_p(t["mcnemar_p"]),
             f"{t['n01']}/{t['n10']}", str(t["n"]), *split(t, "succeeds"), *split(t, "fails")] for m, t in tests.items()]
    by_base = any("by_base" in t for t in tests.values())
    return markdown_table(["Governed mode", "R/H/Net vs FRR (mod)", "Net 95 % CI (paired bootstrap)", "McNemar p",
                      "recovered/harmed", "n", *(["where base succeeds: recovered/harmed (p)",
                                                  "where base fails: recovered/harmed (p)"] if by_base else [])], rows)


def table2_markdown(row: dict, evaluator: str, more: list[tuple[str, dict]] = ()) -> str:
    """Table II: `row` of the evaluator named `evaluator`, after the (name, row) pairs of `more`
    (the ablation rows, in the paper's order before the full governor)."""
    def cells(r: dict) -> list[str]:
        out = [f"{fmt(r[k])} [{fmt(r[k + '_low'], 1)}, {fmt(r[k + '_high'], 1)}]" if r[k + "_low"] is not None
               else fmt(r[k]) for k in ("br", "hr")] + [fmt(r["veto_precision"])]
        return out + [fmt(r[k], sign=True) for k in ("steps_delta", "action_d3_delta", "eef_jerk_delta")] + [
            fmt(r["overhead_ms"], 3)]

    header = ["Evaluator", "BR (%)", "HR (%)", "Veto Prec. (%)", "Steps Δ (%)", "Action D3 Δ (%)",
              "EEF Pos. Jerk Δ (%)", "Eval. Overhead (ms)"]
    rows = [[name, *cells(r)] for name, r in more] + ([[evaluator, *cells(row)]] if row is not None else [])
    return markdown_table(header, rows)


MOTION = ("ticks", "span_s", "command_jerk", "accel_rms")  # Table III, over successful trials


def motion_table(episodes: pl.DataFrame, modes: list[str]) -> pl.DataFrame:
    """Table III: success and, over each mode's successful episodes, mean and sample std of steps,
    span, the command-jerk proxy and the acceleration RMS."""
    stats = []
    for c in MOTION:
        stats += [pl.col(c).filter(pl.col("success")).mean().alias(f"{c}_mean"),
                  pl.col(c).filter(pl.col("success")).std().alias(f"{c}_std")]
    table = episodes.group_by("mode").agg(pl.col("success").mean().alias("success"), pl.len().alias("n"), *stats)
    order = {m: i for i, m in enumerate(modes)}
    return table.sort(pl.col("mode").replace_strict(order, return_dtype=pl.Int64))


def motion_units(libero: bool = False) -> tuple[str, str]:
    """(acceleration unit, caption) of Table III: the SO-101's arm joints, or LIBERO's EEF and OSC deltas."""
    if libero:
        return "m/s²", ("RMS third difference of the six OSC arm commands (position and rotation deltas, per "
                        "tick); acceleration RMS: time-weighted RMS of the measured EEF acceleration from positions "
                        "and timestamps.")
    return "rad/s²", ("RMS third difference of the five arm-joint commands (follower units per tick); acceleration "
                      "RMS: time-weighted RMS of the measured arm-joint acceleration from positions and timestamps.")


def table3_markdown(table: pl.DataFrame, unit: str) -> str:
    rows = []
    for r in table.iter_rows(named=True):
        cells = [f"{fmt(r[f'{c}_mean'], 3 if c != 'ticks' else 2)} ± {fmt(r[f'{c}_std'], 3 if c != 'ticks' else 2)}"
                 for c in MOTION]
        rows.append([title(r["mode"]), f"{fmt(100 * r['success'], 1)}%", *cells, str(r["n"])])
    header = ["Method", "Success", "Steps", "Span (s)", "Command Jerk Proxy", f"Acceleration RMS ({unit})", "n"]
    return markdown_table(header, rows)


def write_plots(table: pl.DataFrame, out: Path) -> list[Path]:
    """success.png and recovery_harm.png; [] when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    names = [title(m) for m in table["mode"]]
    written = []
    fig, ax = plt.subplots(figsize=(1.4 * len(names) + 2, 3.5))
    s, lo, hi = (table[c].to_numpy() for c in ("success", "low", "high"))
    # clipped at 0: at 100 % (0 %) success the Wilson bound equals the rate up to rounding
    ax.bar(names, s, yerr=[np.maximum(s - lo, 0.0), np.maximum(hi - s, 0.0)], capsize=4, color="tab:blue")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Success with Wilson 95 % interval")
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
    written.append(_save(fig, out / "success.png"))
    paired = table.filter(pl.col("net").is_not_null())
    if paired.height:
        fig, ax = plt.subplots(figsize=(1.4 * paired.height + 2, 3.5))
        x = range(paired.height)
        ax.bar([i - 0.2 for i in x], paired["recovery"], 0.4, label="Recovery R", color="tab:green")
        ax.bar([i + 0.2 for i in x], paired["harm"], 0.4, label="Harm H", color="tab:red")
        for i, r in enumerate(paired.iter_rows(named=True)):
            top = max(r["recovery"], r["harm"])
            ax.annotate(f"Net {r['net']:+.1f}", (i, top), xytext=(0, 3), textcoords="offset points", ha="center", fontsize=8)
        ax.set_xticks(list(x), [title(m) for m in paired["mode"]], rotation=20, ha="right")
        ax.margins(y=0.15)
        ax.set_ylabel("% of paired episodes")
        own = any(r != REFERENCE for r in paired["reference"])
        ax.set_title("Recovery / Harm vs Base (same seeds" + ("; delayed rows vs base at their delay)" if own else ")"))
        ax.legend()
        written.append(_save(fig, out / "recovery_harm.png"))
    return written


def _save(fig, target: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return target


def _rates(row: dict) -> dict:
    """A Table I row for JSON: success and its interval as fractions (0-1); R/H/Net in percent of
    paired episodes, as the paper reports them."""
    return {**row, **{k: row[k] / 100 for k in ("success", "low", "high")}}


def _headline(tests: dict[str, dict]) -> dict:
    """cerevla against frr_mod in the summary's top level: the one comparison the governor is for."""
    t = tests.get(GOVERNED)
    if t is None:
        return {}
    return {"net_diff": t["net"], "mcnemar_p": t["mcnemar_p"], "net_diff_ci": [t["net_low"], t["net_high"]]}


def write_report(out: Path, task: str, episodes: pl.DataFrame, modes: list[str], setup: list[str],
                 local: LocalMetrics | None, evaluator: str,
                 local_by_mode: dict[str, LocalMetrics] | None = None) -> dict:
    """report.md (+ plots) in `out`; returns the JSON-able summary. `local_by_mode` holds the
    local metrics of the ablation modes (Table II rows before the full governor)."""
    table = paired_table(episodes, modes)
    reference = native_reference(modes)
    gov = governed_row(episodes, local, reference=reference)
    tests = governor_tests(episodes, modes)
    local_by_mode = local_by_mode or {}
    ablations = {m: governed_row(episodes, local_by_mode.get(m), m, reference) for m in modes
                 if m != GOVERNED and m in MODES and MODES[m].governed}
    ablations = {m: r for m, r in ablations.items() if r is not None}
    motion = motion_table(episodes, modes)
    plots = write_plots(table, out)
    lines = ["# cerevla-eval report", "", *[f"- {s}" for s in setup], "",
             "## Table I: success and paired recovery-harm", "", table1_markdown(table, task), "",
             "Success in %, Wilson 95 % interval in brackets; R, H in % of paired episodes, Net in points; McNemar p: "
             "exact two-sided test of the discordant pairs."]
    if REFERENCE not in modes:
        lines.append("No `base` mode ran, so there is no paired R/H/Net.")
    if any(r is not None and r.startswith(f"{REFERENCE}@") for r in table["reference"]):
        lines.append("A delayed row (d > 0) is paired with the uncompensated base at the same delay, so its R/H/Net is "
                     "what its delay compensation does; Base (d = 0) is the first row.")
    if any(r is not None and r.startswith(f"{REFERENCE}_r") for r in table["reference"]):
        lines.append("A row on its own replanning schedule (R = 10) is paired with base at that R, so its R/H/Net is what "
                     "the method adds to that schedule.")
    if tests:
        lines += ["", "## The governor against FRR (mod)", "", governor_markdown(tests), "",
                  "The reference for a governed mode is `frr_mod`: the same residual and learned alpha with no veto, so "
                  "a difference is the governor's alone. Net 95 % CI: percentile bootstrap over paired seeds (10,000 "
                  "resamples, seeded); McNemar p: exact two-sided test of the discordant pairs. A p above 0.05 means "
                  "the difference is not distinguishable from noise at this N."]
        if any("by_base" in t for t in tests.values()):
            lines.append("Split by base's outcome on the same seed: where base succeeds, a recovery against FRR (mod) is FRR's "
                         "harm undone; where base fails, a harm is FRR's recovery given up (each side's own McNemar p).")
    more = [(title(m), r) for m, r in ablations.items()]
    if gov is not None or more:
        lines += ["", "## Table II: evaluator", "", table2_markdown(gov, f"CereVLA ({evaluator})" if more else evaluator,
                                                                   more), ""]
    if more:
        lines.append("Component rows: the same H5 and H1, each with the thresholds of its row, applying the eq:veto terms "
                     + "; ".join(f"{title(m)} d * {' * '.join(MODES[m].gates)}" for m in ablations)
                     + " (the full governor: d * h1 * h5 * cf). Vetoed ticks: "
                     + ", ".join(f"{title(m)} {fmt(r['veto_rate'])} %" for m, r in ablations.items()) + ".")
    if gov is not None:
        lines += [f"Steps, action D3 and EEF jerk: change of the episode mean relative to {title(reference)} over the "
                  f"common-success subset ({gov['common_success']} seeds where both succeeded); overhead: ms per "
                  f"tick of the evaluator (H1 + features + H5 + governor; mean, median episode median "
                  f"{fmt(gov['overhead_p50_ms'], 3)} ms). Vetoes on {fmt(gov['veto_rate'])} % of ticks."]
        if local is None:
            lines.append("BR / HR / veto precision omitted: they need labelled anchors (`--labels labels.parquet`).")
        else:
            lines.append(f"BR / HR / veto precision on {local.n_beneficial} beneficial and {local.n_harmful} harmful "
                         "labelled anchors (neutral excluded), BR / HR with episode-clustered bootstrap 95 % intervals.")
        if reference not in modes:
            lines.append("Neither `frr_mod` nor `frr` ran, so the relative columns are empty.")
    unit, caption = motion_units(is_libero_name(task))
    lines += ["", "## Table III: steps and motion over successful episodes", "", table3_markdown(motion, unit), "",
              f"Mean ± sample standard deviation over each mode's successful episodes. Command jerk proxy: {caption}"]
    lines += ["", "Plots: " + (", ".join(p.name for p in plots) if plots else "skipped (matplotlib is not installed)"), ""]
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text("\n".join(lines))
    return {"report": str(out / "report.md"), "plots": [str(p) for p in plots],
            "modes": {r.pop("mode"): _rates(r) for r in table.to_dicts()}, GOVERNED: gov, "ablations": ablations,
            "vs_frr_mod": tests, **_headline(tests),
            "motion": {r.pop("mode"): r for r in motion.to_dicts()}}
