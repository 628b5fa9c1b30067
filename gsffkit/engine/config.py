"""The engine's resolved configuration and its presets.

``SlamConfig`` composes one frozen dataclass per component. Presets:

- ``paper``: the paper's settings (tau 0.95, rho_pc 1/16, N = 128) with MonoGS iteration
  counts (tracking: Adam, 100 iterations; mapping: 150 iterations per keyframe over the
  whole window + 2 replay keyframes, single-thread).
- ``speedup``: the paper's speed-up variant: paper with tau 0.8 and rho_pc 1/64.
- ``cpu``: what lets a 2-core machine finish in minutes (measured, see
  benchmarks/results/slam.md): the Gauss-Newton tracker, 50
  mapping iterations on 2 views per iteration, rho_pc 1/4 (meant for 320x240 input, where it
  gives the paper's 1/16-at-640x480 density), tau 0.9, N = 16, the feature pass on one view
  per iteration. Frame downscaling (e.g. 320x240) is a run option (gsffkit.runinfo.RunOptions), not
  part of the engine config.

Every run writes the resolved config (``to_dict``) into its run folder.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Sequence

from gsffkit.config import bounded, check_fields, split_override
from gsffkit.engine.features import FeatureConfig
from gsffkit.engine.keyframes import KeyframeConfig
from gsffkit.engine.loops import LoopConfig
from gsffkit.engine.mapping import MappingConfig
from gsffkit.engine.render.api import RenderSettings
from gsffkit.engine.tracking import TrackingConfig
from gsffkit.errors import ConfigError
from gsffkit.structures import SequenceInfo

log = logging.getLogger(__name__)

PRESETS = ("paper", "speedup", "cpu")


@dataclass(frozen=True)
class SlamConfig:
    """Everything the engine reads. Nested fields are the components' own configs."""

    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Pose tracking (gsffkit.engine.tracking)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """Keyframe rule and window (gsffkit.engine.keyframes)."""
    mapping: MappingConfig = field(default_factory=MappingConfig)
    """Growth, window optimisation, pruning (gsffkit.engine.mapping)."""
    features: FeatureConfig = field(default_factory=FeatureConfig)
    """Feature-field optimisation (gsffkit.engine.features)."""
    loops: LoopConfig = field(default_factory=LoopConfig)
    """Loop detection and pose-graph correction (gsffkit.engine.loops)."""
    render: RenderSettings = field(default_factory=RenderSettings)
    """Rasterization constants and backend (auto: gsplat on CUDA, compiled cpu, else torch)."""
    seed: int = 0
    """Seed of the run's torch.Generator (every random draw of the engine)."""
    feature_dim: int = bounded(128, ge=1)
    """N, the per-Gaussian feature size (paper 128); labels decode from the first num_classes."""
    tracking_downscale: int = bounded(1, ge=1)
    """Track (and test keyframe visibility) on images downscaled by this integer factor;
    mapping stays at full resolution (ours: the cpu preset's main saving, 1 = off)."""
    reuse_tracking_render: bool = True
    """Use tracking's last render (at the converged pose) for the keyframe rule and growth
    instead of rendering again (ours; saves one render per frame)."""
    cache_keyframes: bool = True
    """Keep every keyframe's images in memory for replay (False: only the window's; replay
    views are re-read from the observations)."""

    def __post_init__(self) -> None:
        check_fields(self)


def preset(name: str) -> SlamConfig:
    """The named preset (``paper`` | ``speedup`` | ``cpu``)."""
    base = SlamConfig(
        tracking=dataclasses.replace(TrackingConfig(), solver="adam", iters=100),
        keyframes=KeyframeConfig(overlap_tau=0.95),
        mapping=MappingConfig(rho_pc=1.0 / 16.0, iterations=150, first_iterations=150, views_per_iteration=0),
        features=FeatureConfig(),
        feature_dim=128,
    )
    if name == "paper":
        return base
    if name == "speedup":
        return dataclasses.replace(base, keyframes=dataclasses.replace(base.keyframes, overlap_tau=0.8),
                                   mapping=dataclasses.replace(base.mapping, rho_pc=1.0 / 64.0))
    if name == "cpu":
        # measured on the synthetic room 320x240 (benchmarks/results/slam.md): gn tracking,
        # rho_pc 1/4 at 320x240 = the paper's 1/16 density at 640x480 (tracking_downscale=2 is
        # 1.7x faster at 2x the ATE); lambda_m 0.7: more depth weight than MonoGS's 0.95 fits real
        # (Kinect) depth far better (redkitchen 100 frames: 1.02 cm vs 1.33; 0.5 gives 0.86 but
        # the synthetic ATE then misses its 0.5 cm goal: 0.506 vs 0.435 at 0.7)
        return SlamConfig(
            tracking=dataclasses.replace(TrackingConfig(), solver="gn"),
            keyframes=KeyframeConfig(overlap_tau=0.9, window_size=8, replay=2, max_interval=20),
            mapping=MappingConfig(rho_pc=1.0 / 4.0, iterations=50, first_iterations=100, views_per_iteration=2,
                                  lambda_m=0.7, lr_scales=0.005),
            features=FeatureConfig(iterations=20, lr=0.05, views_per_iteration=1),
            feature_dim=16,
        )
    raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)} (param=preset)")


