"""`cerevla-models choose-thresholds labels.parquet --h5 DIR/h5.json --min_br 0.9`: pick (tau1, tauK, delta).

Use labelled anchors held out from H5 fitting. q1 is the table's h1_score, ||dr_CF|| comes from
log_cf_relation_norm, and qK is the H5 artifact's margin on the table's features.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

from cerevla_data.atomic import write_json
from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.tables import FEATURE_NAMES
from cerevla_models.cli.fit_h5 import read_labels, require_both_classes
from cerevla_models.contract import contract_from_labels, disjoint
from cerevla_models.h5_artifact import H5Scorer
from cerevla_models.thresholds import choose_thresholds


def handle(args: argparse.Namespace) -> dict:
    if not 0.0 <= args.min_br <= 1.0:
        raise InputError(None, f"--min_br must lie in [0, 1], got {args.min_br}")
    if args.grid < 2:
        raise InputError(None, f"--grid must be at least 2, got {args.grid}")
    labels = read_labels(args.labels)
    require_both_classes(labels)
    scorer = H5Scorer.load(args.h5)
    disjoint(labels.path, ("fitted the H5 artifact", scorer.meta.get("contract")))
    column = {name: labels.features[:, i] for i, name in enumerate(FEATURE_NAMES)}
    choice = choose_thresholds(
        labels.label,
        column["h1_score"],
        scorer.score(labels.features),
        column["log_cf_relation_norm"],
        min_br=args.min_br,
        points=args.grid,
        d_min=args.d_min,
    )
    summary = {
        "governor": asdict(choice.config),
        "metrics": choice.metrics.as_dict(),
        "min_br": args.min_br,
        "candidates": choice.candidates,
        "labels": labels.path.name,
        "h5": Path(args.h5).name,
        "anchors": contract_from_labels(labels.path),  # so an evaluation can refuse these anchors
    }
    if args.out:
        write_json(summary, args.out)
        summary["out"] = str(args.out)
    if not args.json:
        m = summary["metrics"]
        print(f"thresholds {summary['governor']} -> BR {m['br']}, HR {m['hr']}, veto precision {m['veto_precision']}")
    return summary


def register(sub: argparse._SubParsersAction) -> None:
    help_ = "choose governor thresholds on held-out labelled anchors"
    p = sub.add_parser("choose-thresholds", help=help_, description=__doc__)
    p.add_argument("labels", type=Path, help="held-out labels.parquet")
    p.add_argument("--h5", type=Path, required=True, help="h5.json written by `cerevla-models fit-h5`")
    p.add_argument("--min_br", type=float, default=0.9, help="keep at least this fraction of beneficial anchors")
    p.add_argument("--grid", type=int, default=21, help="quantile grid points per threshold")
    p.add_argument("--d_min", type=float, default=0.0, help="d_t threshold on ||a_S - a_N||_2, passed through")
    p.add_argument("--out", type=Path, help="write the choice as JSON (its 'governor' section is a GovernorConfig)")
    add_common(p)
    p.set_defaults(func=handle)
