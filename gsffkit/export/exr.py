"""Per-view renders as multi-channel OpenEXR (``exr``), one file per keyframe (or every k-th
processed frame): ``<out>/frame_<store index>.exr``, scanline, ZIP, written with the OpenEXR
package.

Channels (all float32 unless noted), at the run's resolution:

- ``R``, ``G``, ``B``: rendered colour (linear blend of the map's display-sRGB colours);
- ``Z``: rendered depth in metres along the camera's +z axis (OpenCV axes), alpha-normalised,
  0 where alpha < 0.5 (the eval's valid-depth rule);
- ``A``: rendered accumulated opacity;
- ``label`` (uint32): argmax class of the rendered features (eq. 12), with semantics;
- ``pca.R``, ``pca.G``, ``pca.B``: the rendered feature map projected on the map features'
  first three principal components (one basis for the whole run, so colours agree across
  files; centred on the map's mean feature), or with ``features=full`` every channel as
  ``feat.NN``; ``features=none`` omits them.

Header attributes: ``camToWorld`` (m44d, our OpenCV-axes cam_to_world, column vectors),
``intrinsics`` (m33d, the 3x3 camera matrix K at this resolution), ``frameIndex`` (int, the
store frame), ``timestamp`` (float, seconds), ``classNames`` (string, comma-separated) with
semantics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded, check_fields
from gsffkit.errors import ConfigError, ExportError


@dataclass(frozen=True)
class ExrOptions:
    """``gsffkit export --format exr -o key=value``."""

    views: str = "keyframes"
    """keyframes | frames (every ``every``-th processed frame)."""
    every: int = bounded(1, ge=1)
    """Stride over processed frames when views = frames."""
    features: str = "pca"
    """pca (3 channels) | full (every feature channel) | none (ours: pca keeps files small)."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.views not in ("keyframes", "frames"):
            raise ConfigError(f"views must be keyframes or frames, got {self.views!r} (param=views)")
        if self.features not in ("pca", "full", "none"):
            raise ConfigError(f"features must be pca, full or none, got {self.features!r} (param=features)")


def pca_basis(features: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(mean [F], basis [F, k]) of the rows of ``features`` (zero columns pad k > F)."""
    f = np.asarray(features, np.float64)
    mean = f.mean(0) if len(f) else np.zeros(f.shape[1])
    if len(f) > 1:
        _, _, vt = np.linalg.svd(f - mean, full_matrices=False)
        basis = vt[:k].T
    else:
        basis = np.zeros((f.shape[1], 0))
    if basis.shape[1] < k:
        basis = np.concatenate([basis, np.zeros((f.shape[1], k - basis.shape[1]))], 1)
    # fix the sign so the output does not flip between runs: largest |entry| positive
    sign = np.sign(basis[np.abs(basis).argmax(0), np.arange(k)])
    return mean, basis * np.where(sign == 0, 1, sign)


def exr_bytes(header: dict, channels: dict[str, np.ndarray]) -> bytes:
    import tempfile

    import OpenEXR

    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **header}
    with tempfile.TemporaryDirectory(prefix="gsffkit-exr-") as tmp:
        p = Path(tmp) / "f.exr"
        with OpenEXR.File(hdr, dict(channels)) as f:  # dict(): OpenEXR replaces the values in place
            f.write(str(p))
        return p.read_bytes()


def export_exr(run_dir: Path, name: str, opts: ExrOptions) -> dict[str, bytes]:
    """``exr``: one multi-channel EXR per view under the output folder."""
    from gsffkit.eval import decode_labels
    from gsffkit.export.scene import expected_depth, load_scene

    scene = load_scene(run_dir)
    try:
        intr = scene.intrinsics
        traj = scene.trajectory
        want_feat = opts.features != "none" and scene.gmap.feature_dim > 0
        mean, basis = pca_basis(scene.gmap.features.float().numpy()) if want_feat else (None, None)
        files = {}
        for p in scene.positions(opts.views, opts.every):
            out = scene.render(traj.cam_to_world[p], intr, features=want_feat or scene.has_labels)
            rgb = out.rgb.numpy().astype(np.float32)
            ch = {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "Z": expected_depth(out),
                  "A": out.alpha.numpy().astype(np.float32)}
            if scene.has_labels:
                ch["label"] = decode_labels(out.features, scene.info.num_classes).numpy().astype(np.uint32)
            if want_feat:
                f = out.features.numpy().astype(np.float64)
                if opts.features == "full":
                    for c in range(f.shape[-1]):
                        ch[f"feat.{c:02d}"] = f[..., c].astype(np.float32)
                else:
                    # pixels the map does not cover (alpha 0) stay 0 rather than -mean @ basis
                    proj = (f - mean * out.alpha.numpy()[..., None]) @ basis
                    for c, k in enumerate("RGB"):
                        ch[f"pca.{k}"] = proj[..., c].astype(np.float32)
            ch = {k: np.ascontiguousarray(v) for k, v in ch.items()}
            idx = int(scene.info.frame_indices[p])
            header = {"camToWorld": np.asarray(traj.cam_to_world[p], np.float64),
                      "intrinsics": np.asarray(intr.K, np.float64), "frameIndex": idx,
                      "timestamp": float(traj.timestamps[p])}
            if scene.has_labels:
                header["classNames"] = ",".join(scene.info.class_names)
            files[f"{name}/frame_{idx:06d}.exr"] = exr_bytes(header, ch)
        if not files:  # pragma: no cover - positions() always returns one
            raise ExportError(f"no view to render (path={run_dir})")
        return files
    finally:
        scene.close()
