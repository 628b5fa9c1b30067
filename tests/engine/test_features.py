"""Feature-field optimisation (eq. 9) and decoding (eq. 10)."""

from __future__ import annotations

import math

import pytest
import torch

from gsffkit.engine import features as feat
from gsffkit.engine import mapping
from gsffkit.engine.features import FeatureConfig, LabelledView
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.mapping import MappingConfig
from gsffkit.engine.render import RenderSettings
from gsffkit.errors import EngineError, PriorError
from gsffkit.structures import Intrinsics

INTR = Intrinsics(30.0, 30.0, 12.0, 8.0, 24, 16)
SETTINGS = RenderSettings()


def toy_map(feature_dim: int = 4) -> tuple[GaussianMap, torch.Tensor]:
    H, W = INTR.height, INTR.width
    rgb = torch.full((H, W, 3), 0.5)
    depth = torch.full((H, W), 2.0)
    gmap, _ = mapping.grow(GaussianMap.empty(feature_dim), rgb, depth, INTR, torch.eye(4), None,
                           MappingConfig(rho_pc=1.0, init_opacity_logit=3.0), torch.Generator().manual_seed(0), 0)
    labels = torch.ones(H, W, dtype=torch.int64)
    labels[:, W // 2:] = 2  # class 1 left, class 2 right
    labels[0, :] = 0  # a void row: ignored
    return gmap, labels


def test_semantic_loss_ignores_void_hand_computed():
    logits = torch.tensor([[[2.0, 0.0, 1.0], [0.0, 3.0, 0.0]]])  # [1, 2, 3]
    labels = torch.tensor([[0, 1]])  # first pixel void
    expected = -math.log(math.exp(3.0) / (math.exp(0.0) + math.exp(3.0) + math.exp(0.0)))
    assert float(feat.semantic_loss(logits, labels, 3)) == pytest.approx(expected)
    assert float(feat.semantic_loss(logits, torch.zeros(1, 2, dtype=torch.int64), 3)) == 0.0


def test_decode_uses_first_num_classes_channels_and_never_void():
    f = torch.tensor([[0.1, 0.9, 0.2, 5.0]])  # channel 3 is beyond num_classes
    assert feat.decode_labels(f, 3).tolist() == [1]
    assert feat.decode_labels(f, 4).tolist() == [3]
    g = torch.tensor([[9.0, 0.2, 0.7], [9.0, 0.0, 0.0]])  # void logit highest: still a class; tie -> 1
    assert feat.decode_labels(g, 3).tolist() == [2, 1]
    assert feat.decode_labels(g.numpy(), 3).tolist() == [2, 1]
    assert feat.decode_labels(g, 1).tolist() == [0, 0]  # no class channels: void


def test_two_class_toy_learns_labels_and_leaves_geometry_bit_identical():
    gmap, labels = toy_map()
    geom_before = {k: v.clone() for k, v in gmap.tensors().items() if k != "features"}
    view = LabelledView(INTR, torch.eye(4), labels)
    cfg = FeatureConfig(iterations=20, lr=0.2)
    new, stats = feat.optimise_features(gmap, [view], 3, cfg, SETTINGS, torch.Generator().manual_seed(0))
    assert stats.renders == 20 and stats.final_loss < 0.2
    for k, v in geom_before.items():
        assert torch.equal(getattr(new, k), v), k  # geometry untouched, bit for bit
    out = mapping.render_map(new, INTR, torch.eye(4), SETTINGS, render_features=True)
    pred = feat.decode_labels(out.features, 3)
    W = INTR.width
    inner = torch.zeros_like(labels, dtype=torch.bool)
    inner[2:-2, 2:W // 2 - 2] = True
    inner[2:-2, W // 2 + 2:-2] = True
    assert torch.equal(pred[inner], labels[inner])
    assert not torch.equal(new.features, gmap.features)


def test_more_classes_than_feature_channels_is_an_error():
    gmap, labels = toy_map(feature_dim=2)
    with pytest.raises(EngineError, match="feature_dim"):
        feat.optimise_features(gmap, [LabelledView(INTR, torch.eye(4), labels)], 3, FeatureConfig(), SETTINGS,
                               torch.Generator())


def test_check_prior_kinds():
    feat.check_prior("none", 0, 16)
    feat.check_prior("labels", 16, 16)
    feat.check_prior("features", 0, 16, 384)
    with pytest.raises(PriorError, match="feature_dim M >= 1"):
        feat.check_prior("features", 0, 16, 0)
    with pytest.raises(PriorError, match="unknown prior kind"):
        feat.check_prior("magic", 0, 16)


def test_disabled_feature_pass_is_a_no_op():
    gmap, labels = toy_map()
    new, stats = feat.optimise_features(gmap, [LabelledView(INTR, torch.eye(4), labels)], 3,
                                        FeatureConfig(enabled=False), SETTINGS, torch.Generator())
    assert new is gmap and stats.renders == 0
