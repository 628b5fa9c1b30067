"""Keyframe selection (paper eq. 7) and the mapping window (MonoGS).

A frame becomes a keyframe when the set of Gaussians it sees (``RenderOutput.visible``:
transmittance in front of the Gaussian > 0.5 at some pixel) overlaps the last keyframe's set
with an IoU below ``overlap_tau`` *and* the camera moved enough (MonoGS's
``kf_min_translation`` guard, relative to the median depth, or a rotation guard), or when the
camera moved a lot (MonoGS ``kf_translation``), or when ``max_interval`` frames passed.

Visibility vectors are boolean tensors over the map's Gaussians *at the time they were
recorded*; the map only appends Gaussians (growth) or drops them with a keep mask (pruning),
so :class:`KeyframeSet` pads shorter vectors with False and applies each keep mask to every
stored vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch

from gsffkit.config import bounded, check_fields


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframe rule and window. Values from MonoGS Replica unless noted."""

    overlap_tau: float = bounded(0.95, ge=0, le=1)
    """IoU threshold tau of eq. 7 (paper 0.95; speedup 0.8; MonoGS Replica kf_overlap 0.95)."""
    min_translation: float = bounded(0.02, ge=0)
    """Minimum camera motion for an IoU keyframe, as a fraction of the median depth
    (MonoGS Replica kf_min_translation 0.02; TUM 0.05)."""
    min_rotation_deg: float = bounded(5.0, ge=0, le=180)
    """Alternative motion guard: a rotation above this also counts as enough motion (our
    choice, so pure rotations still make keyframes)."""
    max_translation: float = bounded(0.04, ge=0)
    """Motion above this fraction of the median depth forces a keyframe (MonoGS kf_translation
    0.04 Replica / 0.08 TUM)."""
    min_interval: int = bounded(1, ge=0)
    """Frames that must pass since the last keyframe before a new one (MonoGS kf_interval 4
    Replica / 5 TUM gates the window fill; 1 = no gate)."""
    max_interval: int = bounded(30, ge=0)
    """A keyframe is forced after this many frames without one (our guard; 0 = off)."""
    window_size: int = bounded(10, ge=1)
    """Keyframes optimised together in mapping (MonoGS window_size 10 Replica / 8 TUM)."""
    replay: int = bounded(2, ge=0)
    """Random older keyframes (outside the window) added to each mapping round (MonoGS: 2)."""
    cutoff: float = bounded(0.4, ge=0, le=1)
    """A window keyframe whose overlap coefficient with the newest keyframe is <= cutoff
    leaves the window (MonoGS kf_cutoff 0.4; TUM 0.3)."""
    window_rule: Literal["recency", "covisibility"] = "recency"
    """How the window is filled: "recency" (MonoGS: the previous window plus the new keyframe,
    pruned by ``cutoff``) or "covisibility" (the new and the previous keyframe, then the
    keyframes of the whole history that share most Gaussians with the new one, overlap
    coefficient above ``cutoff``; a revisited place is mapped together with its first views).
    Default recency: co-visibility gave 4.94 cm against 4.84 on redkitchen 300-599 (ours,
    benchmarks/results/tracking_ablation.md)."""

    def __post_init__(self) -> None:
        check_fields(self)


def visibility_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """IoU of two boolean visibility vectors; the shorter one is padded with False.
    Two empty sets give IoU 1 (nothing new seen)."""
    a, b = _pad_pair(a, b)
    inter = int((a & b).sum())
    union = int((a | b).sum())
    return 1.0 if union == 0 else inter / union


def overlap_coefficient(a: torch.Tensor, b: torch.Tensor) -> float:
    """|a & b| / min(|a|, |b|) (MonoGS window pruning); 0 when either set is empty."""
    a, b = _pad_pair(a, b)
    na, nb = int(a.sum()), int(b.sum())
    if min(na, nb) == 0:
        return 0.0
    return int((a & b).sum()) / min(na, nb)


