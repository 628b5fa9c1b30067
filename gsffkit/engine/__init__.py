"""The SLAM engine (paper section 3). Light at import: the heavy pieces load on first use.

    from gsffkit.engine import run_slam, preset
    result = run_slam(observations, priors, preset("cpu"))

Never imports gsffkit.io and never sees ground truth (see gsffkit.engine.slam).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "run_slam": "gsffkit.engine.slam",
    "SlamResult": "gsffkit.engine.state",
    "SlamState": "gsffkit.engine.state",
    "FrameTracked": "gsffkit.engine.slam",
    "KeyframeAdded": "gsffkit.engine.slam",
    "MapUpdated": "gsffkit.engine.slam",
    "SlamConfig": "gsffkit.engine.config",
    "preset": "gsffkit.engine.config",
    "PRESETS": "gsffkit.engine.config",
    "GaussianMap": "gsffkit.engine.gaussians",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'gsffkit.engine' has no attribute {name!r}")
