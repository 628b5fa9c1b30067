"""The stage API: one function per stage, each over typed records; every CLI command calls one.

Data flows one way, each stage reading what the one before persisted:

    ingest    dataset folder / recording / synthetic scene -> sequence store   (gsffkit.io)
    (priors)  the prior-cache stage goes here, between ingest and run          (gsffkit.priors)
    run       sequence store + priors -> SLAM engine -> run folder             (gsffkit.engine)
    evaluate  run folder + the store's ground truth -> metrics.json, report/   (gsffkit.eval)
    export    run folder -> files other tools open                             (gsffkit.export)
    query     run folder + text -> matching Gaussians, relevancy images, JSON  (gsffkit.query)
    info      what the workspace holds (and what this installation can run)
    check     re-read a sequence store and verify it

This package is the only one that knows every stage; the stages never call upstream. One module
per responsibility, each importing at most ingest_stage of its siblings (never this __init__):

    ingest_stage  open_dataset, ingest
    run_stage     run, run_source
    priors_stage  priors
    read_side     evaluate, compare, export, export_formats, query, info, list_sequences, check

The modules are named *_stage / read_side, not after their functions, so that ``pipeline.run``
and ``pipeline.ingest`` stay the functions rather than being shadowed by submodules.
"""

from gsffkit.pipeline.ingest_stage import SYNTHETIC_PREFIX, IngestResult, OpenedDataset, ingest, open_dataset
from gsffkit.pipeline.priors_stage import PriorsResult, priors
from gsffkit.pipeline.read_side import (
    CheckOutcome,
    SequenceSummary,
    WorkspaceInfo,
    check,
    compare,
    evaluate,
    export,
    export_formats,
    info,
    list_sequences,
    query,
)
from gsffkit.pipeline.run_stage import RunOutcome, run, run_source

__all__ = [
    "SYNTHETIC_PREFIX", "IngestResult", "OpenedDataset", "open_dataset", "ingest",
    "RunOutcome", "run", "run_source",
    "PriorsResult", "priors",
    "evaluate", "compare", "export", "export_formats", "query",
    "SequenceSummary", "WorkspaceInfo", "info", "list_sequences", "CheckOutcome", "check",
]
