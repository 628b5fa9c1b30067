"""The stage functions the CLI calls, one per command; everything the CLI does is possible here.

Data flows one way: ingest (dataset -> sequence store) -> run (store -> run folder) ->
eval / export (run folder -> metrics / files). This module is the only one that knows every
stage; the stages themselves never call upstream.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gsffkit.errors import DatasetError, WorkspaceError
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

    dataset, name, path = resolve_dataset_spec(spec, Path(data_root))
    source = open_source(path, fmt, **options)
    return source.info.dataset or dataset, name, source


def ingest(spec: str, *, workspace: Workspace | None = None, data_root: str | Path = "./data",
           fmt: str = "auto", name: str | None = None, options: dict[str, Any] | None = None,
           overwrite: bool = False, progress: ProgressFn | None = None) -> IngestResult:
    """Read a dataset and write its canonical sequence store into the workspace.

    The store is written to a temporary folder and renamed at the end, so an error or Ctrl-C
    leaves the workspace as it was; an existing store is kept unless ``overwrite``.
    """
    from gsffkit.io.store import write_store

    ws = workspace or Workspace()
    dataset, seq_name, source = open_dataset(spec, data_root=data_root, fmt=fmt, options=options)
    seq_name = name or seq_name
    dest = ws.sequence_dir(dataset, seq_name)
    if dest.exists() and not overwrite:
        from gsffkit.errors import StoreError

        raise StoreError(f"sequence store already exists; pass --overwrite to replace it (path={dest})")
    if len(source) == 0:
        raise DatasetError(f"no frames found (path={getattr(source.info, 'source_path', spec)})")
    fp = ""
    try:
        from gsffkit.io.sources import fingerprint

        fp = fingerprint(source)
    except (ImportError, AttributeError):  # synthetic sources have no files
        fp = ""
    t0 = time.perf_counter()
    info = write_store(source, dest, overwrite=overwrite, progress=progress, fingerprint=fp)
    seconds = time.perf_counter() - t0
    ref = SequenceRef(dataset, seq_name, dest)
    ws.remember_sequence(ref)
    log.info("ingested %s: %d frames in %.1f s -> %s", ref.key, info.num_frames, seconds, dest)
    return IngestResult(ref, info, seconds)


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
