"""The semantic feature field (paper eq. 9-11): optimisation and decoding.

Each Gaussian carries f in R^N. After the geometry iterations of a mapping round the
features alone are optimised with their own Adam, rendering with ``render_features=True``
(the renderer detaches means, scales, opacities and the pose from the feature pass, so only
``features`` receives gradients).

Supervision comes from a :class:`gsffkit.structures.PriorSource`:

- kind ``"labels"`` (``--priors gt``, eq. 9): the first ``num_classes`` channels of the
  rendered feature map are logits; cross-entropy against the label image with void (0)
  ignored; labels are decoded with argmax over those channels (eq. 10). ``num_classes <= N``
  is required.
- kind ``"features"`` (hook for text/foundation-model priors, eq. 11): an L1 loss between a
  learned 1x1 decoder N -> M applied to the rendered map and the prior's HxWxM targets
  (weighted by ``confidence``). Not implemented yet: :func:`check_prior` rejects it with a
  clear error, and the decoder will live next to :func:`semantic_loss`.
- kind ``"none"`` / no prior: the feature pass is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from gsffkit.config import bounded, check_fields
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.render import Camera, RenderSettings, render
from gsffkit.errors import EngineError, PriorError, where


@dataclass(frozen=True)
class FeatureConfig:
    """Feature-field optimisation (the paper gives no schedule; values are ours, measured on
    the synthetic scene)."""

    enabled: bool = True
    """Run the feature pass when the prior provides supervision."""
    iterations: int = bounded(30, ge=0)
    """Feature-only iterations after each mapping round (ours)."""
    lr: float = bounded(0.05, ge=0)
    """Adam lr of the features (ours; the logits start at 0 and need to reach O(1-10))."""
    views_per_iteration: int = bounded(1, ge=0)
    """Labelled window views rendered per iteration: the current keyframe first, then a
    random one from the window each iteration (0 = all labelled views)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class FeatureStats:
    iterations: int
    renders: int
    final_loss: float


def check_prior(kind: str, num_classes: int, feature_dim: int) -> None:
    """Raise unless the prior kind is usable with an N = ``feature_dim`` feature field."""
    if kind in ("none", ""):
        return
    if kind == "labels":
        if num_classes > feature_dim:
            raise EngineError(f"the prior has {num_classes} classes but the feature field has only "
                              f"{feature_dim} channels; labels decode from the first num_classes channels, "
                              f"so raise feature_dim" + where(param="feature_dim"))
        if num_classes < 2:
            raise PriorError(f"a label prior needs at least 2 classes (void + 1), got {num_classes}"
                             + where(param="num_classes"))
        return
    if kind == "features":
        raise PriorError("feature priors (learned 1x1 decoder N->M with L1, paper eq. 11) are not "
                         "implemented yet; use --priors gt or none" + where(param="priors"))
    raise PriorError(f"unknown prior kind {kind!r} (labels | features | none)" + where(param="priors"))


def semantic_loss(feature_image: torch.Tensor, labels: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Cross-entropy of eq. 9 with void (0) ignored.

    Args:
        feature_image: [H, W, N] rendered features; channels [0, num_classes) are logits.
        labels: [H, W] integer class ids in [0, num_classes); 0 = void (ignored).
    Returns:
        Mean CE over the non-void pixels (0 when every pixel is void).
    """
    logits = feature_image[..., :num_classes].reshape(-1, num_classes)
    target = labels.reshape(-1).long()
    if not bool((target > 0).any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits, target, ignore_index=0)


def decode_labels(feature_image: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Eq. 10: class ids [...] int64 from [..., N] features, ``1 + argmax`` over channels
    ``1 .. num_classes - 1``. Void (0) is never predicted: training ignores void pixels, so the
    void channel is never a target, and the metrics ignore void ground truth. Ties (e.g. no
    Gaussian covers the pixel) go to class 1. Works on numpy arrays too. With
    ``num_classes < 2`` there is no class: everything decodes to void."""
    if num_classes < 2:
        if isinstance(feature_image, torch.Tensor):
            return torch.zeros(feature_image.shape[:-1], dtype=torch.int64, device=feature_image.device)
        return np.zeros(feature_image.shape[:-1], dtype=np.int64)
    return feature_image[..., 1:num_classes].argmax(-1) + 1


@dataclass(frozen=True)
class LabelledView:
    """A keyframe with labels, as the feature pass sees it."""

    intrinsics: object  # gsffkit.structures.Intrinsics
    world_to_cam: torch.Tensor
    labels: torch.Tensor  # [H, W] int64


def optimise_features(gmap: GaussianMap, views: Sequence[LabelledView], num_classes: int, cfg: FeatureConfig,
                      settings: RenderSettings, generator: torch.Generator) -> tuple[GaussianMap, FeatureStats]:
    """Optimise ``gmap.features`` alone on the labelled views (views[0] = current keyframe).
    The returned map shares every geometry tensor with ``gmap`` (bit-identical)."""
    if not cfg.enabled or not views or cfg.iterations <= 0 or len(gmap) == 0:
        return gmap, FeatureStats(0, 0, float("nan"))
    check_prior("labels", num_classes, gmap.feature_dim)
    feats = gmap.features.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([feats], lr=cfg.lr)
    means, log_scales = gmap.means.detach(), gmap.log_scales.detach()
    opac, colors = gmap.opacity_logits.detach(), gmap.colors.detach()
    renders, loss_val = 0, float("nan")
    n = len(views)
    for it in range(cfg.iterations):
        if cfg.views_per_iteration <= 0 or cfg.views_per_iteration >= n:
            chosen = list(range(n))
        elif it == 0:
            chosen = [0] + [int(i) + 1 for i in torch.randperm(n - 1, generator=generator)[: cfg.views_per_iteration - 1]]
        else:
            chosen = [int(i) for i in torch.randperm(n, generator=generator)[: cfg.views_per_iteration]]
        loss = feats.new_zeros(())
        for i in chosen:
            v = views[i]
            out = render(means, log_scales, opac, colors, Camera.from_intrinsics(v.intrinsics, v.world_to_cam),
                         features=feats, render_features=True, per_gaussian=False, settings=settings)
            loss = loss + semantic_loss(out.features, v.labels, num_classes)
            renders += 1
        loss = loss / len(chosen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_val = float(loss.detach())
    new = GaussianMap(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, feats.detach(), gmap.created_at)
    return new, FeatureStats(cfg.iterations, renders, loss_val)
