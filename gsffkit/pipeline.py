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

This module is the only one that knows every stage; the stages never call upstream.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gsffkit.atomic import naming_os_errors
from gsffkit.errors import ConfigError, DatasetError, GsffError, StoreError, WorkspaceError, where
from gsffkit.locks import entry_lock
from gsffkit.log import ProgressFn
from gsffkit.runinfo import RunInfo, RunOptions
from gsffkit.structures import FrameSource, SequenceInfo
from gsffkit.workspace import RunRef, SequenceRef, Workspace

if TYPE_CHECKING:  # the heavy stages load on first use, so `gsffkit --help` stays instant
    from gsffkit.engine.state import SlamResult
    from gsffkit.eval import RunMetrics
    from gsffkit.eval.table import Comparison
    from gsffkit.io.store import StoreCheck
    from gsffkit.system import SystemReport

log = logging.getLogger(__name__)

SYNTHETIC_PREFIX = "synthetic/"


# ----------------------------------------------------------------------------- ingest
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
    options = dict(options or {})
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


# ----------------------------------------------------------------------------- run
@dataclass(frozen=True)
class RunOutcome:
    run_dir: Path
    info: RunInfo
    metrics: RunMetrics | None  # None: not evaluated (no ground truth, or evaluate=False)
    result: SlamResult


def run(sequence: str | None = None, *, workspace: Workspace | None = None, options: RunOptions | None = None,
        progress: ProgressFn | None = None, callback=None, **fields) -> RunOutcome:
    """``gsffkit run``: SLAM on a stored sequence (default: the last ingested) -> a run folder.

    ``options`` (or its fields as keywords: priors, preset, overrides, frames, resolution,
    downscale, device, run_id, resume, overwrite, evaluate) is a :class:`RunOptions`;
    ``callback`` also receives the engine's events (tests use it to interrupt a run).
    """
    from gsffkit.io.store import SequenceStore

    options = _options(options, fields)
    ws = workspace or Workspace()
    ref = ws.resolve_sequence(sequence)
    with SequenceStore(ref.path) as store:
        out = run_source(store, ws.runs_dir(ref.dataset, ref.name), options, sequence=ref.key,
                         store_path=str(ref.path), progress=progress, callback=callback,
                         priors_dir=ws.priors_dir(ref.dataset, ref.name))
    ws.remember_run(RunRef(ref, out.run_dir.name, out.run_dir))
    return out


def _options(options: RunOptions | None, fields: dict[str, Any]) -> RunOptions:
    if options is not None and fields:
        raise ConfigError(f"give options= or its fields, not both ({', '.join(sorted(fields))}) (param=options)")
    return options if options is not None else RunOptions(**fields)


