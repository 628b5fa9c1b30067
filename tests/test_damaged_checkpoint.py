"""A damaged checkpoint (a flipped byte, a truncated file, broken state.json) is a one-line
error naming the file, exit code 2, in every command that reads it: export, eval, run --resume."""

from __future__ import annotations

import shutil

import pytest

from gsffkit.errors import EngineError

TINY = ("mapping.rho_pc=0.25", "mapping.iterations=5", "mapping.first_iterations=20", "features.iterations=3")


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A workspace with one finished run ('done') and one interrupted one ('cut')."""
    from gsffkit import pipeline
    from gsffkit.workspace import Workspace

    ws = Workspace(tmp_path_factory.mktemp("ws"))
    pipeline.ingest("synthetic/room", workspace=ws, options={"width": 64, "height": 48, "num_frames": 6})
    pipeline.run(workspace=ws, priors="gt", preset="cpu", overrides=TINY, run_id="done", evaluate=False)

    def killer(ev):
        if type(ev).__name__ == "FrameTracked" and ev.position == 4:
            raise Kill()

    with pytest.raises(Kill):
        pipeline.run(workspace=ws, priors="none", preset="cpu", overrides=TINY + ("keyframes.max_interval=2",),
                     run_id="cut", evaluate=False, callback=killer)
    return ws


def _flip(path, offset=-8):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x40
    path.write_bytes(bytes(data))


def _truncate(path):
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])


def _garble(path):
    path.write_text("{not json")


DAMAGE = {"flip": _flip, "truncate": _truncate}


@pytest.fixture
def damaged_run(workspace, tmp_path):
    """A copy of the finished run, and a function that damages one of its checkpoint files."""
    from gsffkit.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    shutil.copytree(workspace.root, ws.root)
    run = ws.resolve_run("done").path
    return ws, run


@pytest.mark.parametrize("how", sorted(DAMAGE))
@pytest.mark.parametrize("name", ["map.safetensors", "state.safetensors"])
def test_export_names_the_damaged_file(damaged_run, how, name):
    from gsffkit import pipeline

    ws, run = damaged_run
    DAMAGE[how](run / "checkpoint" / name)
    with pytest.raises(EngineError, match=f"checkpoint file is damaged.*--resume cannot continue.*{name}"):
        pipeline.export("ply", "done", workspace=ws)
    assert not (run / "exports").exists()  # nothing half-written


def test_eval_and_cli_give_one_line_and_exit_2(damaged_run):
    from tests.helpers.cli_runner import invoke

    ws, run = damaged_run
    _garble(run / "checkpoint" / "state.json")
    for args in (["eval", "done"], ["export", "done", "--format", "ply"]):
        r = invoke(ws.root, ws.root, *args)
        assert r.exit_code == 2, r.output
        lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "state.json" in lines[0] and "Traceback" not in r.output


def test_resume_from_a_damaged_checkpoint_is_refused(workspace, tmp_path):
    from gsffkit import pipeline
    from gsffkit.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    shutil.copytree(workspace.root, ws.root)
    partial = next(ws.root.rglob(".cut.partial"))
    _flip(partial / "checkpoint" / "map.safetensors")
    with pytest.raises(EngineError, match="--resume cannot continue.*map.safetensors"):
        pipeline.run(workspace=ws, resume=True, run_id="cut", evaluate=False)
    assert (partial / "checkpoint" / "state.json").is_file()  # the partial run stays as it was


def test_an_intact_checkpoint_verifies(workspace):
    from gsffkit.engine.checkpoint import CHECKSUMMED, load_map, verify

    ckpt = workspace.resolve_run("done").path / "checkpoint"
    meta = verify(ckpt)
    assert sorted(meta["checksums"]) == sorted(CHECKSUMMED) and len(load_map(ckpt)) > 0
