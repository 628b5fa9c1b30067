"""Label priors through the cache: ``gt``, ``noisy`` and ``sparse`` (kind "labels").

``noisy`` and ``sparse`` follow Semantic-NeRF's label-denoising and sparse-label protocols on the
sequence's ground-truth labels, seeded per frame (``default_rng([seed, position])``), so a
resumed or partial build gives the same labels as a full one:

- noisy, ``mode=pixel``: a fraction ``ratio`` of the labelled (non-void) pixels of every frame
  gets a uniformly drawn *other* class; ``mode=region``: the same for a fraction of the
  connected regions of each class (whole regions relabelled).
- sparse: labels on a fraction ``frames`` of the prior frames (evenly spaced: position
  floor(k / frames)), and on those a random fraction ``pixels`` of the labelled pixels; the
  others are ignored (void). Frames without labels give no prior (the engine skips them).

Every provider here stores one mask per class present (label index = class id), so reading a
cache back gives the label image exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from gsffkit.config import bounded, check_fields, from_dict, to_dict
from gsffkit.errors import PriorError, where
from gsffkit.priors.cache import MaskFrame, frame_table, masks_from_labels
from gsffkit.structures import FrameSource


def num_classes_of(source: FrameSource) -> int:
    """The sequence's class count (metadata), else the largest id in the first 10 labelled frames + 1
    (the rule ``--priors gt`` has always used)."""
    info = source.info
    if info.num_classes:
        return int(info.num_classes)
    seen = 0
    for i in range(min(len(source), 10)):
        lab = source[i].labels
        if lab is not None and np.asarray(lab).size:
            seen = max(seen, int(np.asarray(lab).max()))
    return seen + 1


def require_labels(source: FrameSource, kind: str) -> None:
    info = source.info
    if not info.has_labels:
        raise PriorError(f"sequence {info.dataset}/{info.name} has no ground-truth labels, which --priors {kind} "
                         f"needs; use --priors none or text" + where(param="priors"))


@dataclass(frozen=True)
class GtOptions:
    every: int = bounded(1, ge=1)
    """Prior on every k-th frame (1: all; OVO-SLAM segments every 10th); the others use the nearest."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class NoisyOptions:
    ratio: float = bounded(0.3, ge=0.0, le=1.0)
    """Fraction of labelled pixels (or regions) relabelled; 0.3 as in the issue's goal (Semantic-NeRF sweeps 0-0.9)."""
    mode: str = "pixel"
    """pixel | region (Semantic-NeRF's pixel-wise and region-wise denoising)."""
    seed: int = bounded(0, ge=0)
    every: int = bounded(1, ge=1)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.mode not in ("pixel", "region"):
            raise PriorError(f"noisy mode {self.mode!r} is not pixel or region" + where(param="mode"))


@dataclass(frozen=True)
class SparseOptions:
    frames: float = bounded(0.1, gt=0.0, le=1.0)
    """Fraction of prior frames with labels (Semantic-NeRF's sparse-label protocol; 0.1 as in the issue)."""
    pixels: float = bounded(1.0, gt=0.0, le=1.0)
    """Fraction of labelled pixels kept on those frames (partial labels)."""
    seed: int = bounded(0, ge=0)
    every: int = bounded(1, ge=1)

    def __post_init__(self) -> None:
        check_fields(self)


def parse_options(cls, options: dict[str, Any], kind: str):
    try:
        return from_dict(cls, dict(options))
    except PriorError:
        raise
    except Exception as exc:  # ConfigError from from_dict: name the provider's option
        raise PriorError(f"--priors {kind}: {exc}") from None


