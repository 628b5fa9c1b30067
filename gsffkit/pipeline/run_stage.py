"""The run stage: a stored sequence (or any FrameSource) + its priors -> the SLAM engine -> a run
folder, written atomically and evaluated when the sequence has ground truth.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gsffkit.atomic import naming_os_errors
from gsffkit.errors import ConfigError, GsffError, WorkspaceError, where
from gsffkit.locks import entry_lock
from gsffkit.log import ProgressFn
from gsffkit.runinfo import RunInfo, RunOptions
from gsffkit.structures import FrameSource, SequenceInfo
from gsffkit.workspace import RunRef, Workspace

if TYPE_CHECKING:  # the heavy stages load on first use, so `gsffkit --help` stays instant
    from gsffkit.engine.state import SlamResult
    from gsffkit.eval import RunMetrics

log = logging.getLogger(__name__)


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
