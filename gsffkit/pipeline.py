"""The stage functions the CLI calls, one per command; everything the CLI does is possible here.

Data flows one way: ingest (dataset -> sequence store) -> run (store -> run folder) ->
eval / export (run folder -> metrics / files). This module is the only one that knows every
stage; the stages themselves never call upstream.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gsffkit.errors import ConfigError, DatasetError, WorkspaceError
from gsffkit.log import ProgressFn
from gsffkit.structures import SequenceInfo
from gsffkit.workspace import SequenceRef, Workspace

log = logging.getLogger(__name__)

SYNTHETIC_PREFIX = "synthetic/"


@dataclass(frozen=True)
class IngestResult:
    sequence: SequenceRef
    info: SequenceInfo
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.info.num_frames / self.seconds if self.seconds > 0 else float("inf")


def open_dataset(spec: str, *, data_root: str | Path = "./data", fmt: str = "auto",
                 options: dict[str, Any] | None = None):
    """Resolve ``spec`` (``tum/fr1_desk``, ``synthetic/room``, or a path) to (dataset, name, source)."""
    options = dict(options or {})
    if spec.startswith(SYNTHETIC_PREFIX) and not Path(spec).exists():
        from gsffkit.io.synthetic import open_synthetic

        name = spec[len(SYNTHETIC_PREFIX):].strip("/") or "room"
        return "synthetic", name, open_synthetic(name, **options)
    from gsffkit.io.sources import open_source, resolve_dataset_spec

    try:
        dataset, name, path = resolve_dataset_spec(spec, Path(data_root))
    except DatasetError:
        # an explicit path whose layout detection failed (ambiguous, unknown): an explicit
        # --format decides, as the ambiguity message tells the user to do
        path = Path(spec).expanduser()
        if fmt == "auto" or not path.exists():
            raise
        dataset, name = fmt, path.resolve().name
        if fmt in ("tum", "tum-rgbd", "tum_rgbd"):
            from gsffkit.io.tum import short_name

            name = short_name(name)
    if Path(path).is_file():  # a recording file (rgbd.bag, rec.mcap): name it without the suffix
        name = Path(path).stem
    source = open_source(path, fmt, **options)
    return source.info.dataset or dataset, name, source


def ingest(spec: str, *, workspace: Workspace | None = None, data_root: str | Path = "./data",
           fmt: str = "auto", name: str | None = None, options: dict[str, Any] | None = None,
           overwrite: bool = False, progress: ProgressFn | None = None,
           store_overrides: tuple[str, ...] | list[str] = ()) -> IngestResult:
    """Read a dataset and write its canonical sequence store into the workspace.

    The store is written to a temporary folder and renamed at the end, so an error or Ctrl-C
    leaves the workspace as it was; an existing store is kept unless ``overwrite``.
    ``store_overrides`` are ``store.<StoreConfig field>=value`` strings (CLI ``--set``).
    """
    from gsffkit.io.store import write_store

    store_config = _store_config(store_overrides)
    ws = workspace or Workspace()
    dataset, seq_name, source = open_dataset(spec, data_root=data_root, fmt=fmt, options=options)
    try:
        seq_name = name or seq_name
        if not seq_name or seq_name.startswith(".") or any(c in seq_name for c in "/\\"):
            # the workspace lists <dataset>/<name> folders only, and skips hidden ones
            raise ConfigError(f"store name '{seq_name}' must be one folder name: no '/', no leading '.'"
                              f" (param=--name)")
        dest = ws.sequence_dir(dataset, seq_name)
        if dest.exists() and not overwrite:
            from gsffkit.errors import StoreError

            raise StoreError(f"sequence store already exists; pass --overwrite to replace it (path={dest})")
        if len(source) == 0:
            raise DatasetError(f"no frames found (path={getattr(source.info, 'source_path', spec)})")
        from gsffkit.io.sources import fingerprint

        fp = fingerprint(source)  # sources without files (synthetic) hash their SequenceInfo
        # folders this call creates above the store; removed again if the write fails
        created = [d for d in (dest.parent, dest.parent.parent, ws.root) if not d.exists()]
        t0 = time.perf_counter()
        try:
            info = write_store(source, dest, overwrite=overwrite, progress=progress, fingerprint=fp,
                               config=store_config)
        except BaseException:
            for d in created:
                with contextlib.suppress(OSError):
                    d.rmdir()  # only if still empty
            raise
        seconds = time.perf_counter() - t0
    finally:
        close = getattr(source, "close", None)
        if callable(close):  # ROS readers keep the recording open
            close()
    ref = SequenceRef(dataset, seq_name, dest)
    ws.remember_sequence(ref)
    log.info("ingested %s: %d frames in %.1f s -> %s", ref.key, info.num_frames, seconds, dest)
    return IngestResult(ref, info, seconds)


def _store_config(overrides: tuple[str, ...] | list[str]):
    """``store.color=raw``-style strings -> a StoreConfig (the store's errors suggest them)."""
    from gsffkit.config import apply_overrides
    from gsffkit.io.store import StoreConfig

    keys = []
    for item in overrides:
        if not item.strip().startswith("store."):
            raise ConfigError(f"ingest --set takes store.<key>=value, got '{item}' (param=--set)")
        keys.append(item.strip()[len("store."):])
    try:
        return apply_overrides(StoreConfig(), keys)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (param=--set store.*)") from None


@dataclass(frozen=True)
class SequenceSummary:
    sequence: SequenceRef
    manifest: dict[str, Any]
    size_bytes: int


def list_sequences(workspace: Workspace | None = None) -> list[SequenceSummary]:
    ws = workspace or Workspace()
    out = []
    for ref in ws.sequences():
        try:
            manifest = json.loads((ref.path / "manifest.json").read_text())
        except json.JSONDecodeError as exc:
            raise WorkspaceError(f"manifest is not valid JSON (path={ref.path / 'manifest.json'}): {exc}") from None
        size = sum(p.stat().st_size for p in ref.path.iterdir() if p.is_file())
        out.append(SequenceSummary(ref, manifest, size))
    return out


def check(spec: str | None = None, *, workspace: Workspace | None = None, progress: ProgressFn | None = None):
    """Re-read a sequence store and verify every message against the manifest."""
    from gsffkit.io.store import check_store

    ws = workspace or Workspace()
    ref = ws.resolve_sequence(spec)
    return ref, check_store(ref.path, progress=progress)


def run(sequence: str | None = None, *, workspace: Workspace | None = None, progress: ProgressFn | None = None,
        **options):
    """``gsffkit run``: SLAM on a stored sequence (default: the last ingested) -> a run folder.

    ``options`` are the fields of :class:`gsffkit.runs.RunOptions` (priors, preset, overrides,
    frames, resolution, downscale, device, run_id, resume, overwrite, evaluate).
    """
    from gsffkit.runs import RunOptions, run_sequence

    return run_sequence(workspace or Workspace(), sequence, RunOptions(**options), progress=progress)


def evaluate(run: str | None = None, *, workspace: Workspace | None = None, **kwargs):
    """``gsffkit eval``: metrics + report for a run (default: the last run)."""
    from gsffkit.eval import evaluate_run
    from gsffkit.io.store import SequenceStore

    ws = workspace or Workspace()
    ref = ws.resolve_run(run)
    from gsffkit.runinfo import read_run_info

    with SequenceStore(read_run_info(ref.path).store_path) as store:
        return evaluate_run(ref.path, store, **kwargs)


def export(fmt: str, run: str | None = None, *, workspace: Workspace | None = None, out=None,
           overwrite: bool = False):
    """``gsffkit export``: a run's map/trajectory as files (ply, ply-semantic, trajectory-tum, ...)."""
    from gsffkit.export import export as export_run

    ws = workspace or Workspace()
    return export_run(ws.resolve_run(run).path, fmt, out, overwrite=overwrite)
