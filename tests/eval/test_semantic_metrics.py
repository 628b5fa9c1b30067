"""Confusion-matrix mIoU / accuracy against hand-computed values, for every protocol flag."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsffkit.errors import EvalError
from gsffkit.eval import ConfusionAccumulator, SemanticProtocol, confusion, decode_labels

# K = 4 (0 void, classes 1..3)
GT1 = np.array([[0, 1, 1, 2], [1, 1, 2, 2]])
PR1 = np.array([[3, 1, 2, 2], [1, 1, 2, 1]])
# frame 1, void pixel ignored: class 1: gt 4 px, pred-on-counted 4 (cols), tp 3 -> IoU 3/5
#                               class 2: gt 3, pred 3, tp 2 -> IoU 2/4; class 3 never predicted on counted px
GT2 = np.array([[3, 3, 0, 0]])
PR2 = np.array([[3, 1, 2, 3]])
# frame 2: class 3: gt 2, pred 1 (counted), tp 1 -> 1/2; class 1: gt 0, pred 1 -> IoU 0 (union 1)


def test_confusion_ignores_void_and_counts_out_of_range_predictions():
    cm = confusion(np.array([1, 2, 7, 1]), np.array([1, 0, 2, 2]), 3)
    # gt 0 dropped; pred 7 -> "other" column 3
    expected = np.zeros((3, 4), np.int64)
    expected[1, 1] = 1
    expected[2, 3] = 1
    expected[2, 1] = 1
    np.testing.assert_array_equal(cm, expected)


def test_global_present_classes():
    acc = ConfusionAccumulator(4)
    acc.update(PR1, GT1)
    acc.update(PR2, GT2)
    r = acc.result(SemanticProtocol(accumulate="global", classes="present"))
    # totals over both frames: class 1: tp 3, gt 4, pred 4+1 -> 3/6; class 2: 2/4; class 3: tp 1, gt 2, pred 1 -> 1/2
    assert r.per_class_iou == pytest.approx({1: 3 / 6, 2: 2 / 4, 3: 1 / 2})
    assert r.miou == pytest.approx((0.5 + 0.5 + 0.5) / 3)
    assert r.pixel_accuracy == pytest.approx((3 + 2 + 1) / 9)
    assert r.classes_used == (1, 2, 3) and r.num_pixels == 9 and r.num_frames == 2


def test_per_frame_mean_present_vs_all():
    acc = ConfusionAccumulator(4)
    acc.update(PR1, GT1)
    acc.update(PR2, GT2)
    present = acc.result(SemanticProtocol(accumulate="per_frame_mean", classes="present"))
    f1 = (3 / 5 + 2 / 4) / 2  # classes 1, 2 present in frame 1
    f2 = 1 / 2  # only class 3 present in frame 2
    assert present.miou == pytest.approx((f1 + f2) / 2)
    assert present.pixel_accuracy == pytest.approx((5 / 7 + 1 / 2) / 2)
    allc = acc.result(SemanticProtocol(accumulate="per_frame_mean", classes="all"))
    # frame 2 also counts class 1 (predicted, absent: IoU 0); frame 1 has no class-3 union
    assert allc.miou == pytest.approx((f1 + (1 / 2 + 0.0) / 2) / 2)


def test_all_classes_includes_predicted_only_class_globally():
    acc = ConfusionAccumulator(4)
    acc.update(np.array([1, 1, 3]), np.array([1, 1, 1]))
    assert acc.result(SemanticProtocol(classes="present")).miou == pytest.approx(2 / 3)
    assert acc.result(SemanticProtocol(classes="all")).miou == pytest.approx((2 / 3 + 0) / 2)


def test_only_void_gt_is_an_error():
    acc = ConfusionAccumulator(3)
    acc.update(np.array([1, 2]), np.array([0, 0]))
    with pytest.raises(EvalError, match="no labelled"):
        acc.result()


def test_decode_labels_never_predicts_void():
    f = torch.tensor([[9.0, 1.0, 2.0, 0.0, 5.0], [9.0, 3.0, 2.0, 1.0, 5.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    # channels beyond num_classes (index 4) are not logits; void channel 0 is skipped
    assert decode_labels(f, 4).tolist() == [2, 1, 1]
    assert decode_labels(f.numpy(), 4).tolist() == [2, 1, 1]
    with pytest.raises(EvalError):
        decode_labels(f, 6)
