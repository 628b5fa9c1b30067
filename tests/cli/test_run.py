"""``gsffkit run`` through click's CliRunner on a tiny ingested store."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from gsffkit.cli.main import cli


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    from gsffkit.io.store import write_store
    from gsffkit.io.synthetic import open_synthetic
    from gsffkit.workspace import SequenceRef, Workspace

    root = tmp_path_factory.mktemp("ws")
    ws = Workspace(root)
    folder = ws.sequence_dir("synthetic", "room")
    write_store(open_synthetic("room", width=80, height=60, num_frames=8), folder)
    ws.remember_sequence(SequenceRef("synthetic", "room", folder))
    return root


def invoke(root, *args):
    return CliRunner().invoke(cli, ["--workspace", str(root), "run", *args], catch_exceptions=False)


def test_run_defaults_to_last_sequence_and_writes_a_run(workspace):
    res = invoke(workspace, "--frames", "0:6:2", "--downscale", "2", "--run-id", "t1", "--no-eval",
                 "--set", "mapping.iterations=3", "--set", "mapping.first_iterations=10",
                 "--set", "features.iterations=2", "--set", "mapping.rho_pc=0.5")
    assert res.exit_code == 0, res.output
    run_dir = workspace / "runs" / "synthetic" / "room" / "t1"
    assert "3 frames" in res.output and str(run_dir) in res.output
    info = json.loads((run_dir / "run.json").read_text())
    assert info["frame_indices"] == [0, 2, 4] and info["extra"]["resolution"] == [40, 30]
    assert info["preset"] == "cpu" and info["priors"] == "gt"
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["engine"]["mapping"]["iterations"] == 3 and cfg["run"]["downscale"] == 2
    state = json.loads((workspace / "state.json").read_text())
    assert state["last_run"] == "synthetic/room/t1"


def test_run_priors_none_and_resolution(workspace):
    res = invoke(workspace, "synthetic/room", "--priors", "none", "--frames", "0:2", "--resolution", "40x30",
                 "--run-id", "t2", "--no-eval", "--set", "mapping.first_iterations=5")
    assert res.exit_code == 0, res.output
    info = json.loads((workspace / "runs" / "synthetic" / "room" / "t2" / "run.json").read_text())
    assert info["num_classes"] == 0 and info["priors"] == "none"


def test_bad_override_is_a_one_line_error(workspace):
    res = CliRunner().invoke(cli, ["--workspace", str(workspace), "run", "--set", "mapping.iterationz=3"])
    assert res.exit_code == 2 and "did you mean 'iterations'" in res.output


def test_existing_run_id_needs_overwrite(workspace):
    args = ("--frames", "0:1", "--run-id", "t3", "--no-eval", "--downscale", "2", "--set", "mapping.first_iterations=2")
    assert invoke(workspace, *args).exit_code == 0
    res = CliRunner().invoke(cli, ["--workspace", str(workspace), "run", *args])
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert invoke(workspace, *args, "--overwrite").exit_code == 0
