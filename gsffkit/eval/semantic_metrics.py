"""Semantic metrics from confusion matrices: mIoU, pixel accuracy, per-class IoU.

Rows are ground truth, columns are predictions; ``K = num_classes`` with ids in [0, K).
Pixels whose GT is ``ignore_index`` (0 = void) or outside [0, K) are not counted; predictions
outside [0, K) count as wrong (a column K collects them, so they still appear as misses).

Protocol flags (anchors.md 3.3):

- ``accumulate``: "global" sums one confusion matrix over every evaluated frame (SNI-SLAM's
  cumulative histograms); "per_frame_mean" computes the metric per frame and averages over
  frames (SGS-SLAM).
- ``classes``: "present" averages IoU over classes that occur in the GT (per frame for
  per_frame_mean); "all" over every non-ignored class with union > 0 (a class only predicted,
  never in the GT, counts with IoU 0).

Per-class IoU and the confusion matrix are always reported from the global matrix, so the
other protocol can be recomputed from the stored numbers.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from gsffkit.errors import EvalError


@dataclass(frozen=True)
class SemanticProtocol:
    accumulate: Literal["global", "per_frame_mean"] = "global"
    """Default global (SNI-SLAM's cumulative counts; GSFF says it follows SNI-SLAM)."""
    classes: Literal["present", "all"] = "present"
    """Default classes present in the GT (union > 0 by construction)."""
    ignore_index: int = 0
    """GT id not counted (0 = void, gsffkit convention)."""

    def describe(self) -> str:
        acc = "one confusion matrix over all frames" if self.accumulate == "global" else "mean over frames"
        cls = "classes present in GT" if self.classes == "present" else "all classes with union > 0"
        return f"mIoU: {acc}, {cls}, GT id {self.ignore_index} ignored"


def confusion(pred: np.ndarray, gt: np.ndarray, num_classes: int, ignore_index: int = 0) -> np.ndarray:
    """[K, K+1] int64 counts for one frame (column K: predictions outside [0, K))."""
    p = np.asarray(pred).reshape(-1).astype(np.int64)
    g = np.asarray(gt).reshape(-1).astype(np.int64)
    if p.shape != g.shape:
        raise EvalError(f"prediction has {p.size} pixels, GT {g.size} (param=labels)")
    if num_classes < 1:
        raise EvalError(f"num_classes must be >= 1, got {num_classes} (param=num_classes)")
    keep = (g >= 0) & (g < num_classes) & (g != ignore_index)
    p, g = p[keep], g[keep]
    p = np.where((p >= 0) & (p < num_classes), p, num_classes)
    return np.bincount(g * (num_classes + 1) + p, minlength=num_classes * (num_classes + 1)).reshape(
        num_classes, num_classes + 1)


class ConfusionAccumulator:
    """Collects one confusion matrix per frame; ``result(protocol)`` computes the metrics."""

    def __init__(self, num_classes: int, ignore_index: int = 0):
        self.num_classes = int(num_classes)
        self.ignore_index = int(ignore_index)
        self.frames: list[np.ndarray] = []

    def update(self, pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
        cm = confusion(pred, gt, self.num_classes, self.ignore_index)
        self.frames.append(cm)
        return cm

    @property
    def total(self) -> np.ndarray:
        if not self.frames:
            return np.zeros((self.num_classes, self.num_classes + 1), dtype=np.int64)
        return np.sum(self.frames, axis=0)

    def result(self, protocol: SemanticProtocol = SemanticProtocol(), class_names=()) -> "SemanticResult":
        return semantic_metrics(self.frames, self.num_classes, protocol, class_names)


def _iou(cm: np.ndarray, ignore: int):
    """Per-class IoU (nan where union 0), GT counts, union; over the square part + misses."""
    K = cm.shape[0]
    tp = np.diag(cm[:, :K]).astype(np.float64)
    gt_count = cm.sum(1).astype(np.float64)
    pred_count = cm[:, :K].sum(0).astype(np.float64)  # predictions on counted (non-void GT) pixels
    union = gt_count + pred_count - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
    if 0 <= ignore < K:
        iou[ignore] = np.nan
    return iou, gt_count, union


def _frame_metrics(cm: np.ndarray, protocol: SemanticProtocol):
    K = cm.shape[0]
    iou, gt_count, union = _iou(cm, protocol.ignore_index)
    cls = np.arange(K) != protocol.ignore_index
    sel = cls & ((gt_count > 0) if protocol.classes == "present" else (union > 0))
    miou = float(np.mean(iou[sel])) if sel.any() else float("nan")
    total = cm.sum()
    acc = float(np.trace(cm[:, :K]) / total) if total > 0 else float("nan")
    return miou, acc, sel


@dataclass(frozen=True)
class SemanticResult:
    miou: float  # in [0, 1]
    pixel_accuracy: float  # in [0, 1]
    per_class_iou: dict[int, float]  # from the global matrix; classes with union > 0 only
    classes_used: tuple[int, ...]  # classes entering mIoU (global) / in any frame (per_frame_mean)
    protocol: SemanticProtocol
    num_frames: int
    num_pixels: int  # counted (non-void) GT pixels
    confusion: np.ndarray = field(repr=False)  # [K, K+1] global
    class_names: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        return {
            "miou": self.miou, "miou_percent": 100.0 * self.miou,
            "pixel_accuracy": self.pixel_accuracy, "pixel_accuracy_percent": 100.0 * self.pixel_accuracy,
            "per_class_iou": {str(k): v for k, v in self.per_class_iou.items()},
            "class_names": list(self.class_names), "classes_used": list(self.classes_used),
            "protocol": dataclasses.asdict(self.protocol), "description": self.protocol.describe(),
            "num_frames": self.num_frames, "num_pixels": self.num_pixels,
            "confusion": self.confusion.tolist(),
            "confusion_layout": "rows GT id 0..K-1, columns predicted id 0..K-1 then 'other'",
        }


def semantic_metrics(frames: list[np.ndarray], num_classes: int,
                     protocol: SemanticProtocol = SemanticProtocol(), class_names=()) -> SemanticResult:
    """Metrics from per-frame confusion matrices ([K, K+1] each, from :func:`confusion`)."""
    if protocol.accumulate not in ("global", "per_frame_mean"):
        raise EvalError(f"unknown accumulate '{protocol.accumulate}' (param=accumulate; global|per_frame_mean)")
    if protocol.classes not in ("present", "all"):
        raise EvalError(f"unknown classes '{protocol.classes}' (param=classes; present|all)")
    if not frames:
        raise EvalError("no frame to compute semantic metrics on (param=frames)")
    total = np.sum(frames, axis=0)
    if int(total.sum()) == 0:
        raise EvalError("no labelled (non-void) GT pixel in the evaluated frames (param=labels)")
    if protocol.accumulate == "global":
        miou, acc, sel = _frame_metrics(total, protocol)
        used = tuple(int(c) for c in np.flatnonzero(sel))
    else:
        mious, accs, used_set = [], [], set()
        for cm in frames:
            if cm.sum() == 0:
                continue  # a frame with only void GT carries no information
            m, a, sel = _frame_metrics(cm, protocol)
            mious.append(m)
            accs.append(a)
            used_set.update(int(c) for c in np.flatnonzero(sel))
        miou, acc, used = float(np.mean(mious)), float(np.mean(accs)), tuple(sorted(used_set))
    iou, _, union = _iou(total, protocol.ignore_index)
    per_class = {int(c): float(iou[c]) for c in range(num_classes)
                 if c != protocol.ignore_index and union[c] > 0}
    return SemanticResult(miou=miou, pixel_accuracy=acc, per_class_iou=per_class, classes_used=used,
                          protocol=protocol, num_frames=len(frames), num_pixels=int(total.sum()),
                          confusion=total, class_names=tuple(class_names))


def decode_labels(features, num_classes: int):
    """Class ids from features [..., F] (torch tensor or numpy array) by the engine's rule
    (:func:`gsffkit.engine.features.decode_labels`: ``1 + argmax`` over channels
    ``1 .. num_classes - 1``; void is never predicted, ties go to class 1), after checking the
    inputs: ``num_classes < 2`` (no class to predict) or fewer feature channels than classes
    raise :class:`EvalError`.
    """
    from gsffkit.engine.features import decode_labels as engine_decode

    if num_classes < 2:
        raise EvalError(f"decoding labels needs num_classes >= 2 (void + one class), got {num_classes}"
                        " (param=num_classes)")
    if features.shape[-1] < num_classes:
        raise EvalError(f"features have {features.shape[-1]} channels < num_classes {num_classes}"
                        " (param=feature_dim)")
    return engine_decode(features, num_classes)
