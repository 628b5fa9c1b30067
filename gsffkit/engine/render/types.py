"""The renderer's typed records: settings, camera, output. A leaf module that every backend
imports; the math they implement is written out in :mod:`gsffkit.engine.render.api`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

Backend = Literal["auto", "torch", "cpu", "gsplat"]


@dataclass(frozen=True)
class RenderSettings:
    """Rasterization constants; defaults follow the 3DGS/gsplat rasterizers."""

    backend: Backend = "auto"
    """auto: gsplat on CUDA, cpu (compiled) on CPU, torch otherwise."""
    tile_size: int = 16
    """Tile edge in pixels (3DGS/gsplat: 16)."""
    near: float = 0.01
    """Near plane in metres (gsplat near_plane 0.01)."""
    far: float = 100.0
    """Far plane in metres."""
    eps2d: float = 0.3
    """Screen-space dilation added to the 2D covariance (gsplat eps2d 0.3)."""
    sigma_extent: float = 3.0
    """Cut-off radius in standard deviations (3DGS: 3 sigma)."""
    alpha_min: float = 1.0 / 255.0
    """Contributions below this alpha are skipped (3DGS)."""
    alpha_max: float = 0.99
    """Alpha clamp (3DGS)."""
    t_min: float = 1e-4
    """Stop compositing a pixel once transmittance would fall below this (3DGS)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB added with the final transmittance."""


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
