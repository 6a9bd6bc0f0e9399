"""CereVLA deploy: the governed control loop on SO-101 or the MuJoCo twin, MCAP run logs, evaluation."""
