"""Shared fixtures."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def peer_models(tmp_path_factory) -> dict:
    """VLA-Corrector's dynamics model and FutureRTC's handoff predictor, fitted with the real
    commands (`train-dynamics`, `train-handoff`) on 6 nominal (base) twin episodes."""
    from cerevla_data.sim.frames import frames_from_runs
    from cerevla_data.sim.twin import Twin
    from cerevla_models.cli import main as models_main

    root = tmp_path_factory.mktemp("peer_models")
    frames = root / "base_frames.parquet"
    frames_from_runs(Twin(), range(900, 906), "base").write_parquet(frames)
    out = {"frames": frames, "dynamics": root / "dynamics", "handoff": root / "handoff", "steps": 600}
    for command in ("dynamics", "handoff"):
        assert models_main([f"train-{command}", str(frames), "--out", str(out[command]), "--steps", "600", "--json"]) == 0
    return out
