"""A tiny real run for the export format tests: the synthetic room at 64x48, 6 frames, GT
priors (labels), a keyframe every 2 frames, shortened optimisation (~8 s, once per session),
plus a copy whose run.json says it has no semantics."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

TINY = ("mapping.rho_pc=0.25", "mapping.iterations=5", "mapping.first_iterations=20", "features.iterations=3",
        "keyframes.max_interval=2")


@dataclass(frozen=True)
class TinyRun:
    ws: object  # gsffkit.workspace.Workspace
    run: Path  # run folder with labels ("sem")
    plain: Path  # the same map, run.json without semantics ("plain")


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> TinyRun:
    from gsffkit import pipeline
    from gsffkit.workspace import Workspace

    ws = Workspace(tmp_path_factory.mktemp("export-ws"))
    pipeline.ingest("synthetic/room", workspace=ws, options={"width": 64, "height": 48, "num_frames": 6})
    pipeline.run(workspace=ws, priors="gt", preset="cpu", overrides=TINY, run_id="sem", evaluate=False)
    run = ws.resolve_run("sem").path
    plain = run.parent / "plain"
    shutil.copytree(run, plain)
    info = json.loads((plain / "run.json").read_text())
    info.update(num_classes=0, class_names=[])
    (plain / "run.json").write_text(json.dumps(info))
    return TinyRun(ws, run, plain)


@pytest.fixture(scope="session")
def scene(tiny):
    from gsffkit.export.scene import load_scene

    sc = load_scene(tiny.run)
    yield sc
    sc.close()
