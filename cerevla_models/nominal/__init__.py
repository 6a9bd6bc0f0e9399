"""Frozen nominal policies for the twin: any LeRobot policy folder as a `ChunkPolicy`, and ACT training."""

from cerevla_models.nominal.lerobot_policy import LeRobotChunkPolicy

__all__ = ["LeRobotChunkPolicy"]
