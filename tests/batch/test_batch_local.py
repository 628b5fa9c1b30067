"""gsffkit batch on the local backend: every job runs, the table holds each run's own numbers,
a finished plan reruns without work, --status reads it back, and a worker killed mid-job
(SIGKILL) costs a resume, not the batch."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

from gsffkit.runinfo import RunPaths, read_run_info
from tests.helpers.cli_runner import invoke, ok

METRIC_KEYS = ("ate_rmse_cm", "psnr_db", "ssim", "depth_l1_cm", "miou_percent", "accuracy_percent")


def _metrics(run_dir: Path) -> dict:
    """The headline numbers straight from metrics.json (the reference the table must match)."""
    m = json.loads((Path(run_dir) / "metrics.json").read_text())
    sem = m.get("semantic") or {}
    return {"ate_rmse_cm": m["ate_rmse_cm"], "psnr_db": m["render"]["psnr_db"], "ssim": m["render"]["ssim"],
            "depth_l1_cm": m["render"]["depth_l1_cm"], "miou_percent": sem.get("miou_percent"),
            "accuracy_percent": sem.get("pixel_accuracy_percent")}


def test_local_batch_runs_every_job_and_tabulates_them(local_batch):
    summary, ws, _ = local_batch
    assert len(summary.jobs) == 4 and summary.done == 4 and not summary.failed and summary.skipped == 0
    assert {(j.sequence_key, j.options.priors) for j in summary.jobs} == {
        (f"synthetic/{s}", p) for s in ("room", "office") for p in ("gt", "none")}
    rows = list(csv.DictReader(summary.results.csv.open()))
    assert len(rows) == 4
    for job, row in zip(summary.jobs, rows):
        rec = summary.records[job.key]
        # the job record maps the job's hash to its run; the run is where the plan says
        saved = json.loads((summary.folder / "jobs" / f"{job.key}.json").read_text())
        assert saved["run_id"] == job.run_id == Path(rec.run_dir).name and saved["status"] == "done"
        run_dir = ws / "runs" / job.dataset / job.name / job.run_id
        info = read_run_info(run_dir)
        assert info.priors == job.options.priors and info.preset == "cpu" and len(info.frame_indices) == 6
        ref = _metrics(run_dir)
        for k in METRIC_KEYS:
            assert (row[k] == "") == (ref[k] is None), k
            if ref[k] is not None:
                assert float(row[k]) == ref[k], k
        assert (ref["miou_percent"] is None) == (job.options.priors == "none")
        assert float(row["peak_memory_mb"]) == info.peak_memory_mb and float(row["wall_s"]) > 0
        assert Path(saved["exports"][0].split("=", 1)[1]).read_text() == (RunPaths(run_dir).exports
                                                                          / "trajectory.tum.txt").read_text()
        log = Path(rec.log).read_text()
        assert f"job {job.key}" in log and "run written to" in log and "done" in log.splitlines()[-1]
    # each store ingested once, each gt job's prior cache built once (jobs of a sequence take turns)
    steps = {(j.sequence_key, j.options.priors): summary.records[j.key].steps for j in summary.jobs}
    for s in ("synthetic/room", "synthetic/office"):
        assert [steps[s, p][:1] == ("ingest",) for p in ("gt", "none")].count(True) == 1
        assert "priors" in steps[s, "gt"] and "priors" not in steps[s, "none"]
        for p in ("gt", "none"):
            assert [x for x in steps[s, p] if x not in ("ingest", "priors")] == ["run", "eval", "export:trajectory-tum"]

    class Cells(HTMLParser):
        rows: list = []

        def handle_starttag(self, tag, attrs):
            if tag == "tr":
                self.rows.append([])

        def handle_data(self, data):
            if self.rows and self.lasttag == "td":
                self.rows[-1].append(data)

    parser = Cells()
    parser.feed(summary.results.html.read_text())
    body = [r for r in parser.rows if r]
    assert len(body) == 4 and all(r[2] == "done" for r in body)
    assert float(body[0][3]) == round(float(rows[0]["ate_rmse_cm"]), 3)
    md = summary.results.markdown.read_text().splitlines()
    assert sum(1 for line in md if line.startswith("| synthetic/")) == 4


def test_rerunning_a_finished_plan_does_no_work(local_batch, write_plan, tmp_path):
    from gsffkit.batch import read_plan, run_batch
    from gsffkit.workspace import Workspace

    summary, ws, data = local_batch
    plan = read_plan(write_plan(tmp_path))
    runs = sorted((ws / "runs").rglob("run.json"))
    before = {p: p.stat().st_mtime_ns for p in runs}
    t0 = time.perf_counter()
    again = run_batch(plan, workspace=Workspace(ws), data_root=data)
    seconds = time.perf_counter() - t0
    assert again.skipped == 4 and again.backend == "" and again.done == 4
    assert {p: p.stat().st_mtime_ns for p in runs} == before and len(runs) == 4
    assert [r.metrics for r in again.rows] == [r.metrics for r in summary.rows]
    assert seconds < 5, seconds


def test_status_prints_the_results_table(local_batch, write_plan, tmp_path):
    summary, ws, data = local_batch
    r = ok(invoke(ws, data, "batch", str(write_plan(tmp_path)), "--status"))
    lines = r.stdout.splitlines()
    assert lines[0].split()[:4] == ["sequence", "options", "state", "ATE"]
    body = [line for line in lines if line.startswith("synthetic/")]
    assert len(body) == 4 and all(" done " in line for line in body)
    assert lines[-1].startswith("batch tiny: 4 done")
    room_gt = next(row for row in summary.rows if row.sequence == "synthetic/room" and " gt " in row.options)
    assert f"{room_gt.metrics.ate_rmse_cm:.3f}" in next(line for line in body if line.startswith("synthetic/room")
                                                        and " gt " in line)
    bad = invoke(ws, data, "batch", "--sequences", "synthetic/room", "--status")
    assert bad.exit_code == 2 and "no batch 'cli-" in bad.stderr and "have: tiny" in bad.stderr


def test_a_killed_worker_resumes_its_job_and_a_failed_job_does_not_stop_the_batch(local_batch, write_plan,
                                                                                   tmp_path):
    """One worker, two jobs: the room/gt job of the local batch (killed after its second
    checkpoint) and a job whose frame range is past the store (fails). The batch finishes with
    exit code 1, the failure in one line with its log, and the killed job equal to the
    uninterrupted run of the local batch."""
    summary, ws_ref, _ = local_batch
    ref_job = next(j for j in summary.jobs if j.sequence_key == "synthetic/room" and j.options.priors == "gt")
    plan = write_plan(tmp_path, name="kill", sequences=("room",), priors=("gt",), frames=("0:6", "50:60"))
    ws, data = tmp_path / "ws", tmp_path / "data"
    data.mkdir()
    gsffkit = Path(sys.executable).with_name("gsffkit")
    proc = subprocess.Popen([str(gsffkit), "-q", "--workspace", str(ws), "--data-root", str(data), "batch", str(plan),
                             "--workers", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    runs = ws / "runs" / "synthetic" / "room"
    state = runs / f".{ref_job.run_id}.partial" / "checkpoint" / "state.json"
    record = ws / "batches" / "kill" / "jobs" / f"{ref_job.key}.json"
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        try:
            position = json.loads(state.read_text())["position"]
            pid = json.loads(record.read_text())["pid"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.02)
            continue
        if position >= 2:
            os.kill(pid, signal.SIGKILL)
            killed = pid
        time.sleep(0.01)
    out, err = proc.communicate(timeout=180)
    assert killed is not None, f"the job was not caught mid-run\n{out}\n{err}"
    assert proc.returncode == 1, f"{out}\n{err}"
    failed = [line for line in out.splitlines() if line.startswith("  failed ")]
    assert len(failed) == 1 and "frames" in failed[0] and "(log: " in failed[0]
    assert Path(failed[0].rsplit("(log: ", 1)[1].rstrip(")")).is_file()
    assert "2 jobs, 1 done" in out and "1 failed" in out

    rec = json.loads(record.read_text())
    assert rec["status"] == "done" and rec["attempts"] == 2 and "resume" in rec["steps"] and rec["pid"] != killed
    resumed, reference = runs / ref_job.run_id, ws_ref / "runs" / "synthetic" / "room" / ref_job.run_id
    assert read_run_info(resumed).extra["resumed"] is True and read_run_info(reference).extra["resumed"] is False
    assert RunPaths(resumed).trajectory.read_bytes() == RunPaths(reference).trajectory.read_bytes()
    assert _metrics(resumed) == _metrics(reference)
