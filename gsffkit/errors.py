"""Exception hierarchy. Every message is one line that names what, where and which parameter.

The CLI maps any :class:`GsffError` to a one-line message and exit code 2; anything else is a
bug and gets a traceback and exit code 1.
"""

from __future__ import annotations

from pathlib import Path


class GsffError(Exception):
    """Base class for expected, user-facing failures."""

    exit_code = 2


class DatasetError(GsffError):
    """A source dataset is missing, malformed or inconsistent."""


class SyncError(DatasetError):
    """Timestamp association between streams failed."""


class StoreError(GsffError):
    """A sequence store is missing, corrupt or would be overwritten."""


class WorkspaceError(GsffError):
    """Workspace resolution failed (no such sequence/run, ambiguous default)."""


class ConfigError(GsffError):
    """Unknown or invalid configuration key/value."""


class PriorError(GsffError):
    """A prior provider or prior cache failed."""


class RenderError(GsffError):
    """Renderer backend unavailable or given invalid inputs."""


class EngineError(GsffError):
    """SLAM engine failure (divergence, bad state, resume mismatch)."""


class EvalError(GsffError):
    """Evaluation inputs are inconsistent."""


class ExportError(GsffError):
    """Export failed or the target exists."""


class MissingExtraError(GsffError, ImportError):
    """An optional dependency is missing; the message says which extra to install."""


def where(path: str | Path | None = None, frame: int | None = None, param: str | None = None) -> str:
    """Format the 'where' part of an error message: ``path=..., frame=..., param=...``."""
    parts = []
    if path is not None:
        parts.append(f"path={path}")
    if frame is not None:
        parts.append(f"frame={frame}")
    if param is not None:
        parts.append(f"param={param}")
    return " (" + ", ".join(parts) + ")" if parts else ""


def require(module: str, extra: str, purpose: str):
    """Import an optional module or raise :class:`MissingExtraError` with an install hint."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise MissingExtraError(
            f"{purpose} needs the '{module}' package: pip install 'gsffkit[{extra}]' ({exc})"
        ) from exc
