"""The on-disk layout of a run, shared by the writer (the run stage) and readers (eval, export).

    runs/<dataset>/<name>/.<run-id>.partial/   a run in progress: options.json + checkpoint/
                                               (what ``--resume`` continues)
    runs/<dataset>/<name>/<run-id>/
        config.json            resolved engine config + run options (plain data, with version)
        run.json               RunInfo below
        trajectory.txt         estimated cam_to_world per processed frame, TUM format
        checkpoint/map.safetensors     final GaussianMap (gsffkit.engine.gaussians)
        checkpoint/state.json  engine state for --resume (engine-private)
        metrics.json           evaluation results, each metric with its protocol
        report/                human-readable report
        exports/               default export folder
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gsffkit.atomic import atomic_dir, atomic_write_text
from gsffkit.config import bounded, check_fields
from gsffkit.errors import WorkspaceError, where
from gsffkit.locks import EntryLocked, is_locked

OPTIONS_FILE = "options.json"


@dataclass(frozen=True)
class RunOptions:
    """Options of one run (the flags of ``gsffkit run``)."""

    priors: str = "auto"
    """Prior provider (gsffkit.priors.PROVIDERS) or a prior cache folder; auto: gt when the
    sequence has labels, else none (the run records which)."""
    prior_options: tuple[str, ...] = ()
    """``key=value`` options of the prior provider (``-o``), e.g. ``ratio=0.3``."""
    preset: str | None = None
    """paper | speedup | cpu; None: cpu on CPU, paper on CUDA."""
    overrides: tuple[str, ...] = ()
    """``key=value`` overrides of the SlamConfig (``--set``)."""
    frames: str | None = None
    """``A:B[:stride]`` over store positions (Python slice semantics); None = all."""
    resolution: tuple[int, int] | None = bounded(None, ge=8, le=8192)
    """(width, height) to resize frames to, each 8..8192 px (our bounds)."""
    downscale: float | None = bounded(None, ge=1)
    """Divide width and height by this, >= 1 (exclusive with resolution)."""
    device: str = "auto"
    """auto | cpu | cuda (resolved once, by the run stage)."""
    run_id: str | None = None
    """Run folder name; default ``<preset>-<priors>-<YYYYmmdd-HHMMSS>``."""
    resume: bool = False
    """Continue the partial run ``run_id`` (default: the newest partial run of the sequence)."""
    overwrite: bool = False
    """Replace an existing run folder of the same id."""
    evaluate: bool = True
    """Evaluate the run afterwards when the sequence has ground truth."""

    def __post_init__(self) -> None:
        check_fields(self)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["overrides"] = list(self.overrides)
        d["prior_options"] = list(self.prior_options)
        d["resolution"] = list(self.resolution) if self.resolution else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunOptions":
        d = dict(d)
        d["overrides"] = tuple(d.get("overrides", ()))
        d["prior_options"] = tuple(d.get("prior_options", ()))
        d["resolution"] = tuple(d["resolution"]) if d.get("resolution") else None
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class RunInfo:
    sequence: str  # "dataset/name"
    store_path: str  # the sequence folder the run read
    frame_indices: tuple[int, ...]  # store frame indices processed, in order
    keyframe_indices: tuple[int, ...]  # store frame indices that became keyframes
    num_classes: int  # label ids [0, num_classes) decoded from the features (0 = void); 0 without semantics
    class_names: tuple[str, ...] = ()
    feature_dim: int = 0
    priors: str = "none"
    preset: str = ""
    device: str = "cpu"
    backend: str = ""
    status: str = "complete"  # "complete" | "partial" (interrupted, resumable)
    timings_s: dict[str, float] = field(default_factory=dict)  # stage -> seconds (tracking, mapping, features, total, ...)
    peak_memory_mb: float = 0.0
    fps: float = 0.0
    num_gaussians: int = 0
    version: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k in ("frame_indices", "keyframe_indices", "class_names"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunInfo":
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        for k in ("frame_indices", "keyframe_indices", "class_names"):
            d[k] = tuple(d.get(k, ()))
        return cls(**d)


@dataclass(frozen=True)
class RunPaths:
    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def info(self) -> Path:
        return self.root / "run.json"

    @property
    def trajectory(self) -> Path:
        return self.root / "trajectory.txt"

    @property
    def checkpoint(self) -> Path:
        return self.root / "checkpoint"

    @property
    def map(self) -> Path:
        return self.root / "checkpoint" / "map.safetensors"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.json"

    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def exports(self) -> Path:
        return self.root / "exports"


def read_run_info(run_dir: str | Path) -> RunInfo:
    p = RunPaths(Path(run_dir)).info
    if not p.is_file():
        raise WorkspaceError(f"not a run folder: run.json missing (path={run_dir})")
    return RunInfo.from_dict(json.loads(p.read_text()))


def run_resolution(info: RunInfo, store_size: tuple[int, int]) -> tuple[int, int]:
    """(W, H) the run processed frames at, from RunInfo.extra (``resolution`` [W, H], or
    ``width``/``height``, or ``downscale`` k -> round(W0 / k), round(H0 / k)), else the store's."""
    ex = info.extra or {}
    if ex.get("resolution"):
        w, h = ex["resolution"]
        return int(w), int(h)
    if ex.get("width") and ex.get("height"):
        return int(ex["width"]), int(ex["height"])
    if ex.get("downscale") and float(ex["downscale"]) != 1.0:
        k = float(ex["downscale"])
        return int(round(store_size[0] / k)), int(round(store_size[1] / k))
    return store_size


