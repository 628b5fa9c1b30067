"""The fault suite's workspaces: one tiny base (a 64x48 synthetic store and a finished run),
copied for each test so every case starts from the same files."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ._snapshot import STORE_OPTS, TINY


@pytest.fixture(scope="session")
def base_ws(tmp_path_factory) -> Path:
    """synthetic/room (64x48, 6 frames) and run 'done' (uninterrupted, no evaluation) with an
    exported map.ply."""
    from gsffkit import pipeline
    from gsffkit.workspace import Workspace

    ws = Workspace(tmp_path_factory.mktemp("faults") / "base")
    pipeline.ingest("synthetic/room", workspace=ws, options=dict(STORE_OPTS))
    pipeline.run(workspace=ws, priors="gt", preset="cpu", overrides=TINY, run_id="done", evaluate=False)
    pipeline.export("ply", "done", workspace=ws)
    return ws.root


@pytest.fixture
def ws(base_ws, tmp_path) -> Path:
    """A fresh copy of the base workspace."""
    root = tmp_path / "w"
    shutil.copytree(base_ws, root)
    for f in [*root.glob("runs/*/*/*/run.json"), *root.glob("runs/*/*/*/config.json")]:
        f.write_text(f.read_text().replace(str(base_ws), str(root)))  # the run read the copy's store
    return root


@pytest.fixture
def store(ws) -> Path:
    return ws / "sequences" / "synthetic" / "room"


@pytest.fixture
def run_dir(ws) -> Path:
    return ws / "runs" / "synthetic" / "room" / "done"
