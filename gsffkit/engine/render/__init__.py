"""Differentiable isotropic-Gaussian renderer: one API, backends torch / cpu / gsplat."""

from gsffkit.engine.render.api import (
    Camera,
    RenderOutput,
    RenderSettings,
    per_gaussian_is_free,
    render,
    select_backend,
    surface_depth,
)

__all__ = ["Camera", "RenderOutput", "RenderSettings", "per_gaussian_is_free", "render", "select_backend",
           "surface_depth"]
