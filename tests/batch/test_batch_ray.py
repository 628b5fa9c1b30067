"""gsffkit batch --backend ray on a local Ray cluster (ray.init(num_cpus=2)): the same plan gives
the same table as the local backend, with bit-identical trajectories."""

from __future__ import annotations

import dataclasses

import pytest

from gsffkit.runinfo import RunPaths

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'gsffkit[ray]')")

METRICS = ("ate_rmse_cm", "psnr_db", "ssim", "depth_l1_cm", "miou_percent", "accuracy_percent")


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def test_ray_backend_gives_the_local_table(ray_cluster, local_batch, write_plan, tmp_path):
    from gsffkit.batch import BatchConfig, read_plan, run_batch
    from gsffkit.workspace import Workspace

    local, ws_local, _ = local_batch
    data = tmp_path / "data"
    data.mkdir()
    # memory: the tiny runs peak below 0.5 GB; the default request (4 GiB) may not fit a CI machine twice
    plan = dataclasses.replace(read_plan(write_plan(tmp_path)), resources=BatchConfig(threads=1, memory_mb=512))
    out = run_batch(plan, workspace=Workspace(tmp_path / "ws"), data_root=data, backend="ray")
    assert out.backend.startswith("ray, 1 node(s), 2 CPUs") and out.done == 4 and not out.failed
    assert [j.key for j in out.jobs] == [j.key for j in local.jobs]
    for a, b in zip(out.rows, local.rows):
        assert (a.sequence, a.options, a.status) == (b.sequence, b.options, b.status)
        assert [a.value(k) for k in METRICS] == [b.value(k) for k in METRICS]
        assert a.peak_memory_mb is not None and a.wall_s > 0
    for job in out.jobs:
        ray_run = tmp_path / "ws" / "runs" / job.dataset / job.name / job.run_id
        local_run = ws_local / "runs" / job.dataset / job.name / job.run_id
        assert RunPaths(ray_run).trajectory.read_bytes() == RunPaths(local_run).trajectory.read_bytes()
        assert out.records[job.key].host and out.records[job.key].pid
