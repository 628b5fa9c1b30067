"""The read-side commands, over what ingest and run persisted: evaluate / compare (metrics,
reports, tables), export, query, info and check.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gsffkit.errors import ConfigError, WorkspaceError, where
from gsffkit.log import ProgressFn
from gsffkit.runinfo import RunInfo
from gsffkit.workspace import RunRef, SequenceRef, Workspace

if TYPE_CHECKING:  # the heavy stages load on first use, so `gsffkit --help` stays instant
    from gsffkit.eval import RunMetrics
    from gsffkit.eval.table import Comparison
    from gsffkit.io.store import StoreCheck
    from gsffkit.system import SystemReport


# ----------------------------------------------------------------------------- evaluate
def evaluate(run: str | None = None, *, workspace: Workspace | None = None, store: str | Path | None = None,
             every: int = 5, backend: str | None = None, device: str | None = None,
             progress: ProgressFn | None = None, lpips_weights: str | Path | None = None) -> RunMetrics:
    """``gsffkit eval``: metrics + report (report.md, report.json, index.html) for a run
    (default: the last run).

    The ground truth comes from ``store`` (a sequence store folder), else the store the run
    read, else the workspace's sequence of the run's name (a store moved or re-ingested).
    ``device`` None or "auto": the run's device when available, else cpu. ``lpips_weights``:
    a local LPIPS weights file (default $GSFFKIT_LPIPS_WEIGHTS; :mod:`gsffkit.eval.lpips`).
    """
    from gsffkit.eval import evaluate_run
    from gsffkit.io.store import SequenceStore
    from gsffkit.runinfo import read_run_info

    ws = workspace or Workspace()
    ref = ws.resolve_run(run)
    info = read_run_info(ref.path)
    with SequenceStore(_ground_truth_store(ws, info, store)) as src:
        return evaluate_run(ref.path, src, every=every, backend=backend,
                            device=None if device in (None, "auto") else device, progress=progress,
                            lpips_weights=lpips_weights)


def compare(runs, *, workspace: Workspace | None = None, out: str | Path | None = None, name: str | None = None,
            overwrite: bool = False) -> Comparison:
    """``gsffkit eval A B ...``: the results table of evaluated runs (one row each, from their
    metrics.json; nothing is re-evaluated) as table.md / table.csv / table.html in ``out``,
    default ``<workspace>/comparisons/<name>/`` (``name`` default: the run ids joined by
    ``-vs-``). An existing folder is kept unless ``overwrite``."""
    from gsffkit.eval.table import compare_runs

    ws = workspace or Workspace()
    refs = [ws.resolve_run(r) for r in runs]
    if out is None:
        name = name or _comparison_name([r.run_id for r in refs])
        if not name or name.startswith(".") or any(c in name for c in "/\\"):
            raise ConfigError(f"comparison name '{name}' must be one folder name: no '/', no leading '.'"
                              " (param=--name)")
        out = ws.root / "comparisons" / name
    return compare_runs([r.path for r in refs], out, labels=[f"{r.sequence.key}/{r.run_id}" for r in refs],
                        overwrite=overwrite)


def _comparison_name(run_ids: list[str]) -> str:
    joined = "-vs-".join(run_ids)
    return joined if len(joined) <= 100 else f"{run_ids[0]}-and-{len(run_ids) - 1}-more"


def _ground_truth_store(ws: Workspace, info: RunInfo, store: str | Path | None) -> Path:
    if store is not None:
        return Path(store)
    candidates = [Path(info.store_path)] if info.store_path else []
    if "/" in info.sequence:
        candidates.append(ws.sequence_dir(*info.sequence.split("/", 1)))
    for cand in candidates:
        if (cand / "manifest.json").is_file():
            return cand
    raise WorkspaceError(f"the run's sequence store is gone; pass --store (path={info.store_path})")


# ----------------------------------------------------------------------------- export
def export(fmt: str, run: str | None = None, *, workspace: Workspace | None = None, out: str | Path | None = None,
           overwrite: bool = False, options=()) -> list[Path]:
    """``gsffkit export``: a run's map/trajectory as files (``export_formats()`` lists them).
    ``options``: the format's ``key=value`` settings (``-o``) or its options dataclass. An
    unknown format or a bad option fails before the run is resolved; an interrupted run
    (only its partial folder exists) is refused with the hint to finish it."""
    from gsffkit.export import export as export_run
    from gsffkit.export import format_options, get_format

    format_options(get_format(fmt), options)
    ws = workspace or Workspace()
    try:
        ref = ws.resolve_run(run)
    except WorkspaceError:
        name = Path(run).name if run else ""
        if name.startswith(".") and name.endswith(".partial") and Path(run).is_dir():
            partial, run_id = [Path(run)], name[1:-len(".partial")]
        else:
            partial, run_id = (sorted(ws.root.glob(f"runs/*/*/.{run}.partial")) if run and "/" not in run else []), run
        if partial:
            raise WorkspaceError(f"run '{run_id}' did not finish (only its partial folder exists); finish it with "
                                 f"'gsffkit run --resume --run-id {run_id}' before exporting"
                                 + where(path=partial[0])) from None
        raise
    return export_run(ref.path, fmt, out, overwrite=overwrite, options=options)


def export_formats() -> dict[str, str]:
    """``gsffkit export --list``: format name -> one-line description (with an install hint
    when its optional extra is missing)."""
    from gsffkit.export import FORMATS, available_formats

    return {name: FORMATS[name].description + (f"  [{hint}]" if hint else "")
            for name, hint in available_formats().items()}


# ----------------------------------------------------------------------------- query
def query(queries: list[str] | tuple[str, ...], run: str | None = None, *, workspace: Workspace | None = None,
          out: str | Path | None = None, frames: tuple[int, ...] | list[int] = (), threshold: float | None = None,
          keep_only: bool = False, overwrite: bool = False, encoder=None, device: str = "cpu"):
    """``gsffkit query``: text queries on a run's map (default: the last run) ->
    :class:`gsffkit.query.QueryOutcome` (rules and outputs in :mod:`gsffkit.query`)."""
    from gsffkit.query import QueryConfig, query_run

    cfg = QueryConfig() if threshold is None else QueryConfig(threshold=threshold)
    ws = workspace or Workspace()
    return query_run(ws.resolve_run(run).path, queries, encoder=encoder, config=cfg, out=out, frames=frames,
                     keep_only=keep_only, overwrite=overwrite, device=device)


# ----------------------------------------------------------------------------- info / check
@dataclass(frozen=True)
class SequenceSummary:
    sequence: SequenceRef
    manifest: dict[str, Any]
    size_bytes: int
    runs: tuple[RunRef, ...] = ()
    caches: tuple = ()  # gsffkit.priors.cache.CacheSummary of each complete prior cache


@dataclass(frozen=True)
class WorkspaceInfo:
    root: Path
    sequences: tuple[SequenceSummary, ...]
    system: SystemReport | None = None  # with info(system=True)
    incomplete: tuple[Path, ...] = ()  # store folders without manifest.json
    orphan_runs: tuple[RunRef, ...] = ()  # runs whose store is gone


def info(workspace: Workspace | None = None, *, system: bool = False) -> WorkspaceInfo:
    """``gsffkit info``: the workspace's sequences with their runs; with ``system`` also what
    this installation can run (builds the compiled CPU renderer on first use)."""
    ws = workspace or Workspace()
    report = None
    if system:
        from gsffkit.system import system_report

        report = system_report()
    return WorkspaceInfo(ws.root, tuple(list_sequences(ws)), report, tuple(ws.incomplete_sequences()),
                         tuple(ws.orphan_runs()))


def list_sequences(workspace: Workspace | None = None) -> list[SequenceSummary]:
    ws = workspace or Workspace()
    out = []
    for ref in ws.sequences():
        try:
            manifest = json.loads((ref.path / "manifest.json").read_text())
        except json.JSONDecodeError as exc:
            raise WorkspaceError(f"manifest is not valid JSON (path={ref.path / 'manifest.json'}): {exc}") from None
        size = sum(p.stat().st_size for p in ref.path.iterdir() if p.is_file())
        from gsffkit.priors.cache import list_caches

        out.append(SequenceSummary(ref, manifest, size, tuple(ws.runs(ref)),
                                   tuple(list_caches(ws.priors_dir(ref.dataset, ref.name)))))
    return out


@dataclass(frozen=True)
class CheckOutcome:
    sequence: SequenceRef
    result: StoreCheck  # ok, frames, problems
    priors: tuple = ()  # gsffkit.priors.cache.CacheCheck of each prior cache of the sequence


def check(spec: str | None = None, *, workspace: Workspace | None = None,
          progress: ProgressFn | None = None) -> CheckOutcome:
    """``gsffkit check``: re-read a sequence store and verify every message against the manifest."""
    from gsffkit.io.store import check_store

    ws = workspace or Workspace()
    ref = ws.resolve_sequence(spec)
    from gsffkit.io.store import SequenceStore
    from gsffkit.priors.cache import list_caches, sequence_identity, verify_cache

    result = check_store(ref.path, progress=progress)
    caches = list_caches(ws.priors_dir(ref.dataset, ref.name))
    expect = None
    if caches and result.ok:
        with SequenceStore(ref.path) as store:
            expect = sequence_identity(store)
    return CheckOutcome(ref, result, tuple(verify_cache(c.path, expect) for c in caches))
