"""Chunked policies for the twin: a privileged expert and a scripted nominal "VLA" stand-in."""

from cerevla_data.sim.policies.base import CHUNK, ChunkPolicy
from cerevla_data.sim.policies.expert import Expert
from cerevla_data.sim.policies.nominal import NominalConfig, ScriptedNominal

__all__ = ["CHUNK", "ChunkPolicy", "Expert", "NominalConfig", "ScriptedNominal"]
