"""The results table (gsffkit.eval.table) and `gsffkit eval A B ...`, the comparison of runs."""

from __future__ import annotations

import csv
import json
import math

import pytest

from gsffkit.errors import EvalError, GsffError
from gsffkit.eval.table import COLUMNS, ResultsRow, write_table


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
