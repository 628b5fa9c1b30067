"""`gsffkit eval` and `gsffkit export` through click's CliRunner on a tiny workspace."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from gsffkit.cli.main import cli
from tests.helpers import fakerun


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A workspace holding one stored sequence and one run over it (trajectory = GT)."""
    store_mod = pytest.importorskip("gsffkit.io.store")
    root = tmp_path_factory.mktemp("ws")
    gmap = fakerun.make_map(n_side=10)
    poses = fakerun.gt_poses(6)
    src = fakerun.make_source(gmap, poses, rgb_offset=0.1, depth_offset=0.02)
    store_mod.write_store(src, root / "sequences" / "fake" / "plane")
    fakerun.make_run(root, gmap, poses)
    return root


def _invoke(ws, *args):
    return CliRunner().invoke(cli, ["--workspace", str(ws), *args], catch_exceptions=False)


def test_eval_defaults_to_last_run_and_writes_metrics(workspace):
    r = _invoke(workspace, "-q", "eval", "--every", "5", "--backend", "torch")
    assert r.exit_code == 0, r.output
    assert "ATE RMSE [all]" in r.output and "PSNR" in r.output and "LPIPS" in r.output
    run = workspace / "runs" / "fake" / "plane" / "r1"
    m = json.loads((run / "metrics.json").read_text())
    assert m["ate_rmse_cm"] == pytest.approx(0.0, abs=1e-6)
    assert m["render"]["psnr_db"] == pytest.approx(20.0, abs=1e-3)  # through the MCAP store
    assert m["semantic"]["miou"] == pytest.approx(1.0)
    assert (run / "report" / "report.md").is_file()


def test_export_formats_and_overwrite(workspace, tmp_path):
    r = _invoke(workspace, "export", "--format", "ply")
    assert r.exit_code == 0, r.output
    assert (workspace / "runs" / "fake" / "plane" / "r1" / "exports" / "map.ply").is_file()
    again = CliRunner().invoke(cli, ["--workspace", str(workspace), "export", "--format", "ply"])
    assert again.exit_code == 2 and "--overwrite" in again.output
    r = _invoke(workspace, "export", "r1", "--format", "ply", "--overwrite")
    assert r.exit_code == 0
    r = _invoke(workspace, "export", "fake/plane/r1", "--format", "ply-semantic", "--out", str(tmp_path / "s.ply"))
    assert r.exit_code == 0 and (tmp_path / "s.labels.npy").is_file()
    r = _invoke(workspace, "export", "--format", "trajectory-kitti", "--out", str(tmp_path / "k.txt"))
    assert r.exit_code == 0 and len((tmp_path / "k.txt").read_text().splitlines()) == 6


def test_export_unknown_format_and_list(workspace):
    r = CliRunner().invoke(cli, ["--workspace", str(workspace), "export", "--format", "obj"])
    assert r.exit_code == 2
    assert "unknown export format 'obj'" in r.output and "trajectory-tum" in r.output
    r = _invoke(workspace, "export", "--list")
    assert r.exit_code == 0 and "ply-semantic" in r.output


def test_eval_without_runs_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(cli, ["--workspace", str(tmp_path), "eval"])
    assert r.exit_code == 2 and "no runs" in r.output
