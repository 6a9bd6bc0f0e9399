"""Exported inference graphs (FRR, RSSM H1): tracing to ONNX, provenance, onnxruntime sessions.

A graph is written next to the checkpoint it was traced from and records the SHA-256 of that
checkpoint's files (weights, config, statistics); `check_source` says why a graph cannot stand
in for its checkpoint (missing, unreadable, traced from other files). Sessions run on one intra-op thread by
default: batch-1 graphs of a few hundred small kernels gain nothing from a second thread on a
machine where the control loop needs a core too (benchmarks/README.md).
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Sequence

import torch

from cerevla_data.atomic import atomic_path

OPSET = 18
SOURCE_KEY = "cerevla.source_sha256"


def source_digest(files: Sequence[Path]) -> str:
    """SHA-256 over the checkpoint files a graph bakes in (a missing file reads as empty)."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes() if Path(f).is_file() else b"")
        h.update(b"\0")
    return h.hexdigest()


def save_graph(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...], input_names: Sequence[str],
               output_names: Sequence[str], target: Path, digest: str) -> Path:
    """Trace `module` on `inputs` (static shapes) into `target`, atomically, with its provenance."""
    import onnx

    with atomic_path(target) as tmp, warnings.catch_warnings():
        # the TorchScript-based exporter: it traces these graphs in seconds and its graphs ran
        # as fast as the dynamo exporter's under onnxruntime (benchmarks/README.md)
        warnings.simplefilter("ignore", (DeprecationWarning, FutureWarning, UserWarning))
        with torch.no_grad():
            torch.onnx.export(module, inputs, str(tmp), input_names=list(input_names), output_names=list(output_names),
                              opset_version=OPSET, do_constant_folding=True, dynamo=False)
        graph = onnx.load(str(tmp))
        onnx.helper.set_model_props(graph, {SOURCE_KEY: digest})
        onnx.checker.check_model(graph)
        onnx.save(graph, str(tmp))
    return target


def check_source(graph: Path, files: Sequence[Path]) -> str | None:
    """None if `graph` was traced from the checkpoint `files` as they are now, else the problem."""
    if not graph.is_file():
        return "no exported graph"
    try:
        import onnx

        props = {p.key: p.value for p in onnx.load(str(graph), load_external_data=False).metadata_props}
    except ImportError:
        return "onnx is not installed (pip install -e .[models])"
    except Exception as err:  # onnx raises its own DecodeError types for a damaged file
        return f"unreadable graph ({type(err).__name__})"
    if props.get(SOURCE_KEY) != source_digest(files):
        return "the graph was exported from another checkpoint than the one beside it"
    return None


def session(graph: Path, threads: int = 1):
    """An onnxruntime CPU session with every graph optimisation, `threads` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(graph), opts, providers=["CPUExecutionProvider"])
