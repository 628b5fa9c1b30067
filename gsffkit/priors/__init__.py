"""Prior providers: per-frame semantic supervision for the engine (``--priors NAME``).

A provider turns a :class:`gsffkit.structures.FrameSource` (and ``-o`` options) into a
:class:`gsffkit.structures.PriorSource`: ``kind`` ("labels" | "features" | "none"),
``num_classes``, ``feature_dim``, ``vocabulary`` and ``get(index) -> PriorFrame | None`` keyed by
the frame's index. The engine never sees the source itself, only the PriorSource.

Every provider except ``none`` computes into the prior cache (:mod:`gsffkit.priors.cache`)
and is read back from it:

    gt           the dataset's label images                         (labels.py)
    noisy        GT labels corrupted, Semantic-NeRF's protocol       (labels.py)
    sparse       GT labels on a fraction of frames / pixels          (labels.py)
    text         GroundingDINO + SAM + a text encoder                (text.py)
    oracle-text  GT regions with detector-like errors + text encoder, for measurement (oracle.py)
    features     the user's own per-frame feature maps               (external.py)

``PROVIDERS`` maps each name to the module and factory of its producer (the object the cache
builder drives); ``none`` maps to its PriorSource builder.
"""

from __future__ import annotations

import importlib
import logging
import tempfile
from pathlib import Path
from typing import Any

from gsffkit.errors import PriorError, where
from gsffkit.log import ProgressFn
from gsffkit.structures import FrameSource, PriorSource

log = logging.getLogger(__name__)

PROVIDERS: dict[str, tuple[str, str]] = {
    # name: (module, factory)
    "none": ("gsffkit.priors.gt", "no_priors"),
    "gt": ("gsffkit.priors.labels", "gt_producer"),
    "noisy": ("gsffkit.priors.labels", "noisy_producer"),
    "sparse": ("gsffkit.priors.labels", "sparse_producer"),
    "text": ("gsffkit.priors.text", "text_producer"),
    "oracle-text": ("gsffkit.priors.oracle", "oracle_producer"),
    "features": ("gsffkit.priors.external", "feature_producer"),
}


def _factory(name: str):
    if name not in PROVIDERS:
        raise PriorError(f"unknown prior provider {name!r}; available: {', '.join(sorted(PROVIDERS))}"
                         + where(param="priors"))
    mod, attr = PROVIDERS[name]
    return getattr(importlib.import_module(mod), attr)


def make_producer(name: str, source: FrameSource, **options: Any):
    """The cache producer of provider ``name`` (not ``none``); validates ``options``."""
    if name == "none":
        raise PriorError("--priors none computes nothing" + where(param="priors"))
    return _factory(name)(source, **options)


def build_priors(name: str, source: FrameSource, **options: Any) -> PriorSource:
    """The PriorSource of provider ``name`` for ``source`` without a workspace: ``gt`` and
    ``none`` straight from the source (as runs have always read them), the others built into a
    temporary cache that lives as long as the returned object."""
    if name == "none":
        return _factory("none")(source)
    if name == "gt" and not options:
        from gsffkit.priors.gt import gt_priors

        return gt_priors(source)
    prior, _ = cached_priors(name, source, None, options=options)
    return prior


def parse_prior_options(items: tuple[str, ...] | list[str]) -> dict[str, str]:
    """``("ratio=0.3", "vocab=nyu40")`` -> {"ratio": "0.3", "vocab": "nyu40"} (the provider's
    options dataclass converts and range-checks the values)."""
    out: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise PriorError(f"prior option {item!r} must look like key=value" + where(param="-o"))
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def resolve_auto(name: str, source: FrameSource) -> str:
    """``auto``: gt when the sequence has labels, else none; any other name as given."""
    if name != "auto":
        return name
    return "gt" if source.info.has_labels else "none"


def cached_priors(name: str, source: FrameSource, priors_root: str | Path | None, *,
                  size: tuple[int, int] | None = None, options: dict[str, Any] | None = None, resume: bool = True,
                  overwrite: bool = False, progress: ProgressFn | None = None):
    """(PriorSource, BuildResult or None) for a run: ``none``; a cache folder path (checked to be
    this sequence's); or provider ``name`` built into / found in ``priors_root`` (None: a
    temporary folder that lives as long as the PriorSource). Label images and mask ids are
    resampled to ``size`` (the run's frame size) the way the run resamples labels."""
    from gsffkit.priors.cache import CachedPriors, build_cache, sequence_identity

    if name == "none":
        return _factory("none")(source), None
    if name not in PROVIDERS and Path(name).is_dir():
        return CachedPriors(name, size, expect_sequence=sequence_identity(source)), None
    producer = make_producer(name, source, **(options or {}))
    tmp = None
    if priors_root is None:
        tmp = tempfile.TemporaryDirectory(prefix="gsffkit-priors-")
        priors_root = tmp.name
    result = build_cache(producer, source, priors_root, resume=resume, overwrite=overwrite, progress=progress)
    prior = CachedPriors(result.path, size)
    prior._tmp = tmp
    return prior, result


def run_priors(name: str, source: FrameSource, view: FrameSource, size: tuple[int, int] | None,
               priors_root: str | Path | None, *, options: tuple[str, ...] | list[str] = (),
               progress: ProgressFn | None = None):
    """The PriorSource of a run and the provider it resolved to: ``auto`` -> gt / none, then the
    workspace cache (built when missing, continued when half-built). Without a workspace
    (``priors_root`` None) ``gt`` and ``none`` read ``view`` directly, the others go through a
    temporary cache."""
    resolved = resolve_auto(name, source)
    if resolved != name:
        log.info("priors auto -> %s (the sequence %s labels)", resolved, "has" if resolved == "gt" else "has no")
    opts = parse_prior_options(options)
    if priors_root is None and resolved in ("gt", "none") and not opts:
        return build_priors(resolved, view), resolved
    if resolved not in PROVIDERS and Path(resolved).is_dir():
        resolved = str(Path(resolved).resolve())  # a cache folder: the run (and its --resume) reads that one
    prior, _ = cached_priors(resolved, source, priors_root, size=size, options=opts, progress=progress)
    return prior, resolved


__all__ = ["PROVIDERS", "build_priors", "cached_priors", "make_producer", "parse_prior_options", "resolve_auto",
           "run_priors"]