# ----------------------------------------------------------------------------- runs in progress
def partial_dir(runs_dir: Path, run_id: str) -> Path:
    return Path(runs_dir) / f".{run_id}.partial"


def start_partial(runs_dir: Path, options: RunOptions) -> Path:
    """A fresh partial folder for ``options.run_id`` holding its options (a previous one of
    the same id is replaced; the caller has checked that the finished run may be written)."""
    partial = partial_dir(runs_dir, options.run_id)
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    try:
        atomic_write_text(partial / OPTIONS_FILE, json.dumps(options.to_dict(), indent=1))
    except BaseException:  # (a full disk) no partial without its options
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return partial


def find_partial(runs_dir: Path, run_id: str | None) -> tuple[Path, RunOptions]:
    """The interrupted run ``run_id`` (default: the newest) and the options it was started with.

    Interrupted means: its options.json is there, no finished run of its id exists, and no live
    process holds its lock (:mod:`gsffkit.locks`; a run in progress in another process is
    not picked, and named with ``run_id`` it is an error)."""
    runs_dir = Path(runs_dir)
    if run_id:
        p = partial_dir(runs_dir, run_id)
        if not (p / OPTIONS_FILE).is_file():
            raise WorkspaceError(f"no interrupted run '{run_id}' to resume" + where(p))
        if is_locked(runs_dir / run_id):
            raise EntryLocked(f"run '{run_id}' is still being written by another gsffkit process; "
                              "it is not interrupted" + where(p))
    else:
        cands = sorted((p for p in runs_dir.glob(".*.partial") if _interrupted(p)),
                       key=lambda p: p.stat().st_mtime) if runs_dir.is_dir() else []
        if not cands:
            raise WorkspaceError("no interrupted run to resume" + where(runs_dir))
        p = cands[-1]
    try:
        return p, RunOptions.from_dict(json.loads((p / OPTIONS_FILE).read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, AttributeError) as exc:
        raise WorkspaceError(f"the interrupted run's options are unreadable ({type(exc).__name__}); --resume "
                             f"cannot continue it" + where(p / OPTIONS_FILE)) from None


def _interrupted(partial: Path) -> bool:
    run_id = partial.name[1:-len(".partial")]
    final = partial.parent / run_id
    return (partial / OPTIONS_FILE).is_file() and not final.exists() and not is_locked(final)


def finish_run(partial: Path, final: Path, *, config: dict[str, Any], info: RunInfo, write_trajectory,
               overwrite: bool) -> None:
    """Write the run folder ``final`` atomically from the partial folder: config.json, run.json,
    the trajectory (``write_trajectory(path)``) and the partial's checkpoint, then drop the partial."""
    with atomic_dir(final, overwrite=overwrite, what="run") as tmp:
        paths = RunPaths(tmp)
        atomic_write_text(paths.config, json.dumps(config, indent=1))
        atomic_write_text(paths.info, json.dumps(info.to_dict(), indent=1))
        write_trajectory(paths.trajectory)
        os.replace(partial / "checkpoint", paths.checkpoint)  # last: a failure before keeps the partial resumable
    shutil.rmtree(partial, ignore_errors=True)
