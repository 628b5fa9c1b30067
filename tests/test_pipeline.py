"""The Python API of README ("everything the CLI does is possible from Python"), end to end
on a tiny synthetic scene: ingest -> run -> evaluate -> export."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit import pipeline
from gsffkit.errors import StoreError
from gsffkit.export.ply import read_ply_gaussians
from gsffkit.io.store import SequenceStore
from gsffkit.runinfo import read_run_info
from gsffkit.trajectory import read_tum
from gsffkit.workspace import Workspace

TINY = {"width": 64, "height": 48, "num_frames": 6}
FAST = ("mapping.iterations=10", "mapping.first_iterations=20", "features.iterations=5")


def test_python_api_end_to_end(tmp_path):
    ws = Workspace(tmp_path / "ws")
    res = pipeline.ingest("synthetic/room", workspace=ws, options=TINY)
    assert res.sequence.key == "synthetic/room" and res.info.num_frames == 6
    with pytest.raises(StoreError, match="already exists"):
        pipeline.ingest("synthetic/room", workspace=ws, options=TINY)

    out = pipeline.run(workspace=ws, priors="gt", preset="cpu", overrides=FAST)
    info = read_run_info(out.run_dir)
    assert info.frame_indices == tuple(range(6)) and info.num_classes > 1
    traj = read_tum(out.run_dir / "trajectory.txt")
    with SequenceStore(ws.resolve_sequence().path) as store:
        np.testing.assert_allclose(traj.timestamps, [store[i].timestamp for i in range(6)], atol=1e-6)
    assert out.metrics is not None and out.metrics.ate_rmse_cm < 5.0

    again = pipeline.evaluate(workspace=ws)
    assert again.ate_rmse_cm == pytest.approx(out.metrics.ate_rmse_cm, abs=1e-9)

    files = pipeline.export("ply-semantic", workspace=ws)
    ply = read_ply_gaussians(next(p for p in files if p.suffix == ".ply"))
    assert len(ply.means) == info.num_gaussians
