"""Input checks, rendering and the eq. 6 loss shared by both tracking solvers."""

from __future__ import annotations

import numpy as np
import torch

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.losses import tracking_loss
from gsffkit.engine.render.api import Camera, RenderOutput, RenderSettings, render, surface_depth
from gsffkit.engine.tracking.config import TrackingConfig
from gsffkit.errors import EngineError, where
from gsffkit.structures import Intrinsics


def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    return torch.from_numpy(np.array(x, copy=True))  # a copy: frames may be read-only arrays


def _check_inputs(rgb, depth, K: Intrinsics, gmap: GaussianMap, T0, frame, dev, dt):
    rgb_t = _as_tensor(rgb).to(device=dev, dtype=dt)
    depth_t = _as_tensor(depth).to(device=dev, dtype=dt)
    H, W = int(K.height), int(K.width)
    if tuple(rgb_t.shape) != (H, W, 3):
        raise EngineError(f"rgb has shape {tuple(rgb_t.shape)}, expected ({H}, {W}, 3) from the intrinsics"
                          + where(frame=frame, param="rgb"))
    if tuple(depth_t.shape) != (H, W):
        raise EngineError(f"depth has shape {tuple(depth_t.shape)}, expected ({H}, {W})" + where(frame=frame, param="depth"))
    if len(gmap) == 0:
        raise EngineError("cannot track against an empty map" + where(frame=frame, param="gmap"))
    T0 = torch.as_tensor(T0)
    if tuple(T0.shape) != (4, 4) or not bool(torch.isfinite(T0).all()):
        raise EngineError(f"init_world_to_cam must be a finite [4, 4] matrix, got shape {tuple(T0.shape)}"
                          + where(frame=frame, param="init_world_to_cam"))
    depth_t = torch.where(torch.isfinite(depth_t), depth_t, torch.zeros_like(depth_t))
    return rgb_t, depth_t, T0.detach().to(device=dev, dtype=dt)


def _render(gmap: GaussianMap, K: Intrinsics, T: torch.Tensor, settings: RenderSettings,
            pose_delta: torch.Tensor | None = None, per_gaussian: bool = True) -> RenderOutput:
    cam = Camera.from_intrinsics(K, T)
    return render(gmap.means.detach(), gmap.log_scales.detach(), gmap.opacity_logits.detach(),
                  gmap.colors.detach(), cam, pose_delta=pose_delta, render_features=False,
                  per_gaussian=per_gaussian, settings=settings)


def _with_per_gaussian(out: RenderOutput, gmap: GaussianMap, K: Intrinsics, T: torch.Tensor,
                       settings: RenderSettings) -> tuple[RenderOutput, int]:
    """``out`` with visible/touched/radii: as it is when it has them, else a no-grad render
    at ``T`` (the solvers skip them in their iterations where they cost an extra pass, i.e.
    with gsplat). Returns the output and the number of renders made (0 or 1)."""
    if out.visible is not None:
        return out, 0
    with torch.no_grad():
        full = _render(gmap, K, T, settings)
    return _detached(full), 1


def _detached(out: RenderOutput) -> RenderOutput:
    return RenderOutput(rgb=out.rgb.detach(), depth=out.depth.detach(), alpha=out.alpha.detach(), features=None,
                        visible=out.visible, touched=out.touched, radii=out.radii, stats=out.stats)


def model_depth(out: RenderOutput, cfg: TrackingConfig) -> torch.Tensor:
    """The rendered depth tracking compares with the observation: un-normalised (eq. 6), or
    divided by alpha with ``cfg.normalised_depth`` (as mapping then fits it)."""
    return surface_depth(out.depth, out.alpha) if cfg.normalised_depth else out.depth


def _loss(out: RenderOutput, obs_rgb, obs_depth, edge, cfg: TrackingConfig, frame):
    return tracking_loss(out.rgb, model_depth(out, cfg), out.alpha, obs_rgb, obs_depth, edge, lambda_t=cfg.lambda_t,
                         alpha_mask=cfg.alpha_mask, rgb_boundary_threshold=cfg.rgb_boundary_threshold, frame=frame)

