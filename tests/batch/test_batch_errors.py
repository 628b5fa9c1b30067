"""Bad input to gsffkit batch: each case one line on stderr, exit 2, before any job starts
(no batch folder, no store, no run in the workspace)."""

from __future__ import annotations

import socket

import pytest

from tests.helpers.cli_runner import invoke


def _refused_port() -> int:
    """A local TCP port nothing listens on (bound, then closed)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fails_before_any_job(r, ws, *needles):
    assert r.exit_code == 2, (r.exit_code, r.stdout, r.stderr, r.exception)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    assert not (ws / "batches").exists() and not (ws / "runs").exists() and not (ws / "sequences").exists()
    return lines[0]


@pytest.mark.parametrize("edit,needles", [
    (lambda t: t.replace("[grid]\n", "[grid]\npresets = [\"cpu\"]\n"), ("unknown key 'grid.presets'",
                                                                         "did you mean 'grid.preset'", "param=grid.presets")),
    (lambda t: "colour = 1\n" + t, ("unknown key 'colour'", "param=colour")),
    (lambda t: t.replace("width = 64", "width = 64, bogus = 1"), ("sequences[0]", "does not resolve")),
    (lambda t: t.replace('priors = ["gt", "none"]', "priors = []"), ("grid.priors is an empty list", "zero jobs")),
    (lambda t: t.replace('set = [', 'set = ["mapping.iteratons=3", '), ("mapping.iteratons",)),
    (lambda t: t.replace('formats = ["trajectory-tum"]', 'formats = ["obj"]'), ("unknown export format 'obj'",)),
    (lambda t: t.replace("threads = 1", "threads = 0"), ("resources.threads=0", "param=resources.threads")),
    (lambda t: t.replace('preset = "cpu"', 'preset = "fast"'), ("unknown preset 'fast'",)),
    (lambda t: t + "[eval\n", ("not valid TOML",)),
], ids=["unknown-grid-key", "unknown-top-key", "bad-reader-option", "zero-jobs", "bad-set-key", "bad-export",
        "bad-resources", "bad-preset", "bad-toml"])
def test_a_bad_plan_fails_in_one_line(edit, needles, write_plan, tmp_path):
    plan = write_plan(tmp_path)
    plan.write_text(edit(plan.read_text()))
    _fails_before_any_job(invoke(tmp_path / "ws", tmp_path, "batch", str(plan)), tmp_path / "ws", *needles)


def test_a_sequence_that_does_not_resolve(tmp_path):
    data = tmp_path / "data"
    (data / "replica").mkdir(parents=True)
    plan = tmp_path / "p.toml"
    plan.write_text('[[sequences]]\nspec = "tum/fr1_nothere"\n')
    line = _fails_before_any_job(invoke(tmp_path / "ws", data, "batch", str(plan)), tmp_path / "ws",
                                 "sequences[0] 'tum/fr1_nothere' does not resolve", "not found under the data root")
    assert str(data) in line
    r = invoke(tmp_path / "ws", data, "batch", "--sequences", "replica/*", "--preset", "cpu")
    _fails_before_any_job(r, tmp_path / "ws", "'replica/*' matches no store", "param=sequences[0].spec")


def test_a_ray_address_that_does_not_answer(write_plan, tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'gsffkit[ray]')")
    port = _refused_port()
    r = invoke(tmp_path / "ws", tmp_path, "batch", str(write_plan(tmp_path)), "--backend", "ray",
               "--address", f"127.0.0.1:{port}")
    _fails_before_any_job(r, tmp_path / "ws", f"Ray address '127.0.0.1:{port}' does not answer", "param=--address")


def test_flags_that_do_not_go_together(write_plan, tmp_path):
    plan = str(write_plan(tmp_path))
    for args, needle in (([plan, "--sequences", "synthetic/room"], "not both"),
                         ([plan, "--preset", "cpu"], "--preset go with --sequences"),
                         ([], "give a PLAN file or --sequences"),
                         ([plan, "--address", "auto"], "--address is for --backend ray")):
        _fails_before_any_job(invoke(tmp_path / "ws", tmp_path, "batch", *args), tmp_path / "ws", needle)


def test_a_worker_that_cannot_see_the_workspace_is_named(tmp_path):
    """The shared-storage check: a worker whose path holds no marker (another machine's disk)
    answers with the problem, and the driver turns it into one line naming the host."""
    from gsffkit.batch.backends import _marker_problem, _write_marker
    from gsffkit.batch.jobs import check_marker
    from gsffkit.errors import WorkspaceError

    token = _write_marker(str(tmp_path / "shared"))
    assert check_marker(str(tmp_path / "shared"), token) == (socket.gethostname(), "")
    host, problem = check_marker(str(tmp_path / "elsewhere"), token)
    assert "cannot read" in problem and "elsewhere" in problem
    with pytest.raises(WorkspaceError, match=f"a worker on {host} cannot see the workspace: cannot read .*"
                                             "storage every worker mounts at the same path"):
        _marker_problem(str(tmp_path / "shared"), token, [(host, "")] + [(host, problem)])
