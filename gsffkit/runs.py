"""The run stage: sequence store + priors -> SLAM engine -> run folder (+ metrics).

``run_sequence(workspace, sequence, options)`` is what ``gsffkit run`` calls; ``run_source``
does the same for any FrameSource (the benchmarks use it on in-memory sources).

Steps: resolve the device once (auto | cpu | cuda), pick the preset (default ``cpu`` on CPU,
``paper`` on CUDA) and apply ``--set`` overrides, select frames (``A:B[:stride]``), resize
(rgb with INTER_AREA, depth and labels with INTER_NEAREST, intrinsics with
``Intrinsics.resized``), build the priors, run the engine with checkpoints in the partial
folder ``runs/<dataset>/<name>/.<run-id>.partial/`` (what ``--resume`` continues), then write
the run folder atomically in the layout of :mod:`gsffkit.runinfo` and evaluate it with
:func:`gsffkit.eval.evaluate_run` when ground truth exists.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from gsffkit.errors import ConfigError, EngineError, GsffError, WorkspaceError, where
from gsffkit.log import ProgressFn, report
from gsffkit.structures import Frame, FrameSource, Intrinsics, Observation

log = logging.getLogger(__name__)

OPTIONS_FILE = "options.json"


@dataclass(frozen=True)
class RunOptions:
    """Options of one run (the CLI's flags)."""

    priors: str = "gt"
    """Prior provider: gt | none (gsffkit.priors.PROVIDERS)."""
    preset: str | None = None
    """paper | speedup | cpu; None: cpu on CPU, paper on CUDA."""
    overrides: tuple[str, ...] = ()
    """``key=value`` overrides of the SlamConfig (``--set``)."""
    frames: str | None = None
    """``A:B[:stride]`` over store positions (Python slice semantics); None = all."""
    resolution: tuple[int, int] | None = None
    """(width, height) to resize frames to."""
    downscale: float | None = None
    """Divide width and height by this (exclusive with resolution)."""
    device: str = "auto"
    """auto | cpu | cuda (resolved once here)."""
    run_id: str | None = None
    """Run folder name; default ``<preset>-<priors>-<YYYYmmdd-HHMMSS>``."""
    resume: bool = False
    """Continue the partial run ``run_id`` (default: the newest partial run of the sequence)."""
    overwrite: bool = False
    """Replace an existing run folder of the same id."""
    evaluate: bool = True
    """Call gsffkit.eval.evaluate_run afterwards when it exists."""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["overrides"] = list(self.overrides)
        d["resolution"] = list(self.resolution) if self.resolution else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunOptions":
        d = dict(d)
        d["overrides"] = tuple(d.get("overrides", ()))
        d["resolution"] = tuple(d["resolution"]) if d.get("resolution") else None
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class RunOutcome:
    run_dir: Path
    info: Any  # gsffkit.runinfo.RunInfo
    metrics: Any | None  # what gsffkit.eval.evaluate_run returned, or None
    result: Any  # gsffkit.engine.slam.SlamResult


# ----------------------------------------------------------------------------- helpers
def resolve_device(name: str = "auto"):
    """auto -> cuda when available else cpu; cuda without CUDA is an error."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda but CUDA is not available on this machine (param=device)")
        return torch.device(name)
    raise ConfigError(f"unknown device {name!r} (auto | cpu | cuda) (param=device)")


def parse_frames(spec: str | None, n: int) -> list[int]:
    """``A:B[:stride]`` (slice semantics, empty parts allowed) -> store positions."""
    if spec is None or spec.strip() in ("", ":"):
        return list(range(n))
    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ConfigError(f"--frames {spec!r} must look like A:B or A:B:stride (param=frames)")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ConfigError(f"--frames {spec!r}: parts must be integers (param=frames)") from None
    if len(vals) == 3 and vals[2] is not None and vals[2] <= 0:
        raise ConfigError(f"--frames {spec!r}: stride must be positive (param=frames)")
    out = list(range(n))[slice(*vals)]
    if not out:
        raise ConfigError(f"--frames {spec!r} selects no frame of {n} (param=frames)")
    return out


# The cpu preset's densities and iteration counts were chosen at 320x240 (benchmarks/results/
# slam.md). Measured on 40 redkitchen frames: 640x480 took 3.1x the engine time of 320x240
# (27.2 vs 8.9 s, 4x the Gaussians).
CPU_PRESET_SIZE = (320, 240)


def _hint_resolution(size: tuple[int, int], preset_name: str, device) -> None:
    """Warn when the cpu preset runs on a CPU at more pixels than it was tuned for."""
    w, h = int(size[0]), int(size[1])
    ratio = w * h / (CPU_PRESET_SIZE[0] * CPU_PRESET_SIZE[1])
    if preset_name == "cpu" and str(device).startswith("cpu") and ratio > 1.5:
        log.warning("preset cpu at %dx%d on a CPU: %.1fx the pixels of %dx%d, the size it was tuned at (640x480 "
                    "measured ~3x the time per frame); add --resolution %dx%d or --downscale for speed "
                    "(param=resolution)", w, h, ratio, *CPU_PRESET_SIZE, *CPU_PRESET_SIZE)


def target_size(intr: Intrinsics, resolution: tuple[int, int] | None, downscale: float | None) -> tuple[int, int] | None:
    """(width, height) to resize to, or None to keep the stored size."""
    if resolution and downscale:
        raise ConfigError("give --resolution or --downscale, not both (param=resolution)")
    if resolution:
        w, h = int(resolution[0]), int(resolution[1])
        if w < 8 or h < 8:
            raise ConfigError(f"--resolution {w}x{h} is too small (param=resolution)")
        return None if (w, h) == (intr.width, intr.height) else (w, h)
    if downscale:
        if downscale < 1:
            raise ConfigError(f"--downscale {downscale} must be >= 1 (param=downscale)")
        w, h = int(round(intr.width / downscale)), int(round(intr.height / downscale))
        return None if (w, h) == (intr.width, intr.height) else (w, h)
    return None


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise ConfigError(f"--resolution {text!r} must look like WxH, e.g. 320x240 (param=resolution)") from None


def resize_frame(frame: Frame, size: tuple[int, int]) -> Frame:
    """rgb INTER_AREA, depth/labels INTER_NEAREST, intrinsics resized (SplaTAM-style)."""
    import cv2

    w, h = size
    rgb = cv2.resize(np.asarray(frame.rgb, np.float32), (w, h), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(np.asarray(frame.depth, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    labels = frame.labels
    if labels is not None:
        dt = np.asarray(labels).dtype
        labels = cv2.resize(np.asarray(labels).astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(dt)
    return dataclasses.replace(frame, rgb=rgb, depth=depth, labels=labels, intrinsics=frame.intrinsics.resized(w, h))


class ResizedSource:
    """A FrameSource view of ``source`` with every frame resized to ``size`` (None: as is)."""

    def __init__(self, source: FrameSource, size: tuple[int, int] | None):
        self.source = source
        self._source = source
        self._size = size
        info = source.info
        self.info = info if size is None else dataclasses.replace(info, intrinsics=info.intrinsics.resized(*size))

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, i: int) -> Frame:
        f = self._source[i]
        return f if self._size is None else resize_frame(f, self._size)

    def __iter__(self):
        for f in self._source:
            yield f if self._size is None else resize_frame(f, self._size)


class ObservationSequence(Sequence[Observation]):
    """Lazy ``Sequence[Observation]`` over the selected positions of a source; the most
    recent frames are cached (tracking reads each frame once, mapping re-reads keyframes)."""

    def __init__(self, source: FrameSource, positions: Sequence[int], cache: int = 4):
        self._source = source
        self.positions = list(positions)
        self._cache: dict[int, Observation] = {}
        self._cache_size = cache
        self._timestamps: dict[int, float] = {}

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if i in self._cache:
            return self._cache[i]
        obs = self._source[self.positions[i]].observation()
        self._timestamps[i] = float(obs.timestamp)
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[i] = obs
        return obs

    def timestamp(self, i: int) -> float:
        """Timestamp of position ``i`` (read without resizing when not seen yet, e.g. after a resume)."""
        if i not in self._timestamps:
            raw = getattr(self._source, "source", self._source)
            self._timestamps[i] = float(raw[self.positions[i]].timestamp)
        return self._timestamps[i]


def _progress_callback(progress: ProgressFn | None, user_callback=None):
    from gsffkit.engine.slam import FrameTracked

    def cb(ev) -> None:
        if isinstance(ev, FrameTracked):
            report(progress, "run", ev.position + 1, ev.total, keyframes=ev.num_keyframes,
                   gaussians=ev.num_gaussians, fps=round(ev.fps, 2))
        if user_callback is not None:
            user_callback(ev)

    return cb


def default_preset(device) -> str:
    return "paper" if getattr(device, "type", str(device)) == "cuda" else "cpu"


def _backend_name(cfg, device) -> str:
    try:
        from gsffkit.engine.render.backends import select_backend

        return select_backend(cfg.render, device)
    except GsffError:
        raise
    except Exception:  # pragma: no cover - renderer without selection helper
        return str(cfg.render.backend)


# ----------------------------------------------------------------------------- the stage
def run_source(source: FrameSource, runs_dir: str | Path, options: RunOptions = RunOptions(), *,
               sequence: str = "", store_path: str = "", progress: ProgressFn | None = None,
               callback=None, eval_store: FrameSource | None = None) -> RunOutcome:
    """Run the engine on ``source`` and write ``runs_dir/<run-id>/``.

    Args:
        source: frames (a SequenceStore or any FrameSource).
        runs_dir: the sequence's runs folder (``Workspace.runs_dir``).
        options: see :class:`RunOptions`. With ``resume`` the options saved in the partial
            folder are used (only ``device`` and ``evaluate`` may change).
        sequence / store_path: recorded in run.json (``dataset/name``, store folder).
        progress: gsffkit.log.Progress callback (stage "run", then "eval").
        callback: receives the engine's events too (tests use it to interrupt a run).
        eval_store: ground truth for the evaluation (default: ``source``).
    """
    import torch

    from gsffkit import __version__
    from gsffkit.atomic import atomic_dir, atomic_write_text
    from gsffkit.config import apply_overrides, to_dict
    from gsffkit.engine.config import adapt_to_sequence
    from gsffkit.engine.config import preset as make_preset
    from gsffkit.engine.slam import run_slam
    from gsffkit.priors import build_priors
    from gsffkit.runinfo import RunInfo, RunPaths
    from gsffkit.trajectory import Trajectory, write_tum

    runs_dir = Path(runs_dir)
    t_start = time.perf_counter()
    if options.resume:
        partial = _find_partial(runs_dir, options.run_id)
        saved = json.loads((partial / OPTIONS_FILE).read_text())
        options = dataclasses.replace(RunOptions.from_dict(saved), resume=True, device=options.device,
                                      evaluate=options.evaluate, overwrite=options.overwrite)
        run_id = options.run_id
    device = resolve_device(options.device)
    preset_name = options.preset or default_preset(device)
    cfg = apply_overrides(make_preset(preset_name), list(options.overrides))
    if not options.resume:
        run_id = options.run_id or f"{preset_name}-{options.priors}-{time.strftime('%Y%m%d-%H%M%S')}"
        options = dataclasses.replace(options, run_id=run_id, preset=preset_name)
        partial = runs_dir / f".{run_id}.partial"
        final = runs_dir / run_id
        if final.exists() and not options.overwrite:
            raise WorkspaceError(f"run '{run_id}' already exists (pass --overwrite to replace it)" + where(final))
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir(parents=True)
        atomic_write_text(partial / OPTIONS_FILE, json.dumps(options.to_dict(), indent=1))
    final = runs_dir / run_id
    if final.exists() and not options.overwrite:
        raise WorkspaceError(f"run '{run_id}' already exists (pass --overwrite to replace it)" + where(final))

    cfg = adapt_to_sequence(cfg, source.info, options.overrides)
    size = target_size(source.info.intrinsics, options.resolution, options.downscale)
    view = ResizedSource(source, size)
    positions = parse_frames(options.frames, len(view))
    observations = ObservationSequence(view, positions)
    priors = build_priors(options.priors, view)
    backend = _backend_name(cfg, device)
    log.info("run %s: %d frames of %s at %s, preset %s, priors %s, device %s, backend %s", run_id, len(positions),
             sequence or "source", size or source.info.intrinsics.size, preset_name, options.priors, device, backend)
    _hint_resolution(size or source.info.intrinsics.size, preset_name, device)

    ckpt_dir = partial / "checkpoint"
    if options.resume:
        from gsffkit.engine import checkpoint as ckpt

        resume = ckpt.exists(ckpt_dir)
        if not resume:
            log.info("no checkpoint in %s yet; starting from the first frame", partial)
    else:
        resume = False
    result = run_slam(observations, priors, cfg, callback=_progress_callback(progress, callback),
                      checkpoint_dir=ckpt_dir, resume=resume, device=device)

    # ---------------------------------------------------------------- the run folder
    w2c = result.world_to_cam
    from gsffkit.geometry import invert_se3

    c2w = np.stack([invert_se3(T) for T in w2c])
    frame_idx = list(result.frame_indices)
    timestamps = np.array([observations.timestamp(i) for i in range(len(positions))])
    peak = result.peak_memory_mb
    timings = dict(result.timings)
    total_s = timings.get("total", 0.0)
    res_wh = list(size) if size else list(source.info.intrinsics.size)
    info = RunInfo(
        sequence=sequence, store_path=str(store_path), frame_indices=tuple(frame_idx),
        keyframe_indices=tuple(result.keyframe_indices), num_classes=int(result.num_classes),
        class_names=tuple(source.info.class_names) if result.num_classes else (),
        feature_dim=int(cfg.feature_dim), priors=options.priors, preset=preset_name, device=str(device),
        backend=backend, status="complete", timings_s=timings, peak_memory_mb=float(peak),
        fps=len(frame_idx) / total_s if total_s > 0 else 0.0, num_gaussians=len(result.gmap), version=__version__,
        extra={"resolution": res_wh, "intrinsics": view.info.intrinsics.to_dict(), "run_id": run_id,
               "counts": result.counts, "keyframe_positions": list(result.keyframe_positions),
               "frames": options.frames, "downscale": options.downscale, "resumed": bool(options.resume)},
    )
    config_doc = {"version": __version__, "engine": to_dict(cfg), "run": options.to_dict(),
                  "sequence": sequence, "store_path": str(store_path), "device": str(device), "backend": backend}
    with atomic_dir(final, overwrite=options.overwrite, what="run") as tmp:
        paths = RunPaths(tmp)
        atomic_write_text(paths.config, json.dumps(config_doc, indent=1))
        atomic_write_text(paths.info, json.dumps(info.to_dict(), indent=1))
        write_tum(paths.trajectory, Trajectory(timestamps, c2w, np.array(frame_idx)))
        os.replace(ckpt_dir, paths.checkpoint)  # last: a failure before keeps the partial resumable
    shutil.rmtree(partial, ignore_errors=True)
    log.info("run written to %s (%.1f s, %d keyframes, %d Gaussians)", final, time.perf_counter() - t_start,
             len(result.keyframe_indices), len(result.gmap))

    metrics = None
    if options.evaluate:
        metrics = _evaluate(final, eval_store if eval_store is not None else source, progress, device)
    return RunOutcome(final, info, metrics, result)


def _evaluate(run_dir: Path, store: FrameSource, progress, device):
    try:
        from gsffkit.eval import evaluate_run
    except ImportError:
        log.info("gsffkit.eval not available; skipping metrics")
        return None
    has_gt = bool(getattr(store.info, "has_pose", False) or getattr(store.info, "has_labels", False))
    if not has_gt:
        log.info("the sequence has no ground truth; skipping metrics")
        return None
    return evaluate_run(run_dir, store, progress=progress, device=str(device))


def _find_partial(runs_dir: Path, run_id: str | None) -> Path:
    if run_id:
        p = runs_dir / f".{run_id}.partial"
        if not (p / OPTIONS_FILE).is_file():
            raise WorkspaceError(f"no interrupted run '{run_id}' to resume" + where(p))
        return p
    cands = sorted((p for p in runs_dir.glob(".*.partial") if (p / OPTIONS_FILE).is_file()),
                   key=lambda p: p.stat().st_mtime) if runs_dir.is_dir() else []
    if not cands:
        raise WorkspaceError("no interrupted run to resume" + where(runs_dir))
    return cands[-1]


def run_sequence(workspace=None, sequence: str | None = None, options: RunOptions = RunOptions(), *,
                 progress: ProgressFn | None = None, callback=None) -> RunOutcome:
    """``gsffkit run``: resolve the sequence (default: the last ingested), open its store, run."""
    from gsffkit.io.store import SequenceStore
    from gsffkit.workspace import RunRef, Workspace

    ws = workspace if isinstance(workspace, Workspace) else Workspace(workspace)
    ref = ws.resolve_sequence(sequence)
    with SequenceStore(ref.path) as store:
        out = run_source(store, ws.runs_dir(ref.dataset, ref.name), options, sequence=ref.key,
                         store_path=str(ref.path), progress=progress, callback=callback)
    ws.remember_run(RunRef(ref, out.run_dir.name, out.run_dir))
    return out
