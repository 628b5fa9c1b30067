"""``gsffkit batch``: resolve a plan into jobs, run those not finished on a backend, and write
one results table.

The driver (this module, in the ``gsffkit batch`` process) never runs SLAM itself: it checks the
plan, skips the jobs whose records say they are complete (so a finished plan reruns in about a
second), checks that the workers see the workspace, submits the rest, rewrites the results
table after each finished job and reports progress through a :data:`gsffkit.log.ProgressFn`
(stage ``batch``: done / total, with running, failed and an ETA in ``info``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from gsffkit.atomic import atomic_write_text
from gsffkit.batch.backends import LocalBackend, RayBackend, local_workers
from gsffkit.batch.jobs import DONE, FAILED, RUNNING, BatchDir, JobContext, JobRecord, is_complete
from gsffkit.batch.plan import BatchConfig, BatchPlan, EvalSpec, Job, resolve_jobs
from gsffkit.batch.table import BatchRow, ResultPaths, collect_rows, write_results
from gsffkit.config import FieldError
from gsffkit.errors import ConfigError, WorkspaceError, where
from gsffkit.log import ProgressFn, report
from gsffkit.workspace import Workspace

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class BatchSummary:
    name: str
    folder: Path
    jobs: tuple[Job, ...]
    records: dict[str, JobRecord]  # job key -> its final record
    skipped: int  # complete before this call: not run again
    rows: tuple[BatchRow, ...]
    results: ResultPaths
    backend: str  # what ran the jobs ("" when there was nothing to run)
    seconds: float

    @property
    def failed(self) -> list[JobRecord]:
        return [self.records[j.key] for j in self.jobs if self.records[j.key].status == FAILED]

    @property
    def done(self) -> int:
        return sum(1 for j in self.jobs if self.records[j.key].status == DONE)


def run_batch(plan: BatchPlan, *, workspace: Workspace | None = None, data_root: str | Path = "./data",
              backend: str = "local", address: str | None = None, resources: BatchConfig | None = None,
              progress: ProgressFn | None = None) -> BatchSummary:
    """Run every job of ``plan`` that is not complete yet; see the module docstring.

    ``resources`` (threads, workers, memory, retries) replaces the plan's ``[resources]``.
    Plan errors, a sequence that does not resolve, a Ray address that does not answer and a
    workspace the workers cannot see are raised before any job starts. A failed job is in
    the summary (``failed``), not raised.
    """
    t0 = time.perf_counter()
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r} (local | ray)" + where(param="--backend"))
    if address and backend != "ray":
        raise ConfigError("--address is for --backend ray" + where(param="--address"))
    res = resources or plan.resources
    ws = Workspace(Path(workspace.root if workspace else Workspace().root).resolve())
    jobs = resolve_jobs(plan, ws, data_root)
    bdir = BatchDir.of(ws, plan.name)
    ctx = JobContext(str(ws.root), str(Path(data_root).resolve()), str(bdir.root), res.threads, plan.eval,
                     plan.exports)
    records = {j.key: bdir.read_record(j) for j in jobs}
    todo = [j for j in jobs if not is_complete(ctx, j, records[j.key])]
    skipped = len(jobs) - len(todo)
    log.info("batch %s: %d jobs, %d complete already, %d to run", plan.name, len(jobs), skipped, len(todo))
    described = ""
    if todo:
        runner = (LocalBackend(local_workers(res.threads, res.workers), res.retries) if backend == "local"
                  else RayBackend(address, res.threads, res.memory_mb, res.retries))
        runner.start()
        try:
            runner.check_workspace(ctx.workspace)
            _write_plan(bdir, plan, jobs, ctx)  # only now: a plan rejected above leaves no batch folder
            described = runner.describe()
            log.info("batch %s: running %d jobs on %s", plan.name, len(todo), described)
            _dispatch(runner, jobs, todo, ctx, bdir, records, progress, skipped, plan.name)
        finally:
            runner.close()
    else:
        _write_plan(bdir, plan, jobs, ctx)
    rows = collect_rows(jobs, ctx, records)
    paths = write_results(rows, bdir.results, f"gsffkit batch {plan.name}")
    return BatchSummary(plan.name, bdir.root, tuple(jobs), records, skipped, tuple(rows), paths, described,
                        time.perf_counter() - t0)


def _dispatch(runner, jobs: list[Job], todo: list[Job], ctx: JobContext, bdir: BatchDir,
              records: dict[str, JobRecord], progress: ProgressFn | None, skipped: int, name: str) -> None:
    total = len(jobs)
    t_start = time.perf_counter()
    finished = [0]  # jobs finished in this call
    in_flight = {j.key: j for j in todo}

    def tick() -> None:
        running = sum(1 for j in in_flight.values() if bdir.read_record(j).status == RUNNING)
        failed = sum(1 for j in jobs if records[j.key].status == FAILED and j.key not in in_flight)
        info = {"running": running, "failed": failed, "skipped": skipped}
        if finished[0]:  # throughput so far: covers however many jobs run at once
            info["eta_s"] = round((time.perf_counter() - t_start) / finished[0] * len(in_flight))
        report(progress, "batch", total - len(in_flight), total, **info)

    def on_record(rec: JobRecord) -> None:
        records[rec.key] = rec
        in_flight.pop(rec.key, None)
        finished[0] += 1
        log.info("job %s %s: %s%s", rec.key, rec.sequence, rec.status, f" - {rec.error}" if rec.error else "")
        write_results(collect_rows(jobs, ctx, records), bdir.results, f"gsffkit batch {name}")

    tick()
    runner.run(todo, ctx, on_record, tick)
    tick()


def _write_plan(bdir: BatchDir, plan: BatchPlan, jobs: list[Job], ctx: JobContext) -> None:
    doc = {"name": plan.name, "source": plan.source, "eval": dataclasses.asdict(plan.eval),
           "exports": list(plan.exports), "resources": dataclasses.asdict(plan.resources),
           "workspace": ctx.workspace, "data_root": ctx.data_root, "jobs": [j.to_dict() for j in jobs]}
    text = json.dumps(doc, indent=1)
    if not bdir.plan.is_file() or bdir.plan.read_text() != text:
        atomic_write_text(bdir.plan, text)


# ----------------------------------------------------------------------------- --status
@dataclass(frozen=True)
class BatchStatus:
    name: str
    folder: Path
    rows: tuple[BatchRow, ...]
    counts: dict[str, int]  # state -> jobs


def batch_status(name: str, workspace: Workspace | None = None) -> BatchStatus:
    """The results table of batch ``name`` as it stands (it may still be running): reads the
    workspace only. A job recorded ``running`` on this host by a process that is gone shows
    as ``interrupted``."""
    ws = Workspace(Path(workspace.root if workspace else Workspace().root).resolve())
    bdir = BatchDir.of(ws, name)
    if not bdir.plan.is_file():
        have = sorted(p.name for p in (ws.root / "batches").iterdir() if (p / "plan.json").is_file()) \
            if (ws.root / "batches").is_dir() else []
        raise WorkspaceError(f"no batch '{name}' in workspace {ws.root} (have: {', '.join(have) or 'none'})"
                             + where(bdir.plan))
    try:
        doc = json.loads(bdir.plan.read_text())
        jobs = [Job.from_dict(d) for d in doc["jobs"]]
        evals = EvalSpec(**doc.get("eval", {}))
    except (json.JSONDecodeError, KeyError, TypeError, FieldError) as exc:
        raise WorkspaceError(f"the batch's plan.json is damaged ({exc})" + where(bdir.plan)) from None
    ctx = JobContext(str(ws.root), doc.get("data_root", ""), str(bdir.root), eval=evals,
                     exports=tuple(doc.get("exports", ())))
    records = {}
    for j in jobs:
        rec = bdir.read_record(j)
        if rec.status == RUNNING and rec.host == socket.gethostname() and not _alive(rec.pid):
            rec = dataclasses.replace(rec, status="interrupted")
        records[j.key] = rec
    rows = tuple(collect_rows(jobs, ctx, records))
    counts: dict[str, int] = {}
    for r in rows:
        counts[r.status] = counts.get(r.status, 0) + 1
    return BatchStatus(name, bdir.root, rows, counts)


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