def _pad_pair(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(a.numel(), b.numel())
    return fit_visibility(a, n), fit_visibility(b, n)


def fit_visibility(v: torch.Tensor, n: int) -> torch.Tensor:
    """A visibility vector as bool of length n: cut, or padded with False (Gaussians added
    after it was recorded were not visible then)."""
    v = v.reshape(-1).bool()[:n]
    if v.numel() == n:
        return v
    return torch.cat([v, torch.zeros(n - v.numel(), dtype=torch.bool, device=v.device)])


def relative_motion(world_to_cam_a: torch.Tensor, world_to_cam_b: torch.Tensor) -> tuple[float, float]:
    """(distance between camera centres in metres, relative rotation angle in radians)."""
    Ra, ta = world_to_cam_a[:3, :3].double(), world_to_cam_a[:3, 3].double()
    Rb, tb = world_to_cam_b[:3, :3].double(), world_to_cam_b[:3, 3].double()
    ca, cb = -Ra.T @ ta, -Rb.T @ tb
    dist = float((ca - cb).norm())
    cos = float(((Ra @ Rb.T).trace() - 1.0) / 2.0)
    angle = math.acos(max(-1.0, min(1.0, cos)))
    return dist, angle


@dataclass(frozen=True)
class KeyframeDecision:
    """Why a frame did or did not become a keyframe (logged and sent in events)."""

    is_keyframe: bool
    iou: float
    distance: float  # metres between camera centres (to the last keyframe)
    angle_deg: float
    reason: str  # "first" | "overlap" | "motion" | "interval" | "" (not a keyframe)


def decide(visible: torch.Tensor, world_to_cam: torch.Tensor, last_visible: torch.Tensor | None,
           last_world_to_cam: torch.Tensor | None, frames_since_last: int, median_depth: float,
           cfg: KeyframeConfig) -> KeyframeDecision:
    """Apply the keyframe rule to the current frame (see the module docstring)."""
    if last_visible is None or last_world_to_cam is None:
        return KeyframeDecision(True, 0.0, 0.0, 0.0, "first")
    iou = visibility_iou(visible, last_visible)
    dist, angle = relative_motion(world_to_cam, last_world_to_cam)
    deg = math.degrees(angle)
    scale = max(median_depth, 1e-6)
    if frames_since_last < cfg.min_interval:
        return KeyframeDecision(False, iou, dist, deg, "")
    if dist > cfg.max_translation * scale:
        return KeyframeDecision(True, iou, dist, deg, "motion")
    moved = dist > cfg.min_translation * scale or deg > cfg.min_rotation_deg
    if iou < cfg.overlap_tau and moved:
        return KeyframeDecision(True, iou, dist, deg, "overlap")
    if cfg.max_interval > 0 and frames_since_last >= cfg.max_interval:
        return KeyframeDecision(True, iou, dist, deg, "interval")
    return KeyframeDecision(False, iou, dist, deg, "")


@dataclass
class Keyframe:
    """One keyframe: its position in the processed sequence, the frame index, its pose (set at
    selection, refined by mapping while it is among the newest ``pose_window`` window keyframes)
    and its visibility vector."""

    position: int
    index: int
    world_to_cam: torch.Tensor  # [4, 4]
    visible: torch.Tensor  # [N_at_selection] bool, kept aligned with the map
    exposure: tuple[float, float] = (1.0, 0.0)
    """(gain, bias) tracking matched its colour to the map with (the map's colour is
    gain * observed + bias; (1, 0): none)."""


@dataclass
class KeyframeSet:
    """All keyframes plus the current window (positions into ``keyframes``)."""

    keyframes: list[Keyframe] = field(default_factory=list)
    window: list[int] = field(default_factory=list)  # ids into keyframes, newest first

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def last(self) -> Keyframe | None:
        return self.keyframes[-1] if self.keyframes else None

    def add(self, kf: Keyframe, cfg: KeyframeConfig) -> int:
        """Append a keyframe and update the window; returns its id."""
        self.keyframes.append(kf)
        kid = len(self.keyframes) - 1
        if cfg.window_rule == "covisibility":
            self.window = self._covisible_window(kid, cfg)
            return kid
        window = [kid] + [w for w in self.window]
        # MonoGS: drop window keyframes that hardly overlap the newest one (never the 2 newest).
        kept = window[:2] + [w for w in window[2:]
                             if overlap_coefficient(self.keyframes[w].visible, kf.visible) > cfg.cutoff]
        self.window = kept[: max(1, cfg.window_size)]
        return kid

    def _covisible_window(self, kid: int, cfg: KeyframeConfig) -> list[int]:
        """The new keyframe, the one before it, then the most co-visible older keyframes;
        newest first, so that the pose window (the first few) stays the most recent."""
        size = max(1, cfg.window_size)
        fixed = [i for i in (kid, kid - 1) if i >= 0][:size]
        new = self.keyframes[kid].visible
        scored = [(overlap_coefficient(self.keyframes[i].visible, new), i) for i in range(kid - 1)]
        chosen = [i for score, i in sorted(scored, key=lambda t: (-t[0], -t[1])) if score > cfg.cutoff]
        return fixed + sorted(chosen[: size - len(fixed)], reverse=True)

    def apply_keep(self, keep: torch.Tensor) -> None:
        """Pruning removed Gaussians: keep each visibility vector aligned with the map."""
        n = keep.numel()
        for kf in self.keyframes:
            v = fit_visibility(kf.visible, n)
            kf.visible = v[keep]

    def outside_window(self) -> list[int]:
        """Ids of the keyframes not in the window, oldest first."""
        return [i for i in range(len(self.keyframes)) if i not in self.window]

    def replay(self, count: int, generator: torch.Generator) -> list[int]:
        """Up to ``count`` random keyframe ids outside the window (MonoGS's extra views)."""
        outside = self.outside_window()
        if count <= 0 or not outside:
            return []
        perm = torch.randperm(len(outside), generator=generator)[:count]
        return [outside[int(i)] for i in perm]
