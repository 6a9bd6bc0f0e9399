"""Perception: camera calibrations and the orange estimator (same function on twin, arm and datasets)."""
