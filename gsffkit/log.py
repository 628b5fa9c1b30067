"""Progress events emitted by long library calls. The CLI renders them; the library only logs.

A callback receives a :class:`Progress` record; passing ``None`` disables reporting.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable


@dataclass(frozen=True)
class Progress:
    stage: str  # "ingest", "check", "run", ...
    done: int
    total: int | None
    info: dict[str, Any] = field(default_factory=dict)  # e.g. {"keyframes": 3, "gaussians": 12000, "fps": 1.2}


ProgressFn = Callable[[Progress], None]


def report(fn: ProgressFn | None, stage: str, done: int, total: int | None, **info: Any) -> None:
    if fn is not None:
        fn(Progress(stage, done, total, info))
