"""Run logs: one MCAP file per run (JSON messages with JSON schemas, opens in Foxglove), plus a
short summary JSON next to it.

The control loop never waits on the log. `RunLog.tick(record)` puts the tick's record on a
bounded queue (`put_nowait`; a full queue drops the record and counts it); a background thread
encodes it as JSON and writes it to the MCAP file. The file is written as `NAME.mcap.part` and
renamed to `NAME.mcap` when the log closes, so a complete `NAME.mcap` is a finished run (a
killed run leaves the `.part`, which `mcap recover` reads).

Topics:
- `/cerevla/tick`: one message per control tick (observation, a_N, a_S, a_G, a_exec, veto, q1,
  qK, cf_norm, reason, alpha, plan_age, safety, timings);
- `/cerevla/run`: the run configuration (first message) and the summary (last message).
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from cerevla_data.atomic import write_json

TICK_TOPIC = "/cerevla/tick"
RUN_TOPIC = "/cerevla/run"

_VEC = {"type": ["array", "null"], "items": {"type": ["number", "null"]}}
_NUM = {"type": ["number", "null"]}

TICK_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "cerevla.Tick",
    "description": "One governed control tick. Joint vectors: 6 follower units (shoulder_pan..gripper).",
    "type": "object",
    "properties": {
        "frame_index": {"type": "integer"},
        "t": {"type": "number", "description": "seconds since the loop started (monotonic)"},
        "observation": {
            "type": "object",
            "properties": {"state": _VEC, "eef_pos": _VEC, "env_state": _VEC, "stage": {"type": ["integer", "null"]}},
        },
        "replanned": {"type": "boolean"},
        "plan_age": {"type": "integer"},
        "alpha": _NUM,
        "a_N": {**_VEC, "description": "nominal action (VLA chunk)"},
        "a_S": {**_VEC, "description": "residual-corrected action a_N + alpha * delta"},
        "a_G": {**_VEC, "description": "governed action (a_N if veto else a_S)"},
        "a_exec": {**_VEC, "description": "what was sent after the safety layer"},
        "veto": {"type": "boolean"},
        "q1": _NUM,
        "qK": _NUM,
        "cf_norm": _NUM,
        "reason": {"type": "string"},
        "notice": {"type": ["string", "null"], "description": "perception's notice (the object unknown, and why)"},
        "safety": {
            "type": "object",
            "properties": {"source": {"type": "string"}, "limit_clipped": {"type": "boolean"},
                           "step_clipped": {"type": "boolean"}},
        },
        "timings": {"type": "object", "additionalProperties": _NUM, "description": "milliseconds"},
    },
}

RUN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "cerevla.Run",
    "type": "object",
    "properties": {"kind": {"type": "string", "enum": ["config", "summary"]}, "data": {"type": "object"}},
}


def jsonable(x: Any) -> Any:
    """numpy / non-finite floats -> plain JSON (NaN and inf become null: valid JSON for Foxglove)."""
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "fc":
            return [v if math.isfinite(v) else None for v in x.astype(np.float64).tolist()]
        return x.tolist()
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


class RunLog:
    """Background MCAP writer fed by a bounded queue. `close()` flushes, finishes and renames."""

    _STOP = object()

    def __init__(self, path: str | Path, queue_size: int = 4096, metadata: dict[str, str] | None = None):
        from mcap.exceptions import UnsupportedCompressionError
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.part = self.path.with_name(self.path.name + ".part")
        self._stream = open(self.part, "wb")
        try:
            self._writer = Writer(self._stream)  # zstd chunks
        except UnsupportedCompressionError:  # no `zstandard` module: uncompressed chunks
            self._writer = Writer(self._stream, compression=CompressionType.NONE)
        self._writer.start(profile="", library="cerevla-deploy")
        w = self._writer
        tick_schema = w.register_schema("cerevla.Tick", "jsonschema", json.dumps(TICK_SCHEMA).encode())
        run_schema = w.register_schema("cerevla.Run", "jsonschema", json.dumps(RUN_SCHEMA).encode())
        self._tick_ch = w.register_channel(TICK_TOPIC, "json", tick_schema)
        self._run_ch = w.register_channel(RUN_TOPIC, "json", run_schema)
        if metadata:
            w.add_metadata("cerevla.run", {k: str(v) for k, v in metadata.items()})
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.enqueued = 0
        self.dropped = 0
        self.written = 0
        self.error: str | None = None
        self.closed = False
        self._seq = 0
        self._thread = threading.Thread(target=self._drain, name="cerevla-runlog", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------------- producer side
    def tick(self, record: dict[str, Any]) -> bool:
        """Never blocks: False (and counted in `dropped`) when the queue is full or the log closed."""
        if self.closed:
            self.dropped += 1
            return False
        try:
            self._queue.put_nowait((self._tick_ch, time.time_ns(), record))
        except queue.Full:
            self.dropped += 1
            return False
        self.enqueued += 1
        return True

    def run_message(self, kind: str, data: dict[str, Any]) -> None:
        """Config / summary message; these may wait briefly for room (they are not on a tick)."""
        if self.closed:
            return
        try:
            self._queue.put((self._run_ch, time.time_ns(), {"kind": kind, "data": data}), timeout=2.0)
        except queue.Full:
            self.dropped += 1

    # ----------------------------------------------------------------------- consumer side
    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._STOP:
                return
            if self.error is not None:
                continue  # keep draining so the producer never sees a stuck queue
            channel, stamp, record = item
            try:
                data = json.dumps(jsonable(record), separators=(",", ":"), allow_nan=False).encode()
                self._writer.add_message(channel, log_time=stamp, data=data, publish_time=stamp, sequence=self._seq)
                self._seq += 1
                self.written += channel == self._tick_ch
            except Exception as err:  # a broken disk must not take the control loop down
                self.error = f"{type(err).__name__}: {err}"

    def close(self, timeout: float = 10.0) -> bool:
        """Flush the queue, finish the MCAP file and rename it into place. Idempotent."""
        if self.closed:
            return self.error is None
        self.closed = True
        try:
            self._queue.put(self._STOP, timeout=timeout)
        except queue.Full:
            self.error = self.error or "log queue did not drain"
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.error = self.error or "log writer thread did not finish"
            return False
        try:
            self._writer.finish()
            self._stream.close()
            self.part.replace(self.path)
        except Exception as err:
            self.error = self.error or f"{type(err).__name__}: {err}"
        return self.error is None


def write_summary(summary: dict[str, Any], path: str | Path) -> Path:
    return write_json(jsonable(summary), path)


def read_ticks(path: str | Path) -> list[dict[str, Any]]:
    """All `/cerevla/tick` messages of an MCAP run log, decoded (tests, analysis)."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=[TICK_TOPIC]):
            out.append(json.loads(message.data))
    return out
