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
- kind ``"features"`` (text / foundation-model priors, eq. 11): a learned 1x1 decoder o(.)
  N -> M (:class:`FeatureDecoder`, weight [M, N] + bias [M]) maps the rendered N-dim map to
  M dims; the loss is the L1 to the prior's HxWxM targets, weighted per pixel by
  ``confidence`` (0 = ignored) and averaged over channels and weighted pixels
  (:func:`feature_loss`). The features get a fresh Adam each round (as for labels); the
  decoder keeps its own Adam moments across rounds and is checkpointed with them, so a resumed
  run continues bit for bit. A prior at another resolution than the frame is used at its own
  resolution when it is not larger (the render uses resized intrinsics), else resampled to the
  frame's (bilinear, antialiased) (:func:`feature_view`).
- kind ``"none"`` / no prior: the feature pass is skipped.

Labels from a feature prior (eq. 12): p(l|x) = softmax_l(o(f(x)) . q(l)) over the prior's
vocabulary embeddings q (L2-normalised rows), for rendered maps (:func:`vocabulary_logits` on
the decoded map) and per Gaussian (decode each Gaussian's f). Vocabulary entry i is mapped to
a dataset class id by its name (:func:`vocabulary_class_ids`): names are compared after
lower-casing and turning ``_``/``-`` into spaces; an entry without a matching class name, or
matching void (id 0), is never predicted when labels are scored against the dataset's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from gsffkit.config import bounded, check_fields
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.render import Camera, RenderSettings, render
from gsffkit.errors import EngineError, PriorError, where
from gsffkit.structures import Intrinsics, PriorFrame, Vocabulary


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
    decoder_lr: float = bounded(0.05, ge=0)
    """Adam lr of the 1x1 decoder o(.) of feature priors (eq. 11; the paper gives none). Ours,
    measured on the synthetic room (160x120, 20 frames, cpu preset, targets = the class names'
    384-d MiniLM embeddings, eq. 12 mIoU on every 5th frame): 0.01 -> 62 %, 0.05 -> 93 %,
    0.1 -> 92 %."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class FeatureStats:
    iterations: int
    renders: int
    final_loss: float


def check_prior(kind: str, num_classes: int, feature_dim: int, prior_dim: int = 0) -> None:
    """Raise unless the prior kind is usable with an N = ``feature_dim`` feature field
    (``prior_dim``: M of a feature prior)."""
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
        if prior_dim < 1:
            raise PriorError(f"a feature prior needs feature_dim M >= 1, got {prior_dim}" + where(param="feature_dim"))
        if feature_dim < 1:
            raise EngineError("a feature prior needs a feature field: feature_dim is 0" + where(param="feature_dim"))
        return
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


def _choose_views(it: int, n: int, cfg: FeatureConfig, generator: torch.Generator) -> list[int]:
    """Views of iteration ``it``: all, or the current keyframe (0) first then random ones."""
    if cfg.views_per_iteration <= 0 or cfg.views_per_iteration >= n:
        return list(range(n))
    if it == 0:
        return [0] + [int(i) + 1 for i in torch.randperm(n - 1, generator=generator)[: cfg.views_per_iteration - 1]]
    return [int(i) for i in torch.randperm(n, generator=generator)[: cfg.views_per_iteration]]


@dataclass(frozen=True)
class LabelledView:
    """A keyframe with labels, as the feature pass sees it."""

    intrinsics: object  # gsffkit.structures.Intrinsics
    world_to_cam: torch.Tensor
    labels: torch.Tensor  # [H, W] int64


def _mean_view_loss(gmap: GaussianMap, feats: torch.Tensor, views: Sequence, settings: RenderSettings,
                    loss_of: Callable[[torch.Tensor, object], torch.Tensor]) -> torch.Tensor:
    """Mean over ``views`` of ``loss_of(rendered feature map, view)``, rendering ``feats`` over
    the map's frozen geometry (the feature pass of eq. 9 and eq. 11 alike)."""
    means, log_scales = gmap.means.detach(), gmap.log_scales.detach()
    opac, colors = gmap.opacity_logits.detach(), gmap.colors.detach()
    loss = feats.new_zeros(())
    for v in views:
        out = render(means, log_scales, opac, colors, Camera.from_intrinsics(v.intrinsics, v.world_to_cam),
                     features=feats, render_features=True, per_gaussian=False, settings=settings)
        loss = loss + loss_of(out.features, v)
    return loss / len(views)


def optimise_features(gmap: GaussianMap, views: Sequence[LabelledView], num_classes: int, cfg: FeatureConfig,
                      settings: RenderSettings, generator: torch.Generator) -> tuple[GaussianMap, FeatureStats]:
    """Optimise ``gmap.features`` alone on the labelled views (views[0] = current keyframe).
    The returned map shares every geometry tensor with ``gmap`` (bit-identical)."""
    if not cfg.enabled or not views or cfg.iterations <= 0 or len(gmap) == 0:
        return gmap, FeatureStats(0, 0, float("nan"))
    check_prior("labels", num_classes, gmap.feature_dim)
    feats = gmap.features.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([feats], lr=cfg.lr)
    renders, loss_val = 0, float("nan")
    n = len(views)
    for it in range(cfg.iterations):
        chosen = _choose_views(it, n, cfg, generator)
        loss = _mean_view_loss(gmap, feats, [views[i] for i in chosen], settings,
                               lambda f, v: semantic_loss(f, v.labels, num_classes))
        renders += len(chosen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_val = float(loss.detach())
    new = GaussianMap(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, feats.detach(), gmap.created_at)
    return new, FeatureStats(cfg.iterations, renders, loss_val)


# ----------------------------------------------------------------------------- feature priors (eq. 11-12)
DECODER_ADAM_KEYS = ("exp_avg_weight", "exp_avg_sq_weight", "exp_avg_bias", "exp_avg_sq_bias", "step")


@dataclass
class FeatureDecoder:
    """o(.) of eq. 11: the 1x1 convolution N -> M applied per pixel (or per Gaussian).

    ``weight`` [M, N], ``bias`` [M]; ``adam`` holds its Adam moments (keys
    :data:`DECODER_ADAM_KEYS`; empty before the first step), kept across mapping rounds and
    checkpointed; ``vocabulary`` is the prior's (what eq. 12 decodes against), or None.
    """

    weight: torch.Tensor
    bias: torch.Tensor
    adam: dict[str, torch.Tensor]
    vocabulary: Vocabulary | None = None

    @property
    def in_dim(self) -> int:
        return int(self.weight.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.weight.shape[0])

    def __call__(self, features: torch.Tensor) -> torch.Tensor:
        """[..., N] -> [..., M]."""
        return decode_features(features, self.weight, self.bias)

    @classmethod
    def new(cls, in_dim: int, out_dim: int, seed: int, *, device=None, dtype=torch.float32,
            vocabulary: Vocabulary | None = None) -> "FeatureDecoder":
        """Weight ~ N(0, 1/N) from its own generator seeded with ``seed`` (the run's shared
        generator is not drawn from), bias 0."""
        g = torch.Generator(device="cpu")
        g.manual_seed(int(seed))
        w = torch.randn(out_dim, in_dim, generator=g, dtype=torch.float64) / max(in_dim, 1) ** 0.5
        return cls(w.to(device=device, dtype=dtype), torch.zeros(out_dim, device=device, dtype=dtype), {}, vocabulary)

    def tensors(self) -> dict[str, torch.Tensor]:
        """What the checkpoint stores (vocabulary embeddings included when there is one)."""
        d = {"weight": self.weight, "bias": self.bias, **self.adam}
        if self.vocabulary is not None:
            d["vocabulary_embeddings"] = torch.as_tensor(np.ascontiguousarray(self.vocabulary.embeddings,
                                                                              dtype=np.float32))
        return {k: v.detach().contiguous().cpu() for k, v in d.items()}

    @classmethod
    def from_tensors(cls, d: dict[str, torch.Tensor], names: Sequence[str] | None = None, encoder: str = "",
                     device=None) -> "FeatureDecoder":
        vocab = None
        if names is not None and "vocabulary_embeddings" in d:
            vocab = Vocabulary(tuple(names), d["vocabulary_embeddings"].numpy().astype(np.float32), encoder)
        adam = {k: d[k].to(device) if k != "step" else d[k] for k in DECODER_ADAM_KEYS if k in d}
        return cls(d["weight"].to(device), d["bias"].to(device), adam, vocab)


def decode_features(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """o(f) = f W^T + b over the last axis ([..., N] -> [..., M])."""
    return features @ weight.transpose(0, 1) + bias


def feature_loss(decoded: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor | None) -> torch.Tensor:
    """Eq. 11: sum_p c_p |o(f_p) - t_p|_1 / (M sum_p c_p); 0 when every weight is 0.

    Args:
        decoded: [H, W, M] decoded rendered features; target: [H, W, M]; confidence: [H, W] in
        [0, 1] (None: all ones).
    """
    l1 = (decoded - target).abs().mean(-1)
    if confidence is None:
        return l1.mean()
    total = confidence.sum()
    if not bool(total > 0):
        return decoded.sum() * 0.0
    return (l1 * confidence).sum() / total


@dataclass(frozen=True)
class FeatureView:
    """A keyframe with a feature prior, as the feature pass sees it (intrinsics of the target's
    resolution)."""

    intrinsics: Intrinsics
    world_to_cam: torch.Tensor
    target: torch.Tensor  # [h, w, M] float32
    confidence: torch.Tensor | None  # [h, w] in [0, 1], or None


def feature_view(prior: PriorFrame, intrinsics: Intrinsics, world_to_cam: torch.Tensor, prior_dim: int,
                 device=None) -> FeatureView | None:
    """The :class:`FeatureView` of one prior frame (None when it carries no features).

    A prior of at most the frame's size in both axes is used as it is and rendered at its own
    resolution (intrinsics via ``Intrinsics.resized``); a larger one is resampled to the
    frame's size (bilinear with antialiasing, confidence alike). Bad shapes, dtypes or values
    are one-line :class:`PriorError` naming the frame.
    """
    if prior.features is None:
        return None
    frame = int(prior.index)
    f = np.asarray(prior.features)
    if f.ndim != 3 or f.shape[2] != prior_dim:
        raise PriorError(f"prior features have shape {f.shape}, expected HxWx{prior_dim}" + where(frame=frame,
                                                                                                     param="features"))
    if not np.issubdtype(f.dtype, np.floating):
        raise PriorError(f"prior features are {f.dtype}, expected float" + where(frame=frame, param="features"))
    t = torch.as_tensor(np.ascontiguousarray(f), device=device).float()
    if not bool(torch.isfinite(t).all()):
        raise PriorError("prior features contain NaN or inf" + where(frame=frame, param="features"))
    c = None
    if prior.confidence is not None:
        c = torch.as_tensor(np.ascontiguousarray(prior.confidence), device=device).float()
        if tuple(c.shape) != f.shape[:2]:
            raise PriorError(f"prior confidence {tuple(c.shape)} does not match the features {f.shape[:2]}"
                             + where(frame=frame, param="confidence"))
        if not bool(torch.isfinite(c).all()) or bool((c < 0).any()) or bool((c > 1).any()):
            raise PriorError("prior confidence must be finite and in [0, 1]" + where(frame=frame, param="confidence"))
    h, w = f.shape[:2]
    W, H = intrinsics.width, intrinsics.height
    if w <= W and h <= H:
        intr = intrinsics if (w, h) == (W, H) else intrinsics.resized(w, h)
    else:
        intr = intrinsics
        t = F.interpolate(t.permute(2, 0, 1)[None], size=(H, W), mode="bilinear", align_corners=False,
                          antialias=True)[0].permute(1, 2, 0).contiguous()
        if c is not None:
            c = F.interpolate(c[None, None], size=(H, W), mode="bilinear", align_corners=False,
                              antialias=True)[0, 0].clamp(0.0, 1.0)
    return FeatureView(intr, world_to_cam, t, c)


def optimise_feature_priors(gmap: GaussianMap, decoder: FeatureDecoder, views: Sequence[FeatureView],
                            cfg: FeatureConfig, settings: RenderSettings, generator: torch.Generator
                            ) -> tuple[GaussianMap, FeatureDecoder, FeatureStats]:
    """Eq. 11: optimise ``gmap.features`` (fresh Adam) and the decoder (its own Adam, moments
    carried in ``decoder.adam``) on the feature-prior views (views[0] = current keyframe). The
    view draws match :func:`optimise_features`; the returned map shares every geometry tensor
    with ``gmap`` (bit-identical)."""
    if not cfg.enabled or not views or cfg.iterations <= 0 or len(gmap) == 0:
        return gmap, decoder, FeatureStats(0, 0, float("nan"))
    if decoder.in_dim != gmap.feature_dim:
        raise EngineError(f"the decoder takes {decoder.in_dim} channels but the map has {gmap.feature_dim}"
                          + where(param="feature_dim"))
    feats = gmap.features.detach().clone().requires_grad_(True)
    weight = decoder.weight.detach().clone().requires_grad_(True)
    bias = decoder.bias.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([feats], lr=cfg.lr)
    opt_dec = torch.optim.Adam([weight, bias], lr=cfg.decoder_lr)
    if decoder.adam:
        a = decoder.adam
        opt_dec.state[weight] = {"step": a["step"].clone(), "exp_avg": a["exp_avg_weight"].clone(),
                                 "exp_avg_sq": a["exp_avg_sq_weight"].clone()}
        opt_dec.state[bias] = {"step": a["step"].clone(), "exp_avg": a["exp_avg_bias"].clone(),
                               "exp_avg_sq": a["exp_avg_sq_bias"].clone()}
    renders, loss_val = 0, float("nan")
    n = len(views)
    for it in range(cfg.iterations):
        chosen = _choose_views(it, n, cfg, generator)
        loss = _mean_view_loss(gmap, feats, [views[i] for i in chosen], settings,
                               lambda f, v: feature_loss(decode_features(f, weight, bias), v.target, v.confidence))
        renders += len(chosen)
        opt.zero_grad(set_to_none=True)
        opt_dec.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        opt_dec.step()
        loss_val = float(loss.detach())
    sw, sb = opt_dec.state[weight], opt_dec.state[bias]
    adam = {"exp_avg_weight": sw["exp_avg"].detach().clone(), "exp_avg_sq_weight": sw["exp_avg_sq"].detach().clone(),
            "exp_avg_bias": sb["exp_avg"].detach().clone(), "exp_avg_sq_bias": sb["exp_avg_sq"].detach().clone(),
            "step": torch.as_tensor(sw["step"]).detach().clone().cpu()}
    new = GaussianMap(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, feats.detach(), gmap.created_at)
    return new, FeatureDecoder(weight.detach(), bias.detach(), adam, decoder.vocabulary), FeatureStats(
        cfg.iterations, renders, loss_val)


def vocabulary_logits(decoded: torch.Tensor, embeddings: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Eq. 12's logits o(f(x)) . q(l) for every vocabulary entry: [..., M] -> [..., L]."""
    q = torch.as_tensor(np.asarray(embeddings) if not isinstance(embeddings, torch.Tensor) else embeddings,
                        dtype=decoded.dtype, device=decoded.device)
    return decoded @ q.transpose(0, 1)


def vocabulary_probabilities(decoded: torch.Tensor, embeddings: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Eq. 12: p(l|x) = softmax over the vocabulary of o(f(x)) . q(l) ([..., M] -> [..., L])."""
    return torch.softmax(vocabulary_logits(decoded, embeddings), dim=-1)


def _norm_name(name: str) -> str:
    return " ".join(str(name).lower().replace("_", " ").replace("-", " ").split())


def vocabulary_class_ids(names: Sequence[str], class_names: Sequence[str]) -> np.ndarray:
    """int64 [L]: the dataset class id of each vocabulary entry, matched by name (lower case,
    ``_``/``-`` as spaces), -1 where no class has that name. With the vocabulary built from the
    dataset's own class names (what the priors do) entry i is class id i."""
    ids = {}
    for i, c in enumerate(class_names):
        ids.setdefault(_norm_name(c), i)
    return np.array([ids.get(_norm_name(n), -1) for n in names], dtype=np.int64)


def decode_vocabulary_labels(decoded: torch.Tensor, embeddings, class_ids: np.ndarray) -> torch.Tensor:
    """Class ids [...] int64 from decoded features [..., M]: the eq. 12 argmax over the
    vocabulary entries whose class id is >= 1 (void and unmatched entries are never predicted,
    as void is never predicted from label priors), mapped through ``class_ids``."""
    cid = torch.as_tensor(np.asarray(class_ids, dtype=np.int64), device=decoded.device)
    usable = cid >= 1
    if not bool(usable.any()):
        raise PriorError("no vocabulary entry matches a (non-void) class name" + where(param="vocabulary"))
    logits = vocabulary_logits(decoded, embeddings)
    logits = logits.masked_fill(~usable, float("-inf"))
    return cid[logits.argmax(-1)]