def run_source(source: FrameSource, runs_dir: str | Path, options: RunOptions = RunOptions(), *,
               sequence: str = "", store_path: str = "", progress: ProgressFn | None = None,
               callback=None, priors_dir: str | Path | None = None) -> RunOutcome:
    """Run the engine on any FrameSource (a SequenceStore, an in-memory scene) into
    ``runs_dir/<run-id>/``, evaluated against ``source`` when it has ground truth.

    Steps: resolve the device once, pick the preset (cpu on CPU, paper on CUDA) and apply the
    ``--set`` overrides, select and resize frames (:mod:`gsffkit.frames`), build the priors,
    run the engine with checkpoints in the partial folder (what ``resume`` continues; its saved
    options win, except device, evaluate and overwrite), write the run folder atomically.
    """
    from gsffkit.config import apply_overrides
    from gsffkit.engine.checkpoint import exists as checkpoint_exists
    from gsffkit.engine.config import adapt_to_sequence, default_preset, hint_resolution, resolve_device
    from gsffkit.engine.config import preset as make_preset
    from gsffkit.engine.render import select_backend
    from gsffkit.engine.slam import run_slam
    from gsffkit.frames import ObservationSequence, ResizedSource, parse_frames, target_size
    from gsffkit.priors import run_priors
    from gsffkit.runinfo import OPTIONS_FILE, find_partial, start_partial

    runs_dir = Path(runs_dir)
    t_start = time.perf_counter()
    if options.resume:
        partial, saved = find_partial(runs_dir, options.run_id)
        options = dataclasses.replace(saved, resume=True, device=options.device, evaluate=options.evaluate,
                                      overwrite=options.overwrite)
    device = resolve_device(options.device)
    preset_name = options.preset or default_preset(device)
    cfg = apply_overrides(make_preset(preset_name), list(options.overrides))
    cfg = adapt_to_sequence(cfg, source.info, options.overrides)
    size = target_size(source.info.intrinsics, options.resolution, options.downscale)
    view = ResizedSource(source, size)
    positions = parse_frames(options.frames, len(view))
    observations = ObservationSequence(view, positions)
    # the prior cache of the workspace (priors_dir; built when missing), auto -> gt | none
    priors, prior_name = run_priors(options.priors, source, view, size, priors_dir, options=options.prior_options,
                                    progress=progress)
    options = dataclasses.replace(options, priors=prior_name)
    cfg = _fit_feature_dim(cfg, priors, options.overrides)
    backend = select_backend(cfg.render, device)
    # everything above can reject the options: only then is a partial folder created
    if not options.resume:
        run_id = options.run_id or f"{preset_name}-{Path(options.priors).name}-{time.strftime('%Y%m%d-%H%M%S')}"
        options = dataclasses.replace(options, run_id=run_id, preset=preset_name)
    final = runs_dir / options.run_id
    # one writer per run id (its partial folder included), from the --overwrite decision to the
    # final rename; a second run or resume of the same id fails at once (gsffkit.locks)
    with naming_os_errors(final), entry_lock(final, what="run"):
        if final.exists() and not options.overwrite:
            raise WorkspaceError(f"run '{options.run_id}' already exists (pass --overwrite to replace it)" + where(final))
        if not options.resume:
            partial = start_partial(runs_dir, options)
        elif not (partial / OPTIONS_FILE).is_file():  # finished by a writer that held the lock before us
            raise WorkspaceError(f"interrupted run '{options.run_id}' is gone (another process finished it)"
                                 + where(partial))
        log.info("run %s: %d frames of %s at %s, preset %s, priors %s, device %s, backend %s", options.run_id,
                 len(positions), sequence or "source", size or source.info.intrinsics.size, preset_name, options.priors,
                 device, backend)
        hint_resolution(size or source.info.intrinsics.size, preset_name, device)

        ckpt_dir = partial / "checkpoint"
        resume = options.resume and checkpoint_exists(ckpt_dir)
        if options.resume and not resume:
            log.info("no checkpoint in %s yet; starting from the first frame", partial)
        try:
            result = run_slam(observations, priors, cfg, callback=_progress_callback(progress, callback),
                              checkpoint_dir=ckpt_dir, resume=resume, device=device)
        except (GsffError, OSError):  # e.g. a damaged store: a new partial with nothing to resume goes
            if not options.resume and not checkpoint_exists(ckpt_dir):
                shutil.rmtree(partial, ignore_errors=True)
            raise
        info = _write_run(partial, final, options, cfg, result, observations, view.info,
                          sequence=sequence, store_path=str(store_path), device=device, backend=backend)
    log.info("run written to %s (%.1f s, %d keyframes, %d Gaussians)", final, time.perf_counter() - t_start,
             len(result.keyframe_indices), len(result.gmap))
    metrics = None
    if options.evaluate:
        metrics = _evaluate_after_run(final, source, progress, device)
    return RunOutcome(final, info, metrics, result)


def _progress_callback(progress: ProgressFn | None, user_callback=None):
    from gsffkit.engine.slam import FrameTracked
    from gsffkit.log import report

    def cb(ev) -> None:
        if isinstance(ev, FrameTracked):
            report(progress, "run", ev.position + 1, ev.total, keyframes=ev.num_keyframes,
                   gaussians=ev.num_gaussians, fps=round(ev.fps, 2))
        if user_callback is not None:
            user_callback(ev)

    return cb


