"""`cerevla-models fit-h5 labels.parquet --out DIR`: grouped CV report, then fit on all rows -> DIR/h5.json
(anchors without the orange in view are left out: the governor vetoes there whatever H5 says)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import GroupKFold
from tqdm import tqdm

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_models.h5.artifact import save_h5
from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights
from cerevla_models.h5.contract import contract_from_labels
from cerevla_models.h5.labels import Labels, read_labels, require_both_classes
from cerevla_models.metrics import local_decision_metrics

def cross_validate(labels: Labels, folds: int, alpha: float, tau_k: float) -> dict:
    """Out-of-fold H5 margins, episodes never split across folds; metrics pooled over folds."""
    active = labels.label != 0
    table, X, y = labels.table.filter(pl.Series(active)), labels.features[active], labels.label[active]
    groups = table.get_column("episode_index").to_numpy()
    n_splits = min(folds, np.unique(groups).size)
    if n_splits < 2:
        raise InputError(labels.path, "grouped CV needs non-neutral anchors from 2+ episodes (or --folds 0)")
    margin = np.empty(y.size)
    splits = GroupKFold(n_splits=n_splits).split(X, y, groups)
    for i, (train, test) in enumerate(tqdm(splits, total=n_splits, desc="fit-h5 cv", disable=None)):
        if np.unique(y[train]).size < 2:
            raise InputError(labels.path, f"CV fold {i}: training episodes hold one class only; use fewer --folds")
        weights = h5_sample_weights(table[train])  # renormalized on the training episodes
        margin[test] = H5Classifier(alpha=alpha).fit(X[train], y[train], weights).decision_function(X[test])
    report = local_decision_metrics(y, margin < tau_k).as_dict()
    return {"folds": n_splits, "tau_k": tau_k, "roc_auc": float(roc_auc_score(y, margin)), **report}


@dataclass(kw_only=True)
class FitH5Config(CommandConfig):
    labels: Path  # labels.parquet from `cerevla-data label`
    out: Path  # output folder; writes h5.json
    folds: int = 5  # GroupKFold folds by episode, capped by #episodes; 0 skips CV
    alpha: float = 1.0  # ridge penalty lambda on standardized weights
    tau_k: float = 0.0  # veto threshold on the margin for the CV report

    POSITIONAL = ("labels",)


CONFIG = FitH5Config


def handle(args) -> dict:
    if args.folds < 0 or args.folds == 1:
        raise InputError(None, f"--folds must be 0 (no CV) or at least 2, got {args.folds}")
    every = read_labels(args.labels)
    labels = every.with_evidence()
    if not labels.label.size:
        raise InputError(every.path, "no anchor has the orange in view (the perceived features are null on every row)")
    require_both_classes(labels)
    cv = cross_validate(labels, args.folds, args.alpha, args.tau_k) if args.folds else None
    model = H5Classifier(alpha=args.alpha).fit(labels.features, labels.label, h5_sample_weights(labels.table))
    y = labels.label
    training = {
        "source": labels.path.name,
        "rows": int(y.size),
        "no_evidence": int(every.label.size - y.size),  # anchors without the orange in view: left out
        "fitted_rows": int((y != 0).sum()),
        "episodes": labels.table.filter(pl.col("label") != 0).get_column("episode_index").n_unique(),
        "beneficial": int((y == 1).sum()),
        "harmful": int((y == -1).sum()),
        "neutral": int((y == 0).sum()),
        "sample_weights": "inverse per-episode count x balanced class frequency, unit mean",
    }
    out = save_h5(model, Path(args.out) / "h5.json", cv=cv, training=training, contract=contract_from_labels(labels.path))
    if not args.json:
        print(f"wrote {out}: fitted on {training['fitted_rows']} rows ({training['beneficial']} beneficial, "
              f"{training['harmful']} harmful; {training['neutral']} neutral left out) from {training['episodes']} episodes"
              + (f"; {training['no_evidence']} anchors without the orange in view left out (vetoed online)"
                 if training["no_evidence"] else ""))
        if cv:
            print(f"grouped {cv['folds']}-fold CV by episode at tau_K = {cv['tau_k']}: BR {cv['br']:.3f}, HR {cv['hr']:.3f}, "
                  f"veto precision {cv['veto_precision']:.3f}, ROC AUC {cv['roc_auc']:.3f}")
    return {"out": str(out), "alpha": args.alpha, "cv": cv, **training}

