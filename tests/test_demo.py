"""The README's main job (`make demo` runs scripts/demo.sh) on the shipped sample, end to end."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_demo_script_runs_on_the_shipped_sample(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "HF_HUB_OFFLINE": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    subprocess.run(["bash", str(ROOT / "scripts" / "demo.sh")], cwd=ROOT, env=env, check=True,
                   stdout=subprocess.DEVNULL, timeout=600)
    labels = pl.read_parquet(tmp_path / "labels.parquet")
    assert labels.height > 1000 and set(labels["label"].unique()) == {-1, 0, 1}
    assert (tmp_path / "h5" / "h5.json").is_file()
    assert list((tmp_path / "runs").glob("*.mcap")) and list((tmp_path / "runs").glob("*.summary.json"))
    for name in ("episodes.parquet", "report.md", "success.png", "recovery_harm.png"):
        assert (tmp_path / "eval" / name).is_file(), name
