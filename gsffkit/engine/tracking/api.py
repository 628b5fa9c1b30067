"""Entry points: :func:`initial_pose` and :func:`track` (dispatch to a solver)."""

from __future__ import annotations

import logging
import time
from typing import Sequence

import torch

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.lie import invert_se3, orthonormalise
from gsffkit.engine.losses import edge_mask
from gsffkit.engine.render.api import RenderSettings
from gsffkit.engine.tracking.adam import _track_adam
from gsffkit.engine.tracking.common import _check_inputs
from gsffkit.engine.tracking.config import TrackingConfig, TrackingResult
from gsffkit.engine.tracking.gn import _track_gn
from gsffkit.errors import EngineError, where
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)


def initial_pose(prev_world_to_cams: Sequence[torch.Tensor], cfg: TrackingConfig = TrackingConfig()) -> torch.Tensor:
    """Initial world_to_cam for the next frame from the previous estimates (oldest first).

    "previous": the last pose (MonoGS). "constant_velocity": repeat the last relative motion,
    ``T_k = (T_{k-1} T_{k-2}^-1) T_{k-1}`` (SplaTAM's forward propagation, which SplaTAM
    applies to the quaternion and translation separately; here composed in SE(3)). With a
    single previous pose, both return it.

    Raises:
        EngineError: no previous pose, or a pose that is not [4, 4].
    """
    if len(prev_world_to_cams) == 0:
        raise EngineError("initial_pose needs at least one previous pose" + where(param="prev_world_to_cams"))
    for i, T in enumerate(prev_world_to_cams[-2:]):
        if tuple(T.shape) != (4, 4):
            raise EngineError(f"initial_pose: pose {i} has shape {tuple(T.shape)}, expected (4, 4)"
                              + where(param="prev_world_to_cams"))
    last = prev_world_to_cams[-1]
    if cfg.init == "previous" or len(prev_world_to_cams) < 2:
        return last.detach().clone()
    if cfg.init != "constant_velocity":
        raise EngineError(f"unknown tracking init {cfg.init!r} (constant_velocity | previous)" + where(param="init"))
    before = prev_world_to_cams[-2].to(last)
    motion = last @ invert_se3(before)
    # re-orthonormalised: two products of float32 matrices drift slightly
    return orthonormalise(motion @ last).detach()


def track(rgb, depth, camera_intrinsics: Intrinsics, gmap: GaussianMap, init_world_to_cam: torch.Tensor,
          cfg: TrackingConfig = TrackingConfig(), render_settings: RenderSettings = RenderSettings(), *,
          frame: int | None = None) -> TrackingResult:
    """Estimate the world_to_cam of one observed frame against ``gmap`` (frozen).

    Args:
        rgb: [H, W, 3] float in [0, 1] (tensor or NumPy array; moved to the map's device/dtype).
        depth: [H, W] metres, 0 = invalid.
        camera_intrinsics: the frame's pinhole intrinsics (width/height must match the images).
        gmap: the map; not modified and receives no gradients.
        init_world_to_cam: [4, 4] starting estimate (e.g. :func:`initial_pose`).
        cfg: solver and loss settings.
        render_settings: passed to the renderer (backend, cut-offs, background).
        frame: frame index, only for log and error messages.

    Raises:
        EngineError: bad shapes, an empty map, no valid pixel (map does not cover the view, or
            no valid depth), or a non-finite estimate.
    """
    t0 = time.perf_counter()
    dev, dt = gmap.means.device, gmap.means.dtype
    obs_rgb, obs_depth, T0 = _check_inputs(rgb, depth, camera_intrinsics, gmap, init_world_to_cam, frame, dev, dt)
    edge = None
    if cfg.use_edge_mask:
        edge = edge_mask(obs_rgb, cfg.edge_threshold, cfg.edge_mode, cfg.edge_block_grid)
    if cfg.solver == "adam":
        res = _track_adam(obs_rgb, obs_depth, edge, camera_intrinsics, gmap, T0, cfg, render_settings, frame)
    elif cfg.solver == "gn":
        res = _track_gn(obs_rgb, obs_depth, edge, camera_intrinsics, gmap, T0, cfg, render_settings, frame)
    else:
        raise EngineError(f"unknown tracking solver {cfg.solver!r} (adam | gn)" + where(frame=frame, param="solver"))
    if not bool(torch.isfinite(res.world_to_cam).all()):
        raise EngineError("tracking produced a non-finite pose" + where(frame=frame, param="world_to_cam"))
    res.seconds = time.perf_counter() - t0
    log.debug("frame %s: %s tracking %d renders, %d iterations, loss %.5f, converged %s, %.2f s", frame,
              cfg.solver, res.renders, res.iterations, res.final_loss, res.converged, res.seconds)
    return res

