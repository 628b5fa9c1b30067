"""Batches: many sequences x option sets as idempotent jobs, on local processes or a Ray cluster,
with one results table (``gsffkit batch``). Above the pipeline layer: a job calls the stage API
(:mod:`gsffkit.pipeline`), never the CLI.

    plan      the TOML plan -> typed records, checked; the grid -> jobs named by a hash
    jobs      one job as a worker runs it (ingest, run or resume, eval, export) and its record
    backends  a local process pool, or Ray tasks with resource requests
    table     the results table (CSV, Markdown, HTML)
    runner    run_batch (the driver) and batch_status (``--status``)
"""

from gsffkit.batch.plan import (
           BatchConfig,
           BatchPlan,
           EvalSpec,
           Job,
           OptionSet,
           SequenceSpec,
           read_plan,
           resolve_jobs,
           simple_plan,
)
from gsffkit.batch.runner import BatchStatus, BatchSummary, batch_status, run_batch

__all__ = ["BatchConfig", "BatchPlan", "BatchStatus", "BatchSummary", "EvalSpec", "Job", "OptionSet",
           "SequenceSpec", "batch_status", "read_plan", "resolve_jobs", "run_batch", "simple_plan"]
