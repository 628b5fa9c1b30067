"""The ``gt`` and ``none`` prior providers.

``gt`` serves the dataset's own label images (int32 HxW, 0 = void) as kind "labels";
``num_classes`` comes from the sequence's metadata (ids are in [0, num_classes)) or, when
that is 0, from the largest label id seen in the first frames + 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsffkit.errors import PriorError, where
from gsffkit.structures import FrameSource, PriorFrame


@dataclass
class NoPriors:
    """No semantic supervision (``--priors none``): the engine skips the feature pass."""

    kind: str = "none"
    num_classes: int = 0
    feature_dim: int = 0

    def get(self, index: int) -> PriorFrame | None:
        return None


class GtLabelPriors:
    """Ground-truth labels of a FrameSource, looked up by frame index (``Frame.index``)."""

    kind = "labels"
    feature_dim = 0

    def __init__(self, source: FrameSource, num_classes: int):
        self._source = source
        self._positions: dict[int, int] | None = None  # frame index -> position, when they differ
        self.num_classes = int(num_classes)

    def _frame(self, index: int):
        if self._positions is None and 0 <= index < len(self._source):
            frame = self._source[index]
            if frame.index == index:
                return frame
        if self._positions is None:
            self._positions = {self._source[i].index: i for i in range(len(self._source))}
        if index not in self._positions:
            raise PriorError(f"no frame with index {index} in the prior's source" + where(frame=index))
        return self._source[self._positions[index]]

    def get(self, index: int) -> PriorFrame | None:
        frame = self._frame(index)
        if frame.labels is None:
            return None
        labels = np.asarray(frame.labels)
        if labels.size and int(labels.max()) >= self.num_classes:
            raise PriorError(f"label id {int(labels.max())} >= num_classes {self.num_classes}"
                             + where(frame=index, param="labels"))
        return PriorFrame(index=index, labels=labels.astype(np.int32, copy=False))


def gt_priors(source: FrameSource, num_classes: int | None = None) -> GtLabelPriors:
    """``--priors gt``: fails when the sequence has no labels."""
    info = getattr(source, "info", None)
    if info is not None and not info.has_labels:
        raise PriorError(f"sequence {info.dataset}/{info.name} has no ground-truth labels; "
                         f"use --priors none" + where(param="priors"))
    k = num_classes or (info.num_classes if info is not None else 0)
    if not k:
        seen = 0
        for i in range(min(len(source), 10)):
            lab = source[i].labels
            if lab is not None and np.asarray(lab).size:
                seen = max(seen, int(np.asarray(lab).max()))
        k = seen + 1
    return GtLabelPriors(source, int(k))


def no_priors(source: FrameSource | None = None) -> NoPriors:
    """``--priors none``."""
    return NoPriors()
