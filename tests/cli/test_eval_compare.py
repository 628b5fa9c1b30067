"""The results table (gsffkit.eval.table) and `gsffkit eval A B ...`, the comparison of runs."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from gsffkit.cli.main import cli
from gsffkit.errors import EvalError, GsffError
from gsffkit.eval.table import COLUMNS, ResultsRow, write_table
from tests.helpers import fakerun


def _rows():
    return [ResultsRow("fake/plane/a", 1.23456, 30.125, 0.91234, 2.5, 80.0, 95.5, 12.0, 2.25, source="a"),
            ResultsRow("fake/plane/b|x", 0.5, None, 0.95, None, None, None, None, None)]


def test_write_table_three_formats(tmp_path):
    paths = write_table(_rows(), tmp_path / "t", title="two runs")
    with paths.csv.open(newline="") as f:
        got = list(csv.DictReader(f))
    assert [r["label"] for r in got] == ["fake/plane/a", "fake/plane/b|x"]
    for want, row in zip(_rows(), got):
        for c in COLUMNS:
            v = want.value(c.key)
            assert (row[c.key] == "") if v is None else (float(row[c.key]) == v)
    md = paths.markdown.read_text().splitlines()
    table = [ln for ln in md if ln.startswith("| ")]
    assert len(table) == 3  # header + 2 rows
    assert "**0.500**" in table[2] and "fake/plane/b\\|x" in table[2]  # best ATE (lower) in bold, pipe escaped
    assert "**30.12**" not in table[1]  # a column with one value has no "best"
    html = paths.html.read_text()
    assert html.count("<tr>") == 3 and "http" not in html and "<script" not in html


def test_write_table_refuses_duplicates_empty_and_existing(tmp_path):
    rows = _rows()
    with pytest.raises(EvalError, match="appears twice"):
        write_table([rows[0], rows[0]], tmp_path / "d")
    assert not (tmp_path / "d").exists()
    with pytest.raises(EvalError, match="at least one row"):
        write_table([], tmp_path / "e")
    write_table(rows, tmp_path / "t")
    with pytest.raises(GsffError, match="--overwrite"):
        write_table(rows[:1], tmp_path / "t")
    assert len(list(csv.DictReader((tmp_path / "t" / "table.csv").open()))) == 2  # left as it was
    write_table(rows[:1], tmp_path / "t", overwrite=True)
    assert len(list(csv.DictReader((tmp_path / "t" / "table.csv").open()))) == 1


def test_row_from_run_reads_metrics_and_run_json(tmp_path):
    run = tmp_path / "runs" / "fake" / "plane" / "r1"
    run.mkdir(parents=True)
    with pytest.raises(EvalError, match="no metrics.json"):
        ResultsRow.from_run(run)
    metrics = {"ate_rmse_cm": 0.25, "render": {"psnr_db": None, "ssim": 0.8, "depth_l1_cm": 1.5, "render_fps": 9.0},
               "semantic": {"miou_percent": 75.0, "pixel_accuracy_percent": 90.0}}
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "run.json").write_text(json.dumps({"fps": 3.5}))
    r = ResultsRow.from_run(run)
    assert r.label == "fake/plane/r1" and r.ate_rmse_cm == 0.25 and r.psnr_db is None and r.ssim == 0.8
    assert (r.depth_l1_cm, r.miou_percent, r.accuracy_percent, r.render_fps, r.slam_fps) == (1.5, 75, 90, 9, 3.5)
    assert not any(isinstance(v, float) and math.isnan(v) for v in vars(r).values())


# ----------------------------------------------------------------------------- gsffkit eval A B ...
@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """One stored sequence and three runs over it: r1 (trajectory = GT) and r2 (perturbed)
    evaluated through the CLI, r3 not evaluated."""
    store_mod = pytest.importorskip("gsffkit.io.store")
    root = tmp_path_factory.mktemp("ws")
    gmap = fakerun.make_map(n_side=10)
    poses = fakerun.gt_poses(6)
    src = fakerun.make_source(gmap, poses, rgb_offset=0.1, depth_offset=0.02)
    store_mod.write_store(src, root / "sequences" / "fake" / "plane")
    est = poses.copy()
    est[:, :3, 3] += np.random.default_rng(0).normal(scale=0.01, size=(6, 3))
    for run_id, traj in (("r1", poses), ("r2", est), ("r3", poses)):
        fakerun.make_run(root, gmap, traj, run_id=run_id, keyframes=(0, 2, 4))
    for run_id in ("r1", "r2"):
        r = _invoke(root, "-q", "eval", run_id, "--every", "5", "--backend", "torch")
        assert r.exit_code == 0, r.output
    return root


def _invoke(ws, *args):
    return CliRunner().invoke(cli, ["--workspace", str(ws), *args])


def _run(ws, run_id):
    return ws / "runs" / "fake" / "plane" / run_id


def test_compare_two_runs_rows_equal_their_metrics(workspace):
    r = _invoke(workspace, "eval", "r1", "fake/plane/r2")
    assert r.exit_code == 0, r.output
    out = workspace / "comparisons" / "r1-vs-r2"
    assert sorted(p.name for p in out.iterdir()) == ["table.csv", "table.html", "table.md"]
    with (out / "table.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [row["label"] for row in rows] == ["fake/plane/r1", "fake/plane/r2"]
    for row, run_id in zip(rows, ("r1", "r2")):
        m = json.loads((_run(workspace, run_id) / "metrics.json").read_text())
        info = json.loads((_run(workspace, run_id) / "run.json").read_text())
        want = {"ate_rmse_cm": m["ate_rmse_cm"], "psnr_db": m["render"]["psnr_db"], "ssim": m["render"]["ssim"],
                "depth_l1_cm": m["render"]["depth_l1_cm"], "miou_percent": m["semantic"]["miou_percent"],
                "accuracy_percent": m["semantic"]["pixel_accuracy_percent"],
                "render_fps": m["render"]["render_fps"], "slam_fps": info["fps"]}
        for key, value in want.items():
            assert float(row[key]) == value, (run_id, key)
        assert row["source"].endswith(run_id)
    assert float(rows[0]["ate_rmse_cm"]) < 1e-6 < float(rows[1]["ate_rmse_cm"])
    md = (out / "table.md").read_text()
    assert f"| fake/plane/r1 | **{float(rows[0]['ate_rmse_cm']):.3f}** |" in md  # the lower ATE in bold
    assert "fake/plane/r1" in r.output and "table.csv" in r.output
    html = (out / "table.html").read_text()
    assert html.count("<tr>") == 3 and "http" not in html


def test_compare_keeps_an_existing_table_and_writes_to_out(workspace, tmp_path):
    first = _invoke(workspace, "eval", "r2", "r1", "--name", "again")
    assert first.exit_code == 0, first.output
    before = (workspace / "comparisons" / "again" / "table.csv").read_text()
    r = _invoke(workspace, "eval", "r1", "r2", "--name", "again")
    assert r.exit_code == 2 and "--overwrite" in r.output and len(r.output.strip().splitlines()) == 1
    assert (workspace / "comparisons" / "again" / "table.csv").read_text() == before  # still r2 first
    r = _invoke(workspace, "eval", "r1", "r2", "--name", "again", "--overwrite")
    assert r.exit_code == 0
    assert (workspace / "comparisons" / "again" / "table.csv").read_text() != before
    r = _invoke(workspace, "eval", "r1", "r2", "--out", str(tmp_path / "cmp"))
    assert r.exit_code == 0 and (tmp_path / "cmp" / "table.md").is_file()


def test_compare_a_run_without_metrics_is_one_line_and_writes_nothing(workspace):
    r = _invoke(workspace, "eval", "r1", "r3", "--name", "nometrics")
    assert r.exit_code == 2
    assert r.output.strip() == (f"error: the run has no metrics.json; run `gsffkit eval` on it first "
                                f"(path={_run(workspace, 'r3') / 'metrics.json'})")
    assert not (workspace / "comparisons" / "nometrics").exists()


def test_compare_the_same_run_twice_is_an_error(workspace):
    r = _invoke(workspace, "eval", "r1", "fake/plane/r1", "--name", "twice")
    assert r.exit_code == 2 and "run given twice (arguments 1 and 2)" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (workspace / "comparisons" / "twice").exists()


def test_eval_flags_that_do_not_fit_the_mode(workspace):
    r = _invoke(workspace, "eval", "r1", "r2", "--every", "2")
    assert r.exit_code == 2 and "--every is for evaluating one run" in r.output
    r = _invoke(workspace, "eval", "r1", "--out", "x")
    assert r.exit_code == 2 and "--out is for comparing several runs" in r.output
    r = _invoke(workspace, "eval", "r1", "r2", "--name", "a/b")
    assert r.exit_code == 2 and "must be one folder name" in r.output


def test_eval_with_missing_lpips_weights_writes_nothing(workspace, tmp_path):
    r = _invoke(workspace, "-q", "eval", "r3", "--lpips-weights", str(tmp_path / "alex.pth"))
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1
    assert "LPIPS weights file not found" in r.output and "param=--lpips-weights" in r.output
    assert not (_run(workspace, "r3") / "metrics.json").exists()
    assert not (_run(workspace, "r3") / "report").exists()
