"""`cerevla-eval tune`: choose each governed row's thresholds among its candidates in closed loop.

`cerevla-models choose-thresholds` gives, per Table II row, the anchors' best point at BR >=
min_br and the best points at a few stricter floors. Local BR / HR need not rank them as whole
episodes do, so this runs every candidate on tune seeds (disjoint from every other stage) beside
`frr_mod`, the same residual and alpha without a veto, and keeps per row the candidate with the
highest paired Net against it (ties: the earlier candidate, the anchors' own choice first). The
file it writes (`--out DIR`: DIR/thresholds.json, with DIR/episodes.parquet) is the input with
each row's choice, every candidate's closed-loop figures and the tune seeds, which a later
evaluation refuses to overlap.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import polars as pl

from cerevla_data.atomic import write_json, write_parquet
from cerevla_data.errors import InputError
from cerevla_data.seeds import ranges, show
from cerevla_deploy.evaluation.evaluate import (PARTIAL, EvaluateConfig, _modes, _refuse_trained_on, evaluate,
                                                finished_episodes, prepare, run_key)
from cerevla_deploy.evaluation.report import GOVERNOR_REFERENCE
from cerevla_models.consequence.governor import GovernorConfig
from cerevla_models.consequence.thresholds import GOVERNED_ROWS
from cerevla_models.metrics import paired_test

CANDIDATE = "#"  # `cerevla#2`: candidate 2 of the cerevla row, run as mode cerevla


def candidates(doc: dict, rows: list[str], path) -> dict[str, list[dict]]:
    """Each row's candidates from a `choose-thresholds --out` file."""
    found = (doc.get("rows") or {}) if isinstance(doc, dict) else {}
    missing = [r for r in rows if not (found.get(r) or {}).get("candidates")]
    if missing:
        raise InputError(path, f"no candidates for {', '.join(missing)}: write it with `cerevla-models choose-thresholds "
                               "--rows ...` (this file predates per-row thresholds)")
    return {r: found[r]["candidates"] for r in rows}


def handle(args: TuneConfig) -> dict:
    if args.governor.thresholds is None:
        raise InputError(None, "tune chooses among the candidates of --governor.thresholds FILE (`cerevla-models "
                               "choose-thresholds`)")
    thresholds = Path(args.governor.thresholds)
    rows = _modes(args.modes)
    if any(r not in GOVERNED_ROWS for r in rows):
        raise InputError(None, f"--modes: tune takes governed rows only ({', '.join(GOVERNED_ROWS)}), got {args.modes}")
    try:
        doc = json.loads(thresholds.read_text())
    except (OSError, ValueError) as err:
        raise InputError(thresholds, f"not a readable thresholds file ({type(err).__name__})") from None
    cands = candidates(doc, rows, thresholds)
    prep = prepare(args, [GOVERNOR_REFERENCE, *rows])
    variants = {f"{r}{CANDIDATE}{i}": GovernorConfig(**c["governor"]) for r in rows for i, c in enumerate(cands[r])}
    cfg = replace(prep.cfg, rows=variants)
    modes = [GOVERNOR_REFERENCE, *variants]
    seeds = args.seed_list()
    _refuse_trained_on(seeds, cfg, prep.contract, prep.thresholds, None)
    args.out.mkdir(parents=True, exist_ok=True)
    partial = args.out / PARTIAL
    done = finished_episodes(partial, run_key(cfg, modes)) if args.resume and partial.is_file() else None
    episodes = evaluate(cfg, modes, seeds, args.workers, partial, done, args.executor, args.address)
    write_parquet(episodes.to_arrow(), args.out / "episodes.parquet")
    partial.unlink(missing_ok=True)

    ref = episodes.filter(pl.col("mode") == GOVERNOR_REFERENCE)
    chosen = {}
    for r in rows:
        tests = []
        for i, c in enumerate(cands[r]):
            ep = episodes.filter(pl.col("mode") == f"{r}{CANDIDATE}{i}")
            t = paired_test(ref, ep, GOVERNOR_REFERENCE)
            c["closed_loop"] = {"net": t.net, "n01": t.n01, "n10": t.n10, "mcnemar_p": t.mcnemar_p,
                                "success": float(ep["success"].mean()), "vetoes_per_tick": float(ep["vetoes"].sum() /
                                                                                                 ep["ticks"].sum())}
            tests.append(t.net)
        best = max(range(len(tests)), key=lambda i: (tests[i], -i))  # ties: the earlier candidate
        doc["rows"][r]["governor"] = cands[r][best]["governor"]
        doc["rows"][r]["metrics"] = cands[r][best]["metrics"]  # the anchors' figures of the one chosen
        doc["rows"][r]["selected_by"] = (f"closed loop: the highest paired Net vs {GOVERNOR_REFERENCE} over seeds "
                                         f"{show(seeds)} among {len(tests)} candidate(s)")
        chosen[r] = {"candidate": best, "net": tests[best], "nets": tests, "governor": cands[r][best]["governor"]}
    if "cerevla" in chosen:
        doc["governor"] = chosen["cerevla"]["governor"]
        doc["metrics"] = cands["cerevla"][chosen["cerevla"]["candidate"]]["metrics"]
    doc["tune"] = {"seeds": ranges(seeds), "episodes": len(seeds), "reference": GOVERNOR_REFERENCE,
                   "reference_success": float(ref["success"].mean()), "perception": cfg.perception,
                   "residual": cfg.residual, "h5": cfg.h5, "h1": cfg.h1}
    write_json(doc, args.out / "thresholds.json")
    summary = {"out": str(args.out / "thresholds.json"), "episodes": str(args.out / "episodes.parquet"),
               "seeds": [min(seeds), max(seeds)], "rows": chosen,
               "reference_success": doc["tune"]["reference_success"]}
    if not args.json:
        for r, c in chosen.items():
            print(f"{r}: candidate {c['candidate']} (Net vs {GOVERNOR_REFERENCE} {c['net']:+.1f}; all {c['nets']}) "
                  f"-> {c['governor']}")
    return summary


@dataclass(kw_only=True)
class TuneConfig(EvaluateConfig):
    modes: str = ",".join(GOVERNED_ROWS)  # the governed rows to tune (frr_mod runs beside them)


CONFIG = TuneConfig
