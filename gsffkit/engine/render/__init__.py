"""Differentiable isotropic-Gaussian renderer: one API, backends torch / cpu / gsplat."""

from gsffkit.engine.render.api import Camera, RenderOutput, RenderSettings, render

__all__ = ["Camera", "RenderOutput", "RenderSettings", "render"]
