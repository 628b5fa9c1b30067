"""Per-frame motion statistics of a synthetic sequence (or any poses), and the table of the
variants recommended for the tracking suite (benchmarks/results/synthetic_variants.md)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class MotionStats:
    """Frame-to-frame motion of a pose sequence: translation in cm per frame and rotation in
    degrees per frame (mean, 95th percentile, max); ``fps`` converts to deg/s and m/s."""

    frames: int
    fps: float
    trans_mean_cm: float
    trans_p95_cm: float
    trans_max_cm: float
    rot_mean_deg: float
    rot_p95_deg: float
    rot_max_deg: float

    @property
    def rot_max_deg_s(self) -> float:
        return self.rot_max_deg * self.fps

    @property
    def rot_mean_deg_s(self) -> float:
        return self.rot_mean_deg * self.fps


def frame_motion(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (degrees) between consecutive cam_to_world [N, 4, 4]."""
    P = np.asarray(poses, dtype=np.float64)
    dt = np.linalg.norm(P[1:, :3, 3] - P[:-1, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    c = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return dt, np.degrees(np.arccos(c))


def motion_stats(poses: np.ndarray, fps: float = 30.0) -> MotionStats:
    """:class:`MotionStats` of ``poses`` [N, 4, 4] (N >= 2)."""
    dt, dr = frame_motion(poses)
    return MotionStats(len(poses), float(fps), 100 * float(dt.mean()), 100 * float(np.percentile(dt, 95)),
                       100 * float(dt.max()), float(dr.mean()), float(np.percentile(dr, 95)), float(dr.max()))


SUITE_PRESETS: dict[str, dict[str, Any]] = {
    "room-s0": {"seed": 0},
    "handheld-fast": {"seed": 3, "motion": "handheld", "speed": 2.0, "depth_noise": "kinect"},
    "rpy-rotation": {"seed": 4, "motion": "handheld", "speed": 0.4, "rotation_speed": 9.0, "depth_noise": "kinect"},
    "office-lowtex-exposure": {"seed": 5, "layout": "office", "texture": "low", "exposure": "auto",
                               "motion": "handheld"},
    "corridor-kinect-holes": {"seed": 6, "layout": "corridor", "texture": "mixed", "depth_noise": "kinect",
                              "depth_holes": 0.1, "edge_dropout": True, "max_depth": 4.5},
    "cluttered-mixed": {"seed": 7, "layout": "cluttered", "exposure": "auto", "motion": "handheld",
                        "speed": 1.5, "depth_holes": 0.05, "edge_dropout": True},
}
"""Option sets proposed for benchmarks/tracking_suite.py (``synthetic/room`` with these
options; room-s0 is today's default scene, the baseline)."""


def variants_table(presets: dict[str, dict[str, Any]] | None = None, num_frames: int = 150,
                   depth_frames: int = 3) -> str:
    """Markdown table of ``presets`` (default :data:`SUITE_PRESETS`): motion statistics over
    ``num_frames`` frames (poses only) and the invalid-depth share over ``depth_frames``
    frames rendered at the default 320x240."""
    from gsffkit.io.synthetic.reader import open_synthetic

    rows = ["| preset | options | cm/frame mean / p95 / max | deg/frame mean / p95 / max | peak deg/s "
            "| invalid depth | exposure gain range |",
            "|---|---|---|---|---|---|---|"]
    for name, opts in (presets or SUITE_PRESETS).items():
        src = open_synthetic("room", **{"num_frames": num_frames, "cache_frames": 0, **opts})
        s = motion_stats(src.poses, src.config.fps)
        picks = np.linspace(0, num_frames - 1, depth_frames).round().astype(int)
        invalid = float(np.mean([(src[int(i)].depth == 0).mean() for i in picks]))
        gain = src.exposure[:, 0]
        shown = " ".join(f"{k}={v}" for k, v in opts.items())
        rows.append(f"| {name} | `{shown}` | {s.trans_mean_cm:.2f} / {s.trans_p95_cm:.2f} / {s.trans_max_cm:.2f} | "
                    f"{s.rot_mean_deg:.2f} / {s.rot_p95_deg:.2f} / {s.rot_max_deg:.2f} | {s.rot_max_deg_s:.0f} | "
                    f"{100 * invalid:.1f}% | {gain.min():.2f}-{gain.max():.2f} |")
    return "\n".join(rows) + "\n"
