"""Offscreen rendering of the twin's cameras (a separate render model; the physics is untouched)."""

from cerevla_data.sim.render.cameras import CAMERAS, TwinCameras, image_key
from cerevla_data.sim.render.model import RenderModelConfig, build_render_model

__all__ = ["CAMERAS", "RenderModelConfig", "TwinCameras", "build_render_model", "image_key"]
