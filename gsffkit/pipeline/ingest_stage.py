"""The ingest stage and dataset opening: a dataset spec (folder, recording, ``synthetic/<scene>``)
-> its reader (:func:`open_dataset`) -> the workspace's sequence store (:func:`ingest`).

The other stage modules may import from here, never the other way round.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gsffkit.errors import ConfigError, DatasetError, StoreError
from gsffkit.locks import entry_lock
from gsffkit.log import ProgressFn
from gsffkit.structures import FrameSource, SequenceInfo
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


@dataclass(frozen=True)
class OpenedDataset:
    dataset: str  # the workspace's dataset folder: tum, replica, synthetic, ...
    name: str  # the store's default name
    source: FrameSource  # the reader (close it when done: ROS readers hold the recording open)


def open_dataset(spec: str, *, data_root: str | Path = "./data", fmt: str = "auto",
                 options: dict[str, Any] | None = None) -> OpenedDataset:
    """Resolve ``spec`` (``tum/fr1_desk``, ``synthetic/room``, or a path) to its reader."""
    from gsffkit.io.sources import open_source, resolve_dataset_spec
    from gsffkit.io.synthetic import open_synthetic
    from gsffkit.io.tum import short_name as tum_short_name

    options = dict(options or {})
    if spec.startswith(SYNTHETIC_PREFIX) and not Path(spec).exists():
        name = spec[len(SYNTHETIC_PREFIX):].strip("/") or "room"
        return OpenedDataset("synthetic", name, open_synthetic(name, **options))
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
            name = tum_short_name(name)
    if Path(path).is_file():  # a recording file (rgbd.bag, rec.mcap): name it without the suffix
        name = Path(path).stem
    source = open_source(path, fmt, **options)
    return OpenedDataset(source.info.dataset or dataset, name, source)


def ingest(spec: str, *, workspace: Workspace | None = None, data_root: str | Path = "./data",
           fmt: str = "auto", name: str | None = None, options: dict[str, Any] | None = None,
           overwrite: bool = False, progress: ProgressFn | None = None,
           store_overrides: tuple[str, ...] | list[str] = ()) -> IngestResult:
    """Read a dataset and write its canonical sequence store into the workspace.

    The store is written to a temporary folder and renamed at the end, so an error or Ctrl-C
    leaves the workspace as it was; an existing store is kept unless ``overwrite``.
    ``store_overrides`` are ``store.<StoreConfig field>=value`` strings (CLI ``--set``).
    ``options`` may hold ``on_bad_frame``: "error" (default) or "skip" (an unreadable frame is
    left out and listed in the manifest's dropped frames; gsffkit.io.store.write_store).
    """
    from gsffkit.io.sources import fingerprint
    from gsffkit.io.store import write_store

    store_config = _store_config(store_overrides)
    ws = workspace or Workspace()
    options = dict(options or {})
    names_file = options.pop("class_names", None)  # -o class_names=PATH: one name per class id
    on_bad_frame = str(options.pop("on_bad_frame", "error"))
    if on_bad_frame not in ("error", "skip"):
        raise ConfigError(f"on_bad_frame={on_bad_frame!r} must be 'error' or 'skip' (param=on_bad_frame)")
    opened = open_dataset(spec, data_root=data_root, fmt=fmt, options=options)
    dataset, seq_name, source = opened.dataset, opened.name, opened.source
    if names_file is not None:
        from gsffkit.priors.vocab import with_class_names

        try:
            source = with_class_names(source, names_file)
        except BaseException:
            getattr(source, "close", lambda: None)()
            raise
    try:
        seq_name = name or seq_name
        if not seq_name or seq_name.startswith(".") or any(c in seq_name for c in "/\\"):
            # the workspace lists <dataset>/<name> folders only, and skips hidden ones
            raise ConfigError(f"store name '{seq_name}' must be one folder name: no '/', no leading '.'"
                              f" (param=--name)")
        dest = ws.sequence_dir(dataset, seq_name)
        # folders this call creates above the store (the lock's too); removed again if it fails
        created = [d for d in (dest.parent, dest.parent.parent, ws.root) if not d.exists()]
        try:
            # one writer per store, from the --overwrite decision to the final rename (gsffkit.locks)
            with entry_lock(dest, what="sequence store"):
                if dest.exists() and not overwrite:
                    if not (dest / "manifest.json").is_file():  # the writer never deletes what is not a store
                        raise StoreError(f"an incomplete store (no manifest.json) is in the way; remove the "
                                         f"folder to ingest again (path={dest})")
                    raise StoreError(f"sequence store already exists; pass --overwrite to replace it (path={dest})")
                if len(source) == 0:
                    raise DatasetError(f"no frames found (path={getattr(source.info, 'source_path', spec)})")
                fp = fingerprint(source)  # sources without files (synthetic) hash their SequenceInfo
                t0 = time.perf_counter()
                info = write_store(source, dest, overwrite=overwrite, progress=progress, fingerprint=fp,
                                   config=store_config, on_bad_frame=on_bad_frame)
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
        raise (exc if "(param=" in str(exc) else ConfigError(f"{exc} (param=--set store.*)")) from None
