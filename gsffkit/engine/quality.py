"""Tracking quality per frame, from what the engine sees (no ground truth), so that a user
without ground truth can tell where a run went wrong.

For each tracked frame: the final residual of the tracker (eq. 6 at its last render), the
iterations it took, whether it converged, and the depth inlier ratio at the tracked pose: of
the pixels with valid observed depth that the map covers (rendered alpha > 0.5), the fraction
whose rendered depth (normalised by alpha) lies within ``tracking.quality_depth_tol`` of the
observed one. Pixels the map does not cover yet (new parts of the scene) do not count against
the pose; a wrong pose puts the covered surfaces at the wrong depth.
A frame is flagged *degraded* when that ratio falls below ``tracking.quality_min_inliers``, or
when its residual exceeds ``tracking.quality_residual_jump`` times the median residual of the
frames before it (from the 5th tracked frame on, when that median means something).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import torch

from gsffkit.engine.render import RenderOutput, surface_depth
from gsffkit.engine.tracking import TrackingConfig

MIN_HISTORY = 4
"""Frames of residual history before the jump rule applies (frame 0 has none)."""


@dataclass(frozen=True)
class FrameQuality:
    position: int  # position in the processed sequence
    index: int  # the frame's index
    residual: float  # tracker loss at its last render (nan for frame 0)
    inlier_ratio: float  # see the module docstring (nan when there is nothing to compare)
    iterations: int
    converged: bool
    degraded: str = ""  # "" | "inliers" | "residual" | "inliers+residual"

    def to_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FrameQuality":
        d = dict(d)
        for k in ("residual", "inlier_ratio"):
            d[k] = float("nan") if d.get(k) is None else float(d[k])
        return cls(**d)


def inlier_ratio(rendered: RenderOutput | None, depth: torch.Tensor, tol: float) -> float:
    """Of the valid-depth pixels the render covers, the fraction within ``tol`` metres."""
    if rendered is None or rendered.depth.shape != depth.shape:
        return float("nan")
    alpha = rendered.alpha.detach()
    covered = (depth > 0) & (alpha > 0.5)
    n = int(covered.sum())
    if n == 0:
        return float("nan")
    d = surface_depth(rendered.depth.detach(), alpha)
    return float((covered & ((d - depth).abs() < tol)).sum()) / n


def assess(history: Sequence[FrameQuality], position: int, index: int, residual: float, inliers: float,
           iterations: int, converged: bool, cfg: TrackingConfig) -> FrameQuality:
    """The FrameQuality of this frame, flagged against ``cfg``'s thresholds and the history."""
    reasons = []
    if math.isfinite(inliers) and inliers < cfg.quality_min_inliers:
        reasons.append("inliers")
    past = [q.residual for q in history if math.isfinite(q.residual)]
    if len(past) >= MIN_HISTORY and math.isfinite(residual):
        med = statistics.median(past)
        if med > 0 and residual > cfg.quality_residual_jump * med:
            reasons.append("residual")
    return FrameQuality(position, index, residual, inliers, iterations, converged, "+".join(reasons))


def summary(frames: Sequence[FrameQuality]) -> dict[str, Any]:
    """What run.json records: counts, the inlier ratio's median and minimum, the flagged frames."""
    ratios = [q.inlier_ratio for q in frames if math.isfinite(q.inlier_ratio)]
    degraded = [q for q in frames if q.degraded]
    return {
        "frames": len(frames),
        "degraded_frames": len(degraded),
        "first_degraded_index": degraded[0].index if degraded else None,
        "median_inlier_ratio": statistics.median(ratios) if ratios else None,
        "min_inlier_ratio": min(ratios) if ratios else None,
        "not_converged": sum(not q.converged for q in frames[1:]),
        "rule": __doc__.split("\n\n")[1].replace("\n", " ").strip(),
        "per_frame": [q.to_dict() for q in frames],
    }
