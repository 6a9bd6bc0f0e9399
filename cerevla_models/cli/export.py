"""`cerevla-models export DIR`: the checkpoint's inference path as ONNX graphs, next to it.

DIR is a `train-frr` folder (-> DIR/frr.onnx: the whole per-tick proposal) or a `train-rssm`
folder (-> DIR/rssm_tick.onnx, DIR/rssm_advance.onnx: the H1 provider's per-tick computation).
`FRRResidual.load(DIR)` and `RSSMH1.from_dir(DIR)` then run the graphs with onnxruntime on one
CPU thread (backend "auto"); a graph older than its checkpoint is not used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_models.pretrained import CONFIG_NAME, STATS_NAME, WEIGHTS_NAME, kind_of

EXPORTABLE = ("frr", "rssm")


def checkpoint_kind(path: Path) -> str:
    """"frr" or "rssm": the type its config records (folders written before it was recorded: RSSM
    is the one with normalization stats)."""
    if not path.is_dir():
        raise InputError(path, "no such checkpoint folder")
    if not (path / WEIGHTS_NAME).is_file() or not (path / CONFIG_NAME).is_file():
        raise InputError(path, f"not a checkpoint folder: needs {WEIGHTS_NAME} and {CONFIG_NAME}")
    kind = kind_of(path) or ("rssm" if (path / STATS_NAME).is_file() else "frr")
    if kind not in EXPORTABLE:
        raise InputError(path, f"a {kind} checkpoint; export takes {' or '.join(EXPORTABLE)} (the per-tick models)")
    return kind


@dataclass(kw_only=True)
class ExportConfig(CommandConfig):
    checkpoint: Path  # a train-frr or train-rssm output folder

    POSITIONAL = ("checkpoint",)


CONFIG = ExportConfig


def handle(args) -> dict:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as err:
        raise InputError(None, f"export needs onnx and onnxruntime (pip install -e .[models]): {err}") from None
    kind = checkpoint_kind(args.checkpoint)
    t0 = time.perf_counter()
    if kind == "frr":  # torch and onnx: only the folder's own kind
        from cerevla_models.frr.export import export
        from cerevla_models.frr.modeling_frr import FRRModel as load
    else:
        from cerevla_models.rssm.export import export
        from cerevla_models.rssm.modeling_rssm import RSSMModel as load
    load.from_pretrained(args.checkpoint)  # InputError naming the folder where it is unreadable
    written = export(args.checkpoint)
    graphs = [str(p) for p in (written if isinstance(written, list) else [written])]
    summary = {"checkpoint": str(args.checkpoint), "kind": kind, "graphs": graphs,
               "seconds": round(time.perf_counter() - t0, 2)}
    if not args.json:
        print(f"exported {kind.upper()} -> {', '.join(graphs)} in {summary['seconds']} s")
    return summary
