"""Where jobs run: a local process pool or a Ray cluster. No scheduler of our own: the pool
(:class:`concurrent.futures.ProcessPoolExecutor`) or Ray decides which job runs where; a
backend only submits, waits and reports.

Both check first that every worker sees the workspace (:func:`gsffkit.batch.jobs.check_marker`):
the driver writes a marker, each worker reads it and writes its own answer.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import logging
import multiprocessing
import os
import secrets
import socket
import time
from pathlib import Path
from typing import Callable, Iterable

from gsffkit.atomic import atomic_write_text
from gsffkit.batch.jobs import FAILED, RUNNING, BatchDir, JobContext, JobRecord, check_marker, execute_job
from gsffkit.batch.plan import Job
from gsffkit.errors import ConfigError, WorkspaceError, require, where

log = logging.getLogger(__name__)

OnRecord = Callable[[JobRecord], None]
"""Called in the driver with each job's final record as it arrives."""

POLL_S = 0.5


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS
        return os.cpu_count() or 1


def local_workers(threads: int, workers: int | None = None) -> int:
    """cores // threads per job (at least 1), or ``workers`` when given."""
    return workers if workers else max(1, cpu_count() // max(1, threads))


def _write_marker(workspace: str) -> str:
    token = secrets.token_hex(8)
    atomic_write_text(Path(workspace) / "batches" / f".marker-{token}", token)
    return token


def _drop_markers(workspace: str, token: str) -> None:
    for p in (Path(workspace) / "batches").glob(f".marker-{token}*"):
        with contextlib.suppress(OSError):
            p.unlink()


def _marker_problem(workspace: str, token: str, answers: Iterable[tuple[str, str]]) -> None:
    """Raise on the first worker that could not see the marker, or whose answer the driver cannot see."""
    answers = list(answers)
    for host, problem in answers:
        if problem:
            raise WorkspaceError(f"a worker on {host} cannot see the workspace: {problem}; put the workspace on "
                                 f"storage every worker mounts at the same path" + where(workspace, param="--workspace"))
    replies = list((Path(workspace) / "batches").glob(f".marker-{token}.*"))
    if len(replies) < len({h for h, _ in answers}):
        raise WorkspaceError(f"workers wrote {len(answers)} answers into the workspace but the driver sees "
                             f"{len(replies)}; put the workspace on shared storage" + where(workspace, param="--workspace"))


def lost_record(bdir: BatchDir, job: Job, why: str) -> JobRecord:
    rec = bdir.read_record(job)
    return dataclasses.replace(rec, status=FAILED, error=why, finished=time.time())


# ----------------------------------------------------------------------------- local
class LocalBackend:
    """A pool of ``workers`` spawned processes (spawn: no forked torch state). A worker that
    dies (SIGKILL, out of memory) breaks a ProcessPoolExecutor; the jobs it held are then
    submitted to a fresh pool, up to ``retries`` times each, and resume from their checkpoints."""

    name = "local"

    def __init__(self, workers: int, retries: int = 2):
        self.workers = workers
        self.retries = retries
        self._pool: cf.ProcessPoolExecutor | None = None

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))

    def start(self) -> None:
        self._pool = self._new_pool()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def describe(self) -> str:
        return f"local, {self.workers} worker process{'es' if self.workers != 1 else ''}"

    def check_workspace(self, workspace: str) -> None:
        token = _write_marker(workspace)
        try:
            fut = self._pool.submit(check_marker, workspace, token)
            try:
                answer = fut.result(timeout=300)
            except cf.process.BrokenProcessPool as exc:
                raise WorkspaceError(f"the local worker processes did not start ({exc})") from None
            _marker_problem(workspace, token, [answer])
        finally:
            _drop_markers(workspace, token)

    def run(self, jobs: list[Job], ctx: JobContext, on_record: OnRecord, on_tick: Callable[[], None]) -> None:
        bdir = BatchDir(Path(ctx.batch_dir))
        losses = {j.key: 0 for j in jobs}
        pending = list(jobs)
        while pending:
            if self._pool is None:
                self._pool = self._new_pool()
            futures = {self._pool.submit(execute_job, j, ctx): j for j in pending}
            pending = []
            broken = False
            while futures:
                done, _ = cf.wait(futures, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    job = futures.pop(fut)
                    try:
                        on_record(fut.result())
                    except cf.process.BrokenProcessPool:
                        broken = True
                        # only a job that was running when its worker died counts the loss
                        if bdir.read_record(job).status == RUNNING:
                            losses[job.key] += 1
                            log.warning("the worker running job %s died (attempt %d)", job.key, losses[job.key])
                        if losses[job.key] > self.retries:
                            on_record(lost_record(bdir, job, f"its worker process died {losses[job.key]} times "
                                                             f"(killed, or out of memory?); see the log"))
                        else:
                            pending.append(job)
                on_tick()
            if broken:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None


# ----------------------------------------------------------------------------- ray
class RayBackend:
    """Each job one Ray task with its resource request (CPUs = threads per job, ``num_gpus=1``
    on CUDA jobs, memory). ``address`` None: the Ray of this process if initialised, else a
    local one; ``auto`` or ``host:port`` / ``ray://host:port``: that cluster."""

    name = "ray"

    def __init__(self, address: str | None, threads: int, memory_mb: int, retries: int = 2):
        self.address, self.threads, self.memory_mb, self.retries = address, threads, memory_mb, retries
        self._owned = False
        self._ray = None

    def start(self) -> None:
        ray = require("ray", "ray", "--backend ray")
        self._ray = ray
        if ray.is_initialized():
            return
        if self.address not in (None, "", "auto"):
            _check_answers(self.address)
        try:
            ray.init(address=self.address or None, logging_level=logging.WARNING, log_to_driver=False,
                     include_dashboard=False, configure_logging=False)
        except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
            first = (str(exc).splitlines() or [type(exc).__name__])[0]
            raise ConfigError(f"cannot connect to the Ray cluster at {self.address!r}: {first}"
                              + where(param="--address")) from None
        self._owned = True

    def close(self) -> None:
        if self._owned and self._ray is not None:
            self._ray.shutdown()
            self._owned = False

    def describe(self) -> str:
        res = self._ray.cluster_resources()
        return (f"ray, {len(self._alive_nodes())} node(s), {res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs"
                f", {self.threads} CPU(s) per job")

    def _alive_nodes(self) -> list[dict]:
        return [n for n in self._ray.nodes() if n.get("Alive")]

    def check_workspace(self, workspace: str) -> None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        ray = self._ray
        token = _write_marker(workspace)
        try:
            task = ray.remote(num_cpus=0, max_retries=0)(check_marker)
            refs = [task.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                    .remote(workspace, token) for n in self._alive_nodes()]
            ready, waiting = ray.wait(refs, num_returns=len(refs), timeout=300)
            if waiting:
                raise WorkspaceError(f"{len(waiting)} Ray node(s) did not answer the workspace check in 300 s"
                                     + where(workspace))
            _marker_problem(workspace, token, ray.get(ready))
        finally:
            _drop_markers(workspace, token)

    def _num_gpus(self, job: Job) -> float:
        if job.uses_cuda:
            return 1
        gpus = self._ray.cluster_resources().get("GPU", 0)
        return 1 if gpus and job.options.device == "auto" and job.options.preset != "cpu" else 0

    def run(self, jobs: list[Job], ctx: JobContext, on_record: OnRecord, on_tick: Callable[[], None]) -> None:
        ray = self._ray
        bdir = BatchDir(Path(ctx.batch_dir))
        remote = ray.remote(execute_job)
        refs = {}
        for j in jobs:
            opts = dict(num_cpus=self.threads, num_gpus=self._num_gpus(j), memory=self.memory_mb * 2 ** 20,
                        max_retries=self.retries, retry_exceptions=False)
            refs[remote.options(**opts).remote(j, ctx)] = j
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=POLL_S)
            for ref in ready:
                job = refs.pop(ref)
                try:
                    on_record(ray.get(ref))
                except ray.exceptions.RayError as exc:  # the worker died more than max_retries times
                    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                    on_record(lost_record(bdir, job, f"Ray task lost: {type(exc).__name__}: {first}"))
            on_tick()


def _check_answers(address: str, timeout: float = 5.0) -> None:
    """A ``host:port`` (or ``ray://host:port``) that accepts no TCP connection fails now, in
    one line, instead of after Ray's own minute of retries."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"Ray address {address!r} must be auto, host:port or ray://host:port"
                          + where(param="--address"))
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConfigError(f"Ray address {address!r} does not answer ({exc.strerror or exc})"
                          + where(param="--address")) from None
