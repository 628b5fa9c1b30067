"""The records an evaluation produces; ``metrics.json`` is :meth:`RunMetrics.to_dict`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gsffkit.eval.render_metrics import (
    DEPTH_L1_DESCRIPTION,
    NORMALISED_DEPTH_NOTE,
    PSNR_DESCRIPTION,
    SSIM_DESCRIPTION,
    Unavailable,
)
from gsffkit.eval.semantic_metrics import SemanticResult
from gsffkit.eval.trajectory_metrics import AteProtocol, AteResult, RpeResult


@dataclass(frozen=True)
class FrameRenderMetrics:
    index: int  # store frame index
    psnr_db: float
    ssim: float | None
    depth_l1_cm: float
    render_s: float


@dataclass(frozen=True)
class RenderEval:
    """Rendering metrics over a stated frame set."""

    psnr_db: float  # mean of per-frame PSNR
    ssim: float | None  # mean of per-frame SSIM (None when pytorch-msssim is missing)
    depth_l1_cm: float  # mean of per-frame depth L1
    render_fps: float
    frames: tuple[FrameRenderMetrics, ...]
    resolution: tuple[int, int]  # (W, H) rendered
    frame_set: str
    render_features: bool
    backend: str = ""
    frames_without_depth: int = 0  # GT depth all invalid: PSNR over all pixels, no depth L1
    depth_normalised: bool = False  # depth L1 on rendered depth / alpha (the run's mapping fitted that)

    def to_dict(self) -> dict:
        return {
            "frames_without_depth": self.frames_without_depth, "depth_normalised": self.depth_normalised,
            "psnr_db": self.psnr_db, "ssim": self.ssim, "depth_l1_cm": self.depth_l1_cm,
            "render_fps": self.render_fps, "num_frames": len(self.frames), "resolution": list(self.resolution),
            "frame_set": self.frame_set, "render_features": self.render_features, "backend": self.backend,
            "protocols": {"psnr": PSNR_DESCRIPTION + "; mean over frames", "ssim": SSIM_DESCRIPTION,
                          "depth_l1": DEPTH_L1_DESCRIPTION + (NORMALISED_DEPTH_NOTE if self.depth_normalised else ""),
                          "render_fps": "frames / seconds spent in render() over the evaluated frames"
                          + (" (rgb + depth + features)" if self.render_features else " (rgb + depth)")},
            "per_frame": [dataclasses.asdict(f) for f in self.frames],
        }


@dataclass(frozen=True)
class FrameImages:
    """Ground-truth and rendered images of one evaluated frame, as the evaluation computed them
    (kept for the HTML report's image grid; not part of metrics.json). Downsized to at most
    ``max_width`` pixels wide when captured (rgb by area averaging, depth and labels nearest)."""

    index: int  # store frame index
    gt_rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]
    rgb: np.ndarray  # rendered, clamped to [0, 1]
    gt_depth: np.ndarray  # [H, W] float32 metres, 0 = invalid
    depth: np.ndarray  # rendered
    gt_labels: np.ndarray | None = None  # [H, W] int32 class ids (None without labels)
    labels: np.ndarray | None = None  # decoded from the rendered features

    @classmethod
    def capture(cls, index: int, gt_rgb, rgb, gt_depth, depth, gt_labels=None, labels=None,
                max_width: int = 320) -> "FrameImages":
        import cv2

        def arr(x, dtype):
            if x is None:
                return None
            x = x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)
            return np.ascontiguousarray(x, dtype=dtype)

        gt_rgb, rgb, gt_depth, depth = (arr(x, np.float32) for x in (gt_rgb, rgb, gt_depth, depth))
        gt_labels, labels = arr(gt_labels, np.int32), arr(labels, np.int32)
        h, w = gt_rgb.shape[:2]
        if w > max_width:
            size = (max_width, max(1, round(h * max_width / w)))

            def area(x):
                return cv2.resize(x, size, interpolation=cv2.INTER_AREA)

            def nearest(x):
                return None if x is None else cv2.resize(x, size, interpolation=cv2.INTER_NEAREST)

            gt_rgb, rgb, gt_depth, depth = area(gt_rgb), area(rgb), nearest(gt_depth), nearest(depth)
            gt_labels, labels = nearest(gt_labels), nearest(labels)
        return cls(int(index), gt_rgb, rgb, gt_depth, depth, gt_labels, labels)


@dataclass(frozen=True)
class TrajectoryDetails:
    """Per-frame positions and errors behind the ATE (for the report's plots; not in metrics.json)."""

    frame_indices: np.ndarray  # [N] store frame index of each processed frame
    keyframe: np.ndarray  # [N] bool
    est: np.ndarray  # [N, 3] estimated camera centres, after the alignment below
    gt: np.ndarray  # [N, 3] ground-truth camera centres, NaN where the GT pose is invalid
    error_m: np.ndarray  # [N] |est - gt| per frame in metres, NaN where the GT pose is invalid
    alignment: str  # how est was aligned (the headline ATE's protocol), or "no ground truth"


@dataclass(frozen=True)
class EvalDetails:
    """What the report draws beyond metrics.json: per-frame trajectory errors and a few images."""

    trajectory: TrajectoryDetails | None = None
    images: tuple[FrameImages, ...] = ()


@dataclass(frozen=True)
class RunMetrics:
    """Everything ``evaluate_run`` measured; ``metrics.json`` is ``to_dict()``."""

    run_dir: str
    sequence: str
    num_frames: int  # processed frames
    num_keyframes: int
    ate: tuple[AteResult, ...]  # [all frames, keyframes only] (those computable)
    rpe: RpeResult | None
    render: RenderEval | None
    semantic: SemanticResult | None
    unavailable: tuple[Unavailable, ...]
    eval_seconds: float
    rotation_scale: float | None = None  # trajectory_metrics.rotation_scale (None without GT rotation)
    extra: dict[str, Any] = field(default_factory=dict)
    details: EvalDetails | None = field(default=None, repr=False, compare=False)  # for the report only

    @property
    def ate_rmse_cm(self) -> float | None:
        """The headline ATE: RMSE, SE(3), all frames, in cm (None without GT poses)."""
        for a in self.ate:
            if a.protocol == AteProtocol():
                return a.value_cm
        return None

    def to_dict(self) -> dict:
        return json_safe({
            "run_dir": self.run_dir, "sequence": self.sequence, "num_frames": self.num_frames,
            "num_keyframes": self.num_keyframes,
            "ate": [a.to_dict() for a in self.ate],
            "ate_rmse_cm": self.ate_rmse_cm,
            "rpe": self.rpe.to_dict() if self.rpe else None,
            "rotation_scale": self.rotation_scale,
            "render": self.render.to_dict() if self.render else None,
            "semantic": self.semantic.to_dict() if self.semantic else None,
            "unavailable": [u.to_dict() for u in self.unavailable],
            "eval_seconds": self.eval_seconds, "extra": self.extra,
        })


def json_safe(x):
    """JSON-safe copy: non-finite floats become None (e.g. PSNR of identical images)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
