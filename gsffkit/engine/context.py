"""What the stages of one SLAM run share (gsffkit.engine.slam, gsffkit.engine.closure): the
run's fixed inputs (:class:`RunContext`), the keyframe being added (:class:`NewKeyframe`),
the state's timing and counting, and the keyframes' mapping views, read from the
observations and cached in the state."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from gsffkit.engine import mapping
from gsffkit.engine.config import SlamConfig
from gsffkit.engine.keyframes import KeyframeDecision
from gsffkit.engine.render import RenderOutput
from gsffkit.engine.state import SlamState
from gsffkit.errors import EngineError, where
from gsffkit.structures import Intrinsics, Observation, PriorSource


@dataclass(frozen=True)
class RunContext:
    """What stays fixed over one run of the loop."""

    observations: Sequence[Observation]
    priors: PriorSource | None
    num_classes: int  # label channels the feature pass trains (0: no feature pass)
    cfg: SlamConfig
    callback: Callable[[Any], None] | None  # gsffkit.engine.slam's events
    device: torch.device
    prior_dim: int = 0  # M of a feature prior (0: none; gsffkit.engine.features eq. 11)


@dataclass(frozen=True)
class NewKeyframe:
    """The frame that was just tracked and chosen as a keyframe."""

    position: int
    obs: Observation
    rgb: torch.Tensor  # [H, W, 3] on the run's device
    depth: torch.Tensor  # [H, W]
    tracking_intrinsics: Intrinsics  # of the tracking resolution (cfg.tracking_downscale)
    world_to_cam: torch.Tensor  # [4, 4] float64, CPU
    world_to_cam_dev: torch.Tensor  # the same on the device, in the map's dtype
    rendered: RenderOutput | None  # the render at the tracked pose (tracking resolution)
    decision: KeyframeDecision
    exposure: tuple[float, float] = (1.0, 0.0)  # tracking's (gain, bias) for this frame


def add_time(state: SlamState, stage: str, t0: float) -> float:
    """Add the seconds since ``t0`` to ``stage``'s timing; returns now (the next stage's t0)."""
    t = time.perf_counter()
    state.timings[stage] = state.timings.get(stage, 0.0) + (t - t0)
    return t


def count(state: SlamState, key: str, n: int = 1) -> None:
    """Add ``n`` to the run's counter ``key`` (run.json's counts)."""
    state.counts[key] = state.counts.get(key, 0) + int(n)


def load_images(obs: Observation, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The observation's colour [H, W, 3] and depth [H, W] as float32 on ``device``, checked
    against each other and the intrinsics."""
    rgb = torch.as_tensor(np.ascontiguousarray(obs.rgb), dtype=torch.float32, device=device)
    depth = torch.as_tensor(np.ascontiguousarray(obs.depth), dtype=torch.float32, device=device)
    if rgb.dim() != 3 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:2]:
        raise EngineError(f"observation rgb {tuple(rgb.shape)} / depth {tuple(depth.shape)} are not HxWx3 / HxW"
                          + where(frame=obs.index, param="rgb"))
    if (obs.intrinsics.width, obs.intrinsics.height) != (rgb.shape[1], rgb.shape[0]):
        raise EngineError(f"intrinsics are {obs.intrinsics.width}x{obs.intrinsics.height} but the image is "
                          f"{rgb.shape[1]}x{rgb.shape[0]}" + where(frame=obs.index, param="intrinsics"))
    return rgb, depth


def mapping_colour(rgb: torch.Tensor, exposure: tuple[float, float], cfg: SlamConfig) -> torch.Tensor:
    """A keyframe's colour as growth and mapping see it: in the map's exposure when
    ``mapping.exposure_compensation`` is on, else as observed."""
    return mapping.compensate_exposure(rgb, exposure) if cfg.mapping.exposure_compensation else rgb


def keyframe_view(state: SlamState, position: int, world_to_cam: torch.Tensor, run: RunContext,
                  exposure: tuple[float, float] = (1.0, 0.0)) -> mapping.View:
    """The cached mapping view of the keyframe at ``position`` (re-read if not cached), its
    colour in the map's exposure (``MappingConfig.exposure_compensation``)."""
    v = state.views.get(position)
    if v is None:
        obs = run.observations[position]
        rgb, depth = load_images(obs, run.device)
        rgb = mapping_colour(rgb, exposure, run.cfg)
        labels = None
        if run.num_classes and run.priors is not None:
            pf = run.priors.get(obs.index)
            if pf is not None and pf.labels is not None:
                labels = torch.as_tensor(np.asarray(pf.labels), dtype=torch.int64, device=run.device)
                if labels.shape != depth.shape:
                    raise EngineError(f"prior labels {tuple(labels.shape)} do not match the image "
                                      f"{tuple(depth.shape)}" + where(frame=obs.index, param="priors"))
        v = mapping.View(rgb, depth, obs.intrinsics, world_to_cam, labels)
        state.views[position] = v
    return v


def move_view(state: SlamState, position: int, world_to_cam: torch.Tensor) -> None:
    """Give the cached view of the keyframe at ``position`` (if cached) the pose ``world_to_cam``,
    in the view's device and dtype."""
    view = state.views.get(position)
    if view is not None:
        state.views[position] = dataclasses.replace(view, world_to_cam=world_to_cam.detach().to(
            view.world_to_cam.device, view.world_to_cam.dtype))
