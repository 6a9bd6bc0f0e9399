"""`cerevla-data collect`: run the SO-101 twin and record LeRobot v3.0 datasets (needs the `deploy` extra)."""

from cerevla_data.collect.collect import SIDECAR, collect

__all__ = ["SIDECAR", "collect"]
