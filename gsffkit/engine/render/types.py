"""The renderer's typed records: settings, camera, output. A leaf module that every backend
imports; the math they implement is written out in :mod:`gsffkit.engine.render.api`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

from gsffkit.config import bounded, check_fields

Backend = Literal["auto", "torch", "cpu", "gsplat"]


@dataclass(frozen=True)
class RenderSettings:
    """Rasterization constants; defaults follow the 3DGS/gsplat rasterizers."""

    backend: Backend = "auto"
    """auto: gsplat on CUDA, cpu (compiled) on CPU, torch otherwise."""
    tile_size: int = bounded(16, ge=1)
    """Tile edge in pixels (3DGS/gsplat: 16)."""
    near: float = bounded(0.01, gt=0)
    """Near plane in metres (gsplat near_plane 0.01)."""
    far: float = bounded(100.0, gt=0)
    """Far plane in metres."""
    eps2d: float = bounded(0.3, ge=0)
    """Screen-space dilation added to the 2D covariance (gsplat eps2d 0.3)."""
    sigma_extent: float = bounded(3.0, gt=0)
    """Cut-off radius in standard deviations (3DGS: 3 sigma)."""
    alpha_min: float = bounded(1.0 / 255.0, ge=0, le=1)
    """Contributions below this alpha are skipped (3DGS)."""
    alpha_max: float = bounded(0.99, gt=0, le=1)
    """Alpha clamp (3DGS)."""
    t_min: float = bounded(1e-4, ge=0, lt=1)
    """Stop compositing a pixel once transmittance would fall below this (3DGS)."""
    background: tuple[float, float, float] = bounded((0.0, 0.0, 0.0), ge=0, le=1)
    """RGB added with the final transmittance."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with a world_to_cam pose ([4, 4] tensor; its device/dtype are used)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_cam: torch.Tensor

    @classmethod
    def from_intrinsics(cls, intrinsics, world_to_cam: torch.Tensor) -> "Camera":
        return cls(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy,
                   intrinsics.width, intrinsics.height, world_to_cam)


def surface_depth(depth: torch.Tensor, alpha: torch.Tensor, alpha_min: float = 0.0,
                  eps: float = 1e-6) -> torch.Tensor:
    """The depth of the surface a pixel shows: the rendered (alpha-weighted) ``depth`` divided
    by ``alpha`` (clamped at ``eps``), 0 where alpha < ``alpha_min`` (> 0 only). Dtype and
    device follow the inputs."""
    d = depth / alpha.clamp_min(eps)
    return torch.where(alpha >= alpha_min, d, torch.zeros_like(d)) if alpha_min > 0 else d


@dataclass
class RenderOutput:
    """What every backend returns. Images are [H, W, C] (channels last)."""

    rgb: torch.Tensor  # [H, W, 3], differentiable
    depth: torch.Tensor  # [H, W] sum of z * alpha * T, differentiable
    alpha: torch.Tensor  # [H, W] accumulated opacity 1 - T, differentiable
    features: torch.Tensor | None  # [H, W, F] when render_features, grads reach features only
    # Per-Gaussian outputs (no grad); None when render(..., per_gaussian=False).
    visible: torch.Tensor | None  # [N] bool, T before the Gaussian > 0.5 at some pixel
    touched: torch.Tensor | None  # [N] int32, pixels where the Gaussian was blended
    radii: torch.Tensor | None  # [N] int32 screen radius in pixels, 0 if culled
    stats: dict = field(default_factory=dict)  # backend name, pairs evaluated, timings