class LabelProducer:
    """gt / noisy / sparse over a FrameSource's labels."""

    output = "labels"

    def __init__(self, kind: str, source: FrameSource, options):
        require_labels(source, kind)
        self.kind = kind
        self.source = source
        self.options = options
        self.every = int(options.every)
        self.num_classes = num_classes_of(source)
        if self.num_classes < 2:
            raise PriorError(f"a label prior needs at least 2 classes (void + 1), got {self.num_classes}"
                             + where(param="num_classes"))
        self._table = frame_table(source)

    def key(self) -> dict[str, Any]:
        return {"options": to_dict(self.options), "num_classes": self.num_classes}

    def prepare(self) -> None:
        return None

    def meta(self) -> dict[str, Any]:
        return {"num_classes": self.num_classes, "feature_dim": 0}

    def vocabulary(self):
        names = tuple(self.source.info.class_names)
        if len(names) != self.num_classes:
            names = tuple(f"class {i}" for i in range(self.num_classes)) if not names else names
        return names, None, ""

    def plan(self) -> list[tuple[int, bool]]:
        grid = list(range(0, len(self.source), self.every))
        chosen = set(grid)
        if self.kind == "sparse":
            f = float(self.options.frames)
            chosen = {grid[min(int(math.floor(k / f)), len(grid) - 1)] for k in range(int(math.ceil(len(grid) * f)))}
        return [(p, p in chosen and self._table[p]["has_labels"]) for p in grid]

    def compute(self, positions: list[int]) -> Iterator[tuple[int, MaskFrame]]:
        for pos in positions:
            frame = self.source[pos]
            labels = np.asarray(frame.labels)
            if labels.size and int(labels.max()) >= self.num_classes:
                raise PriorError(f"label id {int(labels.max())} >= num_classes {self.num_classes}"
                                 + where(frame=frame.index, param="labels"))
            rng = np.random.default_rng([int(getattr(self.options, "seed", 0)), pos])
            if self.kind == "noisy":
                labels = corrupt(labels, self.num_classes, self.options.ratio, self.options.mode, rng)
            elif self.kind == "sparse" and self.options.pixels < 1.0:
                labels = keep_pixels(labels, self.options.pixels, rng)
            yield pos, masks_from_labels(labels)


def _other_class(current: np.ndarray, num_classes: int, rng: np.random.Generator) -> np.ndarray:
    """A uniformly drawn class in [1, num_classes) different from ``current`` (per element)."""
    if num_classes <= 2:
        return current.copy()
    draw = rng.integers(1, num_classes - 1, size=current.shape)
    return np.where(draw >= current, draw + 1, draw).astype(current.dtype)


def corrupt(labels: np.ndarray, num_classes: int, ratio: float, mode: str, rng: np.random.Generator) -> np.ndarray:
    """Relabel ``ratio`` of the labelled pixels (mode pixel) or of the class regions (mode region)."""
    out = np.array(labels, dtype=np.int32, copy=True)
    if ratio <= 0:
        return out
    if mode == "pixel":
        idx = np.flatnonzero(out > 0)
        pick = rng.choice(idx, size=int(round(ratio * idx.size)), replace=False) if idx.size else idx
        flat = out.reshape(-1)
        flat[pick] = _other_class(flat[pick], num_classes, rng)
        return out
    import cv2

    regions = []
    for c in np.unique(out[out > 0]):
        n, comp = cv2.connectedComponents((out == c).astype(np.uint8), connectivity=8)
        regions += [(int(c), comp == k) for k in range(1, n)]
    k = int(round(ratio * len(regions)))
    for j in rng.choice(len(regions), size=k, replace=False) if k else []:
        c, mask = regions[j]
        out[mask] = int(_other_class(np.array([c]), num_classes, rng)[0])
    return out


def keep_pixels(labels: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Keep a random ``fraction`` of the labelled pixels; the rest become -1 (ignored)."""
    out = np.array(labels, dtype=np.int32, copy=True)
    idx = np.flatnonzero(out > 0)
    drop = rng.choice(idx, size=idx.size - int(round(fraction * idx.size)), replace=False) if idx.size else idx
    out.reshape(-1)[drop] = -1
    return out


def gt_producer(source: FrameSource, **options) -> LabelProducer:
    return LabelProducer("gt", source, parse_options(GtOptions, options, "gt"))


def noisy_producer(source: FrameSource, **options) -> LabelProducer:
    return LabelProducer("noisy", source, parse_options(NoisyOptions, options, "noisy"))


def sparse_producer(source: FrameSource, **options) -> LabelProducer:
    return LabelProducer("sparse", source, parse_options(SparseOptions, options, "sparse"))


__all__ = ["GtOptions", "LabelProducer", "NoisyOptions", "SparseOptions", "corrupt", "gt_producer", "keep_pixels",
           "noisy_producer", "num_classes_of", "sparse_producer"]
