"""The SLAM tests' configuration: the cpu preset's algorithm, small and fast."""

from __future__ import annotations

from gsffkit.config import apply_overrides
from gsffkit.engine.config import SlamConfig, preset

# small and fast, still the cpu preset's algorithm (our measurement: ~10 s per run here)
# (adam at full resolution: at 80x60 the cpu preset's half-resolution gn tracking would run on 40x30)
TEST_OVERRIDES = ["tracking.solver=adam", "tracking_downscale=1", "tracking.iters=40", "tracking.lr_trans=0.003",
                  "mapping.rho_pc=0.25", "mapping.iterations=15", "mapping.first_iterations=120",
                  "features.iterations=8", "keyframes.max_interval=8"]


def tiny_config(**over) -> SlamConfig:
    """The cpu preset with TEST_OVERRIDES, then ``over`` (dotted keys) on top."""
    cfg = apply_overrides(preset("cpu"), TEST_OVERRIDES)
    return apply_overrides(cfg, [f"{k}={v}" for k, v in over.items()])