def _write_run(partial: Path, final: Path, options: RunOptions, cfg, result, observations, seq_info: SequenceInfo,
               *, sequence: str, store_path: str, device, backend: str) -> RunInfo:
    """run.json, config.json, trajectory.txt and checkpoint/ of a finished engine run
    (``seq_info``: the sequence as the run saw it, resized)."""
    import numpy as np

    from gsffkit import __version__
    from gsffkit.config import to_dict
    from gsffkit.engine.quality import summary as quality_summary
    from gsffkit.geometry import invert_se3
    from gsffkit.runinfo import finish_run
    from gsffkit.trajectory import Trajectory, write_tum

    c2w = np.stack([invert_se3(T) for T in result.world_to_cam])
    frame_idx = list(result.frame_indices)
    timestamps = np.array([observations.timestamp(i) for i in range(len(observations))])
    total_s = result.timings.get("total", 0.0)
    info = RunInfo(
        sequence=sequence, store_path=store_path, frame_indices=tuple(frame_idx),
        keyframe_indices=tuple(result.keyframe_indices), num_classes=int(result.num_classes),
        class_names=tuple(seq_info.class_names) if result.num_classes or result.decoder is not None else (),
        feature_dim=int(cfg.feature_dim), priors=options.priors, preset=options.preset, device=str(device),
        backend=backend, status="complete", timings_s=dict(result.timings), peak_memory_mb=float(result.peak_memory_mb),
        fps=len(frame_idx) / total_s if total_s > 0 else 0.0, num_gaussians=len(result.gmap), version=__version__,
        extra={"resolution": list(seq_info.intrinsics.size), "intrinsics": seq_info.intrinsics.to_dict(), "run_id": options.run_id, "counts": result.counts,
               "keyframe_positions": list(result.keyframe_positions), "frames": options.frames,
               "downscale": options.downscale, "resumed": bool(options.resume),
               "tracking_quality": quality_summary(result.quality),
               "loop_closures": [c.to_dict() for c in result.loops], **_feature_prior_extra(result)},
    )
    config = {"version": __version__, "engine": to_dict(cfg), "run": options.to_dict(), "sequence": sequence,
              "store_path": store_path, "device": str(device), "backend": backend}
    trajectory = Trajectory(timestamps, c2w, np.array(frame_idx))
    finish_run(partial, final, config=config, info=info, write_trajectory=lambda p: write_tum(p, trajectory),
               overwrite=options.overwrite)
    return info


def _feature_prior_extra(result) -> dict[str, Any]:
    """run.json's ``feature_prior`` entry of a feature-prior run (decoder dims, vocabulary, encoder)."""
    dec = result.decoder
    if dec is None:
        return {}
    voc = dec.vocabulary
    return {"feature_prior": {"decoder": [dec.in_dim, dec.out_dim], "vocabulary": list(voc.names) if voc else [],
                              "encoder": voc.encoder if voc else ""}}


def _evaluate_after_run(run_dir: Path, store: FrameSource, progress, device) -> RunMetrics | None:
    from gsffkit.eval import evaluate_run

    if not (store.info.has_pose or store.info.has_labels):
        log.info("the sequence has no ground truth; skipping metrics")
        return None
    return evaluate_run(run_dir, store, progress=progress, device=str(device))


def _fit_feature_dim(cfg, priors, overrides):
    """A label prior with more classes than the field's channels raises ``feature_dim`` to the
    class count (logged; the run's config.json records it); an explicit --set feature_dim wins."""
    from gsffkit.config import split_override

    need = int(priors.num_classes) if priors.kind == "labels" else 0
    if need > cfg.feature_dim and "feature_dim" not in {split_override(o)[0] for o in overrides}:
        log.info("the label prior has %d classes: feature_dim %d -> %d", need, cfg.feature_dim, need)
        cfg = dataclasses.replace(cfg, feature_dim=need)
    return cfg


# ----------------------------------------------------------------------------- priors
@dataclass(frozen=True)
class PriorsResult:
    cache: Path  # the cache folder
    kind: str  # the provider
    frames_computed: int  # 0 when cached
    frames_total: int  # prior frames in the cache
    cached: bool  # True: found complete, nothing computed
    seconds: float


def priors(sequence: str | None = None, *, kind: str = "gt", options: tuple[str, ...] | list[str] = (),
           workspace: Workspace | None = None, resume: bool = False, overwrite: bool = False,
           progress: ProgressFn | None = None) -> PriorsResult:
    """``gsffkit priors``: build (or find) the prior cache of provider ``kind`` for a stored
    sequence (default: the last ingested) in ``priors/<dataset>/<name>/<kind>-<hash>/``.
    ``options`` are ``key=value`` strings (``-o``); ``resume`` continues a half-built cache;
    ``overwrite`` rebuilds a complete one."""
    from gsffkit.io.store import SequenceStore
    from gsffkit.priors import make_producer, parse_prior_options, resolve_auto
    from gsffkit.priors.cache import build_cache

    ws = workspace or Workspace()
    ref = ws.resolve_sequence(sequence)
    with SequenceStore(ref.path) as store:
        kind = resolve_auto(kind, store)
        if kind == "none":
            raise ConfigError("--priors none has nothing to cache (param=--priors)")
        producer = make_producer(kind, store, **parse_prior_options(options))
        res = build_cache(producer, store, ws.priors_dir(ref.dataset, ref.name), resume=resume,
                          overwrite=overwrite, progress=progress)
    return PriorsResult(res.path, res.kind, res.frames_computed, res.frames_total, res.cached, res.seconds)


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
