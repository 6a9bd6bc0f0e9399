"""`cerevla-models choose-thresholds labels.parquet --h5 DIR/h5.json --min_br 0.9`: pick (tau1, tauK, delta).

Use labelled anchors held out from H5 fitting. q1 is the table's h1_score, ||dr_CF|| comes from
log_cf_relation_norm, and qK is the H5 artifact's margin on the table's features. Every governed
row of Table II (`--rows`, default all: h1_only, h5_only, h1_h5, cerevla) gets its own choice
over the terms it applies, with the candidates at stricter BR floors beside it ("rows" in the
file); the "governor" section is the full governor's (else the first row's), what
`cerevla-deploy run` reads.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from cerevla_data.atomic import write_json
from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.runtime.modes import MODES
from cerevla_data.tables import FEATURE_NAMES
from cerevla_models.consequence.thresholds import GOVERNED_ROWS, choose_thresholds
from cerevla_models.h5.artifact import H5Scorer
from cerevla_models.h5.contract import contract_from_labels, disjoint
from cerevla_models.h5.labels import read_labels, require_both_classes


@dataclass(kw_only=True)
class ChooseThresholdsConfig(CommandConfig):
    labels: Path  # held-out labels.parquet
    h5: Path  # h5.json written by `cerevla-models fit-h5`
    min_br: float = 0.9  # keep at least this fraction of beneficial anchors
    grid: int = 21  # quantile grid points per threshold
    d_min: float = 0.0  # d_t threshold on ||a_S - a_N||_2, passed through
    rows: str = ",".join(GOVERNED_ROWS)  # the governed modes to choose thresholds for, each over its own eq:veto terms
    out: Path | None = None  # write the choice as JSON (its 'governor' section is a GovernorConfig)

    POSITIONAL = ("labels",)


CONFIG = ChooseThresholdsConfig


def handle(args) -> dict:
    if not 0.0 <= args.min_br <= 1.0:
        raise InputError(None, f"--min_br must lie in [0, 1], got {args.min_br}")
    if args.grid < 2:
        raise InputError(None, f"--grid must be at least 2, got {args.grid}")
    labels = read_labels(args.labels)
    require_both_classes(labels)
    scorer = H5Scorer.load(args.h5)
    disjoint(labels.path, ("fitted the H5 artifact", scorer.meta.get("contract")))
    row_names = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = [r for r in row_names if r not in GOVERNED_ROWS]
    if unknown or not row_names:
        raise InputError(None, f"--rows: governed modes from {', '.join(GOVERNED_ROWS)}; got {args.rows!r}")
    column = {name: labels.features[:, i] for i, name in enumerate(FEATURE_NAMES)}
    qK = scorer.score(labels.features)
    rows = {}
    for name in row_names:
        choice = choose_thresholds(labels.label, column["h1_score"], qK, column["log_cf_relation_norm"],
                                   min_br=args.min_br, points=args.grid, d_min=args.d_min, gates=MODES[name].gates,
                                   episode=labels.table.get_column("episode_index").to_numpy())
        rows[name] = {"gates": list(MODES[name].gates), "governor": asdict(choice.config),
                      "metrics": choice.metrics.as_dict(), "selected_by": "anchors (best HR at BR >= min_br)",
                      "candidates": [{"governor": asdict(c.config), "metrics": c.metrics.as_dict(),
                                      "br_floor": c.br_floor} for c in choice.alternatives]}
    main = rows.get("cerevla", rows[row_names[0]])  # the full governor's, else the one row chosen
    summary = {
        "governor": main["governor"],
        "metrics": main["metrics"],
        "min_br": args.min_br,
        "candidates": choice.candidates,
        "rows": rows,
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

