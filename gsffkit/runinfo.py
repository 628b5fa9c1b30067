"""The on-disk layout of a run, shared by the writer (engine stage) and readers (eval, export).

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gsffkit.errors import WorkspaceError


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
