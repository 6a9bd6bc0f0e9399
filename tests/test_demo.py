"""The README's main job (`make demo` runs scripts/demo.sh) on the shipped sample, end to end, at
its QUICK size (every step, about half the episodes and steps: CI's 30 minutes)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(1500)  # the whole learned pipeline at its QUICK size
def test_demo_script_runs_on_the_shipped_sample(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "HF_HUB_OFFLINE": "1", "QUICK": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    subprocess.run(["bash", str(ROOT / "scripts" / "demo.sh")], cwd=ROOT, env=env, check=True,
                   stdout=subprocess.DEVNULL, timeout=1200)
    import json

    labels = pl.read_parquet(tmp_path / "source_labels.parquet")
    assert labels.height > 100 and set(labels["label"].unique()) == {-1, 0, 1}
    contract = json.loads((tmp_path / "h5" / "h5.json").read_text())["contract"]
    # the learned path: a trained FRR, labels from the policy that is governed, per-row thresholds
    assert contract["residual"]["source"].startswith("frr:") and not contract["residual"]["stand_in"]
    assert contract["collection"] == {"mode": "frr_mod", "alpha": "learned", "round": 0}
    assert set(json.loads((tmp_path / "thresholds.json").read_text())["rows"]) == {"h1_only", "h5_only", "h1_h5", "cerevla"}
    assert list((tmp_path / "runs").glob("*.mcap")) and list((tmp_path / "runs").glob("*.summary.json"))
    for name in ("episodes.parquet", "report.md", "success.png", "recovery_harm.png"):
        assert (tmp_path / "eval" / name).is_file(), name
    report = (tmp_path / "eval" / "report.md").read_text()
    assert "The governor against FRR (mod)" in report and "STAND-IN for FRR" not in report
