"""What the exporters read from a run folder: the map, labels, the trajectory, keyframe
poses, the intrinsics the run used, renders at a pose, and the sequence store's frames.

Every exporter loads through :func:`load_scene` first, so a missing or damaged map, or a
format that needs labels on a run without them, fails before any file is produced (one-line
:class:`~gsffkit.errors.ExportError` / :class:`~gsffkit.errors.EngineError`).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.render.types import surface_depth
from gsffkit.errors import ExportError, GsffError, where
from gsffkit.runinfo import RunInfo, RunPaths, read_run_info, run_resolution
from gsffkit.structures import Intrinsics
from gsffkit.trajectory import Trajectory, read_tum

log = logging.getLogger(__name__)


@dataclass
class RunScene:
    """A finished run as the exporters see it (tensors on the CPU)."""

    run_dir: Path
    info: RunInfo
    gmap: GaussianMap
    _trajectory: Trajectory | None = None
    _store: object | None = None
    _labels: np.ndarray | None = None
    _settings: object | None = field(default=None, repr=False)

    @property
    def has_labels(self) -> bool:
        return self.info.num_classes >= 2 and self.gmap.feature_dim >= self.info.num_classes

    def require_labels(self, fmt: str) -> None:
        if not self.has_labels:
            raise ExportError(f"format '{fmt}' needs semantic labels, but the run has none (num_classes "
                              f"{self.info.num_classes}, feature_dim {self.gmap.feature_dim})"
                              + where(path=self.run_dir, param="--format"))

    @property
    def labels(self) -> np.ndarray:
        """[N] int32 class per Gaussian (eq. 12 decoding, as the eval uses)."""
        if self._labels is None:
            from gsffkit.eval import decode_labels

            self._labels = decode_labels(self.gmap.features, self.info.num_classes).numpy().astype(np.int32)
        return self._labels

    @property
    def trajectory(self) -> Trajectory:
        """Estimated cam_to_world per processed frame (run.json's frame_indices order)."""
        if self._trajectory is None:
            p = RunPaths(self.run_dir).trajectory
            if not p.is_file():
                raise ExportError("run has no trajectory" + where(path=p))
            traj = read_tum(p)
            if len(traj) != len(self.info.frame_indices):
                raise ExportError(f"trajectory has {len(traj)} poses but run.json lists "
                                  f"{len(self.info.frame_indices)} processed frames" + where(path=p))
            self._trajectory = traj
        return self._trajectory

    def positions(self, which: str = "keyframes", every: int = 1) -> list[int]:
        """Positions (into frame_indices / the trajectory) of the keyframes, or every
        ``every``-th processed frame (``which="frames"``)."""
        if which == "keyframes":
            pos = {idx: p for p, idx in enumerate(self.info.frame_indices)}
            out = [pos[i] for i in self.info.keyframe_indices if i in pos]
            return out or [0]
        return list(range(0, len(self.info.frame_indices), max(1, int(every))))

    # ----------------------------------------------------------------- the sequence store
    @property
    def store(self):
        """The run's sequence store (its frames, intrinsics and ground truth)."""
        if self._store is None:
            from gsffkit.io.store import open_store

            path = Path(self.info.store_path)
            try:
                self._store = open_store(path)
            except GsffError as exc:
                raise ExportError(f"this format reads the run's sequence store, which cannot be opened: {exc}"
                                  ) from None
        return self._store

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics at the resolution the run processed (undistorted: the engine's model)."""
        base = self.store.info.intrinsics
        w, h = run_resolution(self.info, base.size)
        return base.resized(w, h).undistorted()

    def frame(self, position: int):
        """The store frame of processed position ``position``, resized to the run's resolution."""
        from gsffkit.frames import resize_frame

        return resize_frame(self.store[self.info.frame_indices[position]], self.intrinsics.size)

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None

    # ----------------------------------------------------------------- renders
    @property
    def render_settings(self):
        """The RenderSettings the run used (config.json ``engine.render``), else the defaults."""
        if self._settings is None:
            from gsffkit.config import from_dict
            from gsffkit.engine.render import RenderSettings

            try:
                doc = json.loads(RunPaths(self.run_dir).config.read_text())
                self._settings = from_dict(RenderSettings, doc["engine"]["render"])
            except (OSError, KeyError, TypeError, ValueError, GsffError) as exc:
                log.debug("render settings not read (%s); using defaults", exc)
                self._settings = RenderSettings()
        return self._settings

    def render(self, cam_to_world: np.ndarray, intr: Intrinsics | None = None, *, features: bool = False):
        """Render the map at ``cam_to_world`` (no grad). ``depth`` in the output is the raw
        alpha-weighted sum (as the engine renders it); see :func:`expected_depth`."""
        from gsffkit.engine.render import Camera, render
        from gsffkit.geometry import invert_se3

        intr = intr or self.intrinsics
        g = self.gmap
        cam = Camera.from_intrinsics(intr, torch.as_tensor(invert_se3(np.asarray(cam_to_world, np.float64)),
                                                           dtype=g.means.dtype))
        with torch.no_grad():
            return render(g.means, g.log_scales, g.opacity_logits, g.colors, cam,
                          features=g.features if features else None, render_features=features,
                          per_gaussian=False, settings=self.render_settings)


def expected_depth(out, alpha_min: float = 0.5) -> np.ndarray:
    """[H, W] float32 depth normalised by alpha (metres), 0 where alpha < ``alpha_min``."""
    d = surface_depth(out.depth.double(), out.alpha.double(), alpha_min, eps=1e-8)
    return d.numpy().astype(np.float32)


def load_scene(run_dir: str | Path, *, need_labels: str | None = None) -> RunScene:
    """The run's verified map (a damaged checkpoint is an EngineError naming the file); with
    ``need_labels`` (the format name) a run without semantic labels is refused."""
    from gsffkit.engine.checkpoint import load_map

    run_dir = Path(run_dir)
    paths = RunPaths(run_dir)
    if not paths.map.is_file():
        raise ExportError("run has no map checkpoint" + where(path=paths.map))
    info = read_run_info(run_dir)
    scene = RunScene(run_dir, info, load_map(paths.checkpoint, device="cpu"))
    if need_labels:
        scene.require_labels(need_labels)
    return scene


__all__ = ["RunScene", "expected_depth", "load_scene"]
