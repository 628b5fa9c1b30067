"""The priors stage (``gsffkit priors``): build or find a stored sequence's prior cache ahead of a
run (the run stage builds a missing one itself, through the same gsffkit.priors cache).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gsffkit.errors import ConfigError
from gsffkit.log import ProgressFn
from gsffkit.workspace import Workspace


@dataclass(frozen=True)
class PriorsResult:
    cache: Path  # the cache folder
    kind: str  # the provider
    frames_computed: int  # 0 when cached
    frames_total: int  # prior frames in the cache
    cached: bool  # True: found complete, nothing computed
    seconds: float


def priors(sequence: str | None = None, *, kind: str = "gt", options: tuple[str, ...] | list[str] = (),
           workspace: Workspace | None = None, resume: bool = False, overwrite: bool = False,
           progress: ProgressFn | None = None) -> PriorsResult:
    """``gsffkit priors``: build (or find) the prior cache of provider ``kind`` for a stored
    sequence (default: the last ingested) in ``priors/<dataset>/<name>/<kind>-<hash>/``.
    ``options`` are ``key=value`` strings (``-o``); ``resume`` continues a half-built cache;
    ``overwrite`` rebuilds a complete one."""
    from gsffkit.io.store import SequenceStore
    from gsffkit.priors import make_producer, parse_prior_options, resolve_auto
    from gsffkit.priors.cache import build_cache

    ws = workspace or Workspace()
    ref = ws.resolve_sequence(sequence)
    with SequenceStore(ref.path) as store:
        kind = resolve_auto(kind, store)
        if kind == "none":
            raise ConfigError("--priors none has nothing to cache (param=--priors)")
        producer = make_producer(kind, store, **parse_prior_options(options))
        res = build_cache(producer, store, ws.priors_dir(ref.dataset, ref.name), resume=resume,
                          overwrite=overwrite, progress=progress)
    return PriorsResult(res.path, res.kind, res.frames_computed, res.frames_total, res.cached, res.seconds)
