"""What the SLAM loop carries between frames and what it returns: :class:`SlamState` (written
and read by :mod:`gsffkit.engine.checkpoint`) and :class:`SlamResult`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from gsffkit.engine.config import SlamConfig
from gsffkit.engine.features import FeatureDecoder, FeatureView
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.keyframes import KeyframeSet
from gsffkit.engine.loops import LoopClosure
from gsffkit.engine.mapping import View
from gsffkit.engine.quality import FrameQuality


@dataclass
class SlamState:
    """Everything the loop carries between frames (checkpointed at keyframes)."""

    position: int  # next observation position to process
    world_to_cams: list[torch.Tensor]  # [4, 4] float64 per processed frame (CPU)
    frame_indices: list[int]  # Observation.index per processed frame
    keyframes: KeyframeSet
    gmap: GaussianMap
    generator: torch.Generator
    scene_radius: float = 0.0
    frames_since_keyframe: int = 0
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    counts: dict[str, int] = field(default_factory=dict)
    quality: list[FrameQuality] = field(default_factory=list)  # one per processed frame
    loops: list[LoopClosure] = field(default_factory=list)  # applied loop closures, in order
    views: dict[int, View] = field(default_factory=dict)  # keyframe position -> cached view (not saved)
    decoder: FeatureDecoder | None = None  # eq. 11's o(.) with its Adam moments (feature priors only; saved)
    feature_views: dict[int, FeatureView | None] = field(default_factory=dict)  # keyframe position -> prior (not saved)


@dataclass(frozen=True)
class SlamResult:
    world_to_cam: np.ndarray  # [N, 4, 4] float64, one per processed frame
    frame_indices: tuple[int, ...]  # Observation.index per processed frame
    keyframe_positions: tuple[int, ...]
    keyframe_indices: tuple[int, ...]  # Observation.index of each keyframe
    gmap: GaussianMap
    timings: dict[str, float]  # tracking, keyframes, growth, mapping, features, checkpoint, total
    peak_memory_mb: float
    counts: dict[str, int]
    num_classes: int  # decoded label channels (0 without a label prior)
    quality: tuple[FrameQuality, ...] = ()  # tracking quality per processed frame (gsffkit.engine.quality)
    loops: tuple[LoopClosure, ...] = ()  # applied loop closures (gsffkit.engine.loops)
    decoder: FeatureDecoder | None = None  # the feature prior's decoder + vocabulary (None otherwise)


def new_state(cfg: SlamConfig, device: torch.device | str = "cpu") -> SlamState:
    g = torch.Generator(device="cpu")
    g.manual_seed(int(cfg.seed))
    return SlamState(position=0, world_to_cams=[], frame_indices=[], keyframes=KeyframeSet(),
                     gmap=GaussianMap.empty(cfg.feature_dim, device=torch.device(device)), generator=g)
