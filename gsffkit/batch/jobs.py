"""One batch job, as a worker process runs it, and the records a batch keeps in the workspace.

    batches/<plan-name>/plan.json          the plan's jobs (what ``--status`` reads)
    batches/<plan-name>/jobs/<key>.json    one JobRecord per job: its run id, state, error
    batches/<plan-name>/logs/<key>.log     the job's log (every attempt appended)
    batches/<plan-name>/results/           results.csv / .md / .html (gsffkit.batch.table)
    batches/.locks/                        one lock file per sequence store (ingest)

A job is idempotent: :func:`execute_job` ingests the store if it is missing, resumes the run's
partial folder if there is one, skips a finished run, then evaluates and exports what is not
there yet. Its run id is derived from the job's key, so a second attempt finds the first one's
work. Errors end the job, never the batch: the record holds the one-line message.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import socket
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gsffkit.atomic import atomic_write_text
from gsffkit.batch.plan import EvalSpec, Job
from gsffkit.errors import GsffError, WorkspaceError, where
from gsffkit.workspace import Workspace

log = logging.getLogger(__name__)

PENDING, RUNNING, DONE, FAILED = "pending", "running", "done", "failed"


@dataclass(frozen=True)
class JobRecord:
    key: str
    run_id: str
    sequence: str  # dataset/name
    label: str  # the option set, readable
    status: str = PENDING
    attempts: int = 0
    host: str = ""
    pid: int = 0
    started: float = 0.0  # unix time of the last attempt's start
    finished: float = 0.0
    wall_s: float = 0.0  # wall-clock seconds over all attempts
    error: str = ""
    log: str = ""
    run_dir: str = ""
    exports: tuple[str, ...] = ()
    steps: tuple[str, ...] = ()  # what the last attempt did: ingest, run, resume, eval, export:<fmt>

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["exports"], d["steps"] = list(self.exports), list(self.steps)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "JobRecord":
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        d["exports"], d["steps"] = tuple(d.get("exports", ())), tuple(d.get("steps", ()))
        return cls(**d)


@dataclass(frozen=True)
class BatchDir:
    """The folder of one batch inside the workspace."""

    root: Path

    @classmethod
    def of(cls, workspace: Workspace, name: str) -> "BatchDir":
        return cls(Path(workspace.root) / "batches" / name)

    @property
    def plan(self) -> Path:
        return self.root / "plan.json"

    @property
    def results(self) -> Path:
        return self.root / "results"

    def record_path(self, key: str) -> Path:
        return self.root / "jobs" / f"{key}.json"

    def log_path(self, key: str) -> Path:
        return self.root / "logs" / f"{key}.log"

    def lock_path(self, dataset: str, name: str) -> Path:
        return self.root.parent / ".locks" / f"{dataset}__{name}.lock"

    def read_record(self, job: Job) -> JobRecord:
        p = self.record_path(job.key)
        if p.is_file():
            try:
                return JobRecord.from_dict(json.loads(p.read_text()))
            except (json.JSONDecodeError, TypeError, KeyError):
                log.warning("job record %s is damaged; treating the job as not started", p)
        return JobRecord(job.key, job.run_id, job.sequence_key, job.options.label(), log=str(self.log_path(job.key)))

    def write_record(self, rec: JobRecord) -> None:
        atomic_write_text(self.record_path(rec.key), json.dumps(rec.to_dict(), indent=1))


@dataclass(frozen=True)
class JobContext:
    """What every job of a batch shares (picklable: it travels to worker processes)."""

    workspace: str  # absolute
    data_root: str  # absolute
    batch_dir: str  # absolute
    threads: int = 1
    eval: EvalSpec = EvalSpec()
    exports: tuple[str, ...] = ()


def run_dir_of(ctx: JobContext, job: Job) -> Path:
    return Workspace(ctx.workspace).runs_dir(job.dataset, job.name) / job.run_id


def is_complete(ctx: JobContext, job: Job, rec: JobRecord) -> bool:
    """The job has nothing left to do: recorded done, and its run, metrics and exports are there."""
    if rec.status != DONE:
        return False
    run_dir = run_dir_of(ctx, job)
    if not (run_dir / "config.json").is_file():
        return False
    if ctx.eval.enabled and not (run_dir / "metrics.json").is_file():
        return False
    done_formats = {e.split("=", 1)[0] for e in rec.exports}
    if not set(ctx.exports) <= done_formats:
        return False
    return all(Path(e.split("=", 1)[1]).exists() for e in rec.exports if "=" in e)


# ----------------------------------------------------------------------------- the worker side
def execute_job(job: Job, ctx: JobContext) -> JobRecord:
    """Run one job to the end in this process; returns its final record (status done or
    failed). Only a dying process leaves the record at ``running``."""
    import torch

    bdir = BatchDir(Path(ctx.batch_dir))
    prev = bdir.read_record(job)
    torch.set_num_threads(ctx.threads)
    handler = _attach_log(bdir.log_path(job.key))
    t0 = time.time()
    rec = dataclasses.replace(prev, status=RUNNING, attempts=prev.attempts + 1, host=socket.gethostname(),
                              pid=os.getpid(), started=t0, finished=0.0, error="", steps=())
    bdir.write_record(rec)
    log.info("job %s (%s, %s), attempt %d, pid %d on %s", job.key, job.sequence_key, job.options.label(),
             rec.attempts, rec.pid, rec.host)
    steps: list[str] = []
    try:
        run_dir, exports = _do_job(job, ctx, bdir, rec, steps)
        rec = dataclasses.replace(rec, status=DONE, run_dir=str(run_dir), exports=exports)
    except GsffError as exc:
        log.error("job %s failed: %s", job.key, exc)
        rec = dataclasses.replace(rec, status=FAILED, error=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except Exception as exc:  # a bug or a library failure: the traceback goes to the job's log
        log.error("job %s failed with an unexpected error:\n%s", job.key, traceback.format_exc())
        first = (str(exc).splitlines() or [""])[0]
        rec = dataclasses.replace(rec, status=FAILED, error=f"{type(exc).__name__}: {first}")
    finally:
        logging.getLogger("gsffkit").removeHandler(handler)
        handler.close()
    t1 = time.time()
    rec = dataclasses.replace(rec, finished=t1, wall_s=prev.wall_s + (t1 - t0), steps=tuple(steps))
    bdir.write_record(rec)
    with contextlib.suppress(OSError):
        with open(bdir.log_path(job.key), "a", encoding="utf-8") as f:
            f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} job {job.key}: {rec.status}"
                    f"{' - ' + rec.error if rec.error else ''} ({t1 - t0:.1f} s)\n")
    return rec


def _attach_log(path: Path) -> logging.Handler:
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.INFO)
    root = logging.getLogger("gsffkit")
    root.addHandler(handler)
    if root.getEffectiveLevel() > logging.INFO:
        root.setLevel(logging.INFO)  # a worker process has no CLI handler: the job's log is its output
    return handler


def _do_job(job: Job, ctx: JobContext, bdir: BatchDir, rec: JobRecord, steps: list[str]) -> tuple[Path, tuple]:
    from gsffkit import pipeline
    from gsffkit.runinfo import OPTIONS_FILE, partial_dir

    ws = Workspace(ctx.workspace)
    _ensure_store(job, ctx, ws, bdir, steps)
    runs_dir = ws.runs_dir(job.dataset, job.name)
    run_dir = runs_dir / job.run_id
    if (run_dir / "config.json").is_file():
        log.info("run %s is already finished; not running it again", run_dir)
    else:
        resume = (partial_dir(runs_dir, job.run_id) / OPTIONS_FILE).is_file()
        steps.append("resume" if resume else "run")
        out = pipeline.run(job.sequence_key, workspace=ws, options=job.options.run_options(job.run_id, resume=resume))
        run_dir = out.run_dir
    if ctx.eval.enabled and not (run_dir / "metrics.json").is_file():
        steps.append("eval")
        pipeline.evaluate(str(run_dir), workspace=ws, every=ctx.eval.every)
    done = {e.split("=", 1)[0]: e for e in rec.exports if "=" in e and Path(e.split("=", 1)[1]).exists()}
    for fmt in ctx.exports:
        if fmt in done:
            continue
        steps.append(f"export:{fmt}")
        # the run folder belongs to this job: files an earlier, killed attempt wrote are replaced
        paths = pipeline.export(fmt, str(run_dir), workspace=ws, overwrite=True)
        done[fmt] = f"{fmt}={paths[0]}"
    return run_dir, tuple(done[f] for f in ctx.exports if f in done)


def _ensure_store(job: Job, ctx: JobContext, ws: Workspace, bdir: BatchDir, steps: list[str]) -> None:
    """Ingest the job's sequence unless its store exists, then build its prior cache unless it
    is there. Jobs of the same sequence take turns here (an OS file lock, released when its
    holder dies): the workspace's own entry locks refuse a second concurrent writer of a store
    or a prior cache, they do not wait for it."""
    from gsffkit import pipeline
    from gsffkit.io.store import SequenceStore
    from gsffkit.priors import resolve_auto

    store = ws.sequence_dir(job.dataset, job.name)
    with _file_lock(bdir.lock_path(job.dataset, job.name)):
        if not (store / "manifest.json").is_file():
            steps.append("ingest")
            seq = job.sequence
            res = pipeline.ingest(seq.spec, workspace=ws, data_root=ctx.data_root, fmt=seq.format, name=job.name,
                                  options=seq.options_dict(), store_overrides=seq.store)
            if res.sequence.key != job.sequence_key:
                raise WorkspaceError(f"ingest wrote {res.sequence.key}, the plan resolved {job.sequence_key}"
                                     + where(res.sequence.path))
        if job.options.priors == "none" or Path(job.options.priors).is_dir():
            return
        with SequenceStore(store) as src:
            kind = resolve_auto(job.options.priors, src)
        if kind != "none":
            res = pipeline.priors(job.sequence_key, kind=kind, workspace=ws, resume=True)
            if not res.cached:
                steps.append("priors")


@contextlib.contextmanager
def _file_lock(path: Path):
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


# ----------------------------------------------------------------------------- shared storage
def check_marker(workspace: str, token: str) -> tuple[str, str]:
    """Worker side of the shared-storage check: read the marker the driver wrote into
    ``workspace`` and answer with one of its own. Returns (host, problem; "" when fine)."""
    host = socket.gethostname()
    marker = Path(workspace) / "batches" / f".marker-{token}"
    try:
        seen = marker.read_text()
    except OSError as exc:
        return host, f"cannot read {marker} ({exc.strerror or exc})"
    if seen != token:
        return host, f"{marker} holds something else than the driver wrote (another workspace under that path?)"
    try:
        atomic_write_text(marker.with_name(f"{marker.name}.{host}-{os.getpid()}"), token)
    except OSError as exc:
        return host, f"cannot write into {marker.parent} ({exc.strerror or exc})"
    return host, ""
