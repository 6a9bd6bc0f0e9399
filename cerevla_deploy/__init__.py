"""CereVLA deploy: the governed control loop on SO-101 or the MuJoCo twin, MCAP run logs, evaluation."""

import cerevla_data  # noqa: F401  (it picks the GL backend before anything here imports mujoco)