def adapt_to_sequence(cfg: SlamConfig, info: SequenceInfo, overrides: Sequence[str] = ()) -> SlamConfig:
    """Adjust ``cfg`` to what the sequence's reader knows about its data; a ``--set`` of the
    same key (in ``overrides``) wins. Each adjustment is logged and ends up in the run's
    resolved config.

    - Colour not registered to depth (``info.rgb_depth_registered`` False, e.g. 7-Scenes):
      tracking drops the photometric term (``tracking.lambda_t = 0``), since the colour pixel
      under a depth pixel shows a different surface point near every depth edge. Measured on
      7-Scenes redkitchen, 300 frames at 320x240, cpu preset: ATE 3.84 cm with lambda_t 0.9,
      2.88 cm with 0.5, 1.84 cm with depth alone (benchmarks/results/slam.md).
    - Depth whose error grows quadratically with range (``info.depth_noise == "quadratic"``:
      structured light / stereo, the Kinect v1 of TUM and 7-Scenes, ScanNet's Structure
      sensor): the gn tracker divides each point-to-plane row by (z / 1.5 m)
      (``tracking.gn_depth_noise_power = 1``). Measured at 320x240, cpu preset
      (benchmarks/results/tracking_ablation.md): redkitchen 0-299 1.88 -> 1.73 cm, 300-599
      4.80 -> 4.17 cm, the synthetic Kinect-noise corridor 0.57 -> 0.43 cm; power 2 (the
      noise's own growth) 2.39 / 3.75 cm. On exact (rendered) depth the same weighting loses
      the far walls' constraints (the low-texture office: 1.13 -> 5.70 cm), so it follows the
      data, not the preset.
    - Depth without range-dependent noise (``info.depth_noise`` "none" or "constant": Replica's
      rendered depth, the synthetic scenes without a sensor model): mapping fits and tracking
      reads the rendered depth divided by alpha (``mapping.normalised_depth``,
      ``tracking.normalised_depth``; the gn tracker's depth term then trusts the map where
      alpha > ``tracking.normalised_alpha_mask``). The un-normalised depth of
      eq. 8 settles a surface seen at alpha 0.99 1 % of its range behind the observation, a
      bias exact depth shows at range. Measured at 320x240, cpu preset
      (benchmarks/results/tracking_ablation.md): the low-texture office 0.66 -> 0.29 cm, rooms
      0.41 / 0.32 / 0.30 -> 0.37 / 0.31 / 0.24, the clutter 0.30 -> 0.26. On Kinect depth it is
      mixed (redkitchen 0-299 1.72 -> 1.91 cm, 300-599 3.06 -> 2.64, TUM 2.78 -> 3.32), so it
      follows the data.
    """
    keys = {split_override(o)[0] for o in overrides}
    if not info.rgb_depth_registered and "tracking.lambda_t" not in keys and cfg.tracking.lambda_t != 0.0:
        log.info("%s: colour is not registered to depth; tracking on depth alone (tracking.lambda_t=0; "
                 "--set tracking.lambda_t=... to override)", info.name)
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, lambda_t=0.0))
    if (info.depth_noise == "quadratic" and cfg.tracking.solver == "gn"
            and "tracking.gn_depth_noise_power" not in keys and cfg.tracking.gn_depth_noise_power == 0.0):
        log.info("%s: depth noise grows with range; tracking weights far depth less "
                 "(tracking.gn_depth_noise_power=1; --set tracking.gn_depth_noise_power=0 to override)", info.name)
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, gn_depth_noise_power=1.0))
    if info.depth_noise in ("none", "constant"):
        for comp in ("mapping", "tracking"):
            part = getattr(cfg, comp)
            if f"{comp}.normalised_depth" in keys or part.normalised_depth:
                continue
            log.info("%s: depth noise does not grow with range; %s reads the rendered depth divided by alpha "
                     "(%s.normalised_depth=true; --set %s.normalised_depth=false to override)",
                     info.name, comp, comp, comp)
            cfg = dataclasses.replace(cfg, **{comp: dataclasses.replace(part, normalised_depth=True)})
    return cfg


def resolve_device(name: str = "auto"):
    """auto -> cuda when available else cpu; cuda without CUDA is an error. Called once, by
    the run stage (the engine itself follows the device of its inputs)."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda but CUDA is not available on this machine (param=device)")
        return torch.device(name)
    raise ConfigError(f"unknown device {name!r} (auto | cpu | cuda) (param=device)")


def default_preset(device) -> str:
    """paper on CUDA, cpu elsewhere."""
    return "paper" if getattr(device, "type", str(device)) == "cuda" else "cpu"


# The cpu preset's densities and iteration counts were chosen at 320x240 (benchmarks/results/
# slam.md). Measured on 40 redkitchen frames: 640x480 took 3.1x the engine time of 320x240
# (27.2 vs 8.9 s, 4x the Gaussians).
CPU_PRESET_SIZE = (320, 240)


def hint_resolution(size: tuple[int, int], preset_name: str, device) -> None:
    """Warn when the cpu preset runs on a CPU at more pixels than it was tuned for."""
    w, h = int(size[0]), int(size[1])
    ratio = w * h / (CPU_PRESET_SIZE[0] * CPU_PRESET_SIZE[1])
    if preset_name == "cpu" and str(device).startswith("cpu") and ratio > 1.5:
        log.warning("preset cpu at %dx%d on a CPU: %.1fx the pixels of %dx%d, the size it was tuned at (640x480 "
                    "measured ~3x the time per frame); add --resolution %dx%d or --downscale for speed "
                    "(param=resolution)", w, h, ratio, *CPU_PRESET_SIZE, *CPU_PRESET_SIZE)
