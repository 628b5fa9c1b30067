"""Prior providers: per-frame semantic supervision for the engine (``--priors NAME``).

A provider turns a :class:`gsffkit.structures.FrameSource` (and options) into a
:class:`gsffkit.structures.PriorSource`: ``kind`` ("labels" | "features" | "none"),
``num_classes``, ``feature_dim`` and ``get(index) -> PriorFrame | None`` keyed by the frame's
index. The engine never sees the source itself, only the PriorSource.

Providers here: ``gt`` (the dataset's label images) and ``none``. Later providers (noisy,
sparse, text features from detector + segmenter + text encoder) register in ``PROVIDERS``
with the same signature ``build(source, **options) -> PriorSource``; feature priors return
kind "features" with HxWxM targets (the engine's hook is documented in
:mod:`gsffkit.engine.features`).
"""

from __future__ import annotations

from typing import Any, Callable

from gsffkit.errors import PriorError, where
from gsffkit.structures import FrameSource, PriorSource

PROVIDERS: dict[str, tuple[str, str]] = {
    # name: (module, builder function)
    "gt": ("gsffkit.priors.gt", "gt_priors"),
    "none": ("gsffkit.priors.gt", "no_priors"),
}


def build_priors(name: str, source: FrameSource, **options: Any) -> PriorSource:
    """The PriorSource of provider ``name`` for ``source``."""
    import importlib

    if name not in PROVIDERS:
        raise PriorError(f"unknown prior provider {name!r}; available: {', '.join(sorted(PROVIDERS))}"
                         + where(param="priors"))
    mod, attr = PROVIDERS[name]
    builder: Callable[..., PriorSource] = getattr(importlib.import_module(mod), attr)
    return builder(source, **options)


__all__ = ["PROVIDERS", "build_priors"]
