"""Export a run to files: a registry of formats, each a function returning the file contents.

A format function is ``fn(run_dir: Path, name: str) -> bytes | dict[str, bytes]``: ``name`` is
the output file name; a dict maps file names (relative to the output folder, e.g. the main
file plus sidecars) to contents. :func:`export` writes every file atomically (temp file beside
the target, renamed into place only after all files were produced), refuses to overwrite
existing files unless ``overwrite``, and defaults to the run's ``exports/`` folder.

A format with settings declares an options dataclass (``ExportFormat.options``, fields with
``bounded()`` ranges); its function is then ``fn(run_dir, name, options)`` and
``gsffkit export -o key=value`` fills it. A ``folder`` format writes ``name/...`` files (COLMAP,
EXR) and is refused as a whole when the folder exists, unless ``overwrite``.

Built in: ply, ply-semantic, trajectory-tum/-kitti, and glb/gltf, splat, mesh/mesh-semantic,
colmap, exr, mcap; each description names its coordinate frame (gsffkit.export.conventions
holds the one conversion, OpenCV-axes world -> glTF y-up). Other stages add formats with
:func:`register`; a format whose optional modules are missing is listed with the extra to
install.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Union

from gsffkit.atomic import naming_os_errors, sweep_stale
from gsffkit.errors import ExportError, MissingExtraError
from gsffkit.locks import entry_lock

log = logging.getLogger(__name__)

Payload = Union[bytes, dict[str, bytes]]


@dataclass(frozen=True)
class ExportFormat:
    name: str  # CLI name, e.g. "ply-semantic"
    description: str
    default_name: str  # file name in exports/ when no --out is given
    func: Callable[[Path, str], Payload]
    requires: tuple[str, ...] = ()  # importable modules the format needs
    extra: str = ""  # pip extra providing them
    options: type | None = None  # a config dataclass: func is then fn(run_dir, name, options)
    folder: bool = False  # the output is a folder named ``name`` (its files are keyed "name/...")

    def missing(self) -> list[str]:
        return [m for m in self.requires if importlib.util.find_spec(m) is None]


FORMATS: dict[str, ExportFormat] = {}


def register(fmt: ExportFormat) -> ExportFormat:
    FORMATS[fmt.name] = fmt
    return fmt


def available_formats() -> dict[str, str]:
    """name -> "" when usable, else the install hint."""
    return {n: ("" if not f.missing() else f"needs {', '.join(f.missing())}: pip install 'gsffkit[{f.extra}]'")
            for n, f in sorted(FORMATS.items())}


def _listing() -> str:
    return ", ".join(n if not hint else f"{n} ({hint})" for n, hint in available_formats().items())


def get_format(name: str) -> ExportFormat:
    fmt = FORMATS.get(name)
    if fmt is None:
        raise ExportError(f"unknown export format '{name}'; available: {_listing()} (param=--format)")
    miss = fmt.missing()
    if miss:
        raise MissingExtraError(f"export format '{name}' needs {', '.join(miss)}: pip install 'gsffkit[{fmt.extra}]'")
    return fmt


def format_options(spec: ExportFormat, options=()):
    """The format's options: an instance of ``spec.options`` as given, or built from
    ``key=value`` strings (``gsffkit export -o``); a format without options takes none."""
    from gsffkit.config import apply_overrides

    if spec.options is None:
        if options:
            raise ExportError(f"format '{spec.name}' takes no options (param=-o)")
        return None
    if isinstance(options, spec.options):
        return options
    return apply_overrides(spec.options(), list(options or ()))


def export(run_dir: str | Path, fmt: str, out: str | Path | None = None, *, overwrite: bool = False,
           options=()) -> list[Path]:
    """Export run ``run_dir`` as ``fmt`` to ``out`` (a file path; default
    ``<run>/exports/<format's default name>``). ``options``: the format's options dataclass
    or ``key=value`` strings. Returns the written paths, main file first."""
    run_dir = Path(run_dir)
    spec = get_format(fmt)
    opts = format_options(spec, options)
    if not (run_dir / "run.json").is_file():
        raise ExportError(f"not a run folder: run.json missing (path={run_dir})")
    out = Path(out) if out is not None else run_dir / "exports" / spec.default_name
    if spec.folder and out.exists() and not overwrite:
        raise ExportError(f"output exists (pass --overwrite to replace it) (path={out})")
    if out.is_dir() and not spec.folder:
        out = out / spec.default_name
    payload = spec.func(run_dir, out.name) if opts is None else spec.func(run_dir, out.name, opts)
    files = {out.name: payload} if isinstance(payload, (bytes, bytearray)) else dict(payload)
    targets = {out.parent / rel: data for rel, data in files.items()}
    with contextlib.ExitStack() as locks:  # one writer per output file, check to rename (gsffkit.locks)
        locks.enter_context(naming_os_errors(out))
        for p in sorted(targets):
            locks.enter_context(entry_lock(p, what="export"))
        sweep_stale(out.parent, names=[p.name for p in targets if p.parent == out.parent])
        existing = [str(p) for p in targets if p.exists()]
        if existing and not overwrite:
            raise ExportError(f"output exists (pass --overwrite to replace it) (path={', '.join(existing)})")
        _write_all(targets)
    written = sorted(targets, key=lambda p: p.name != out.name)
    log.info("exported %s: %s", fmt, ", ".join(str(p) for p in written))
    return written


def _write_all(targets: dict[Path, bytes]) -> None:
    """Stage every file as a temp file beside its target, then rename them all; on any error
    the temps are removed and no target is touched."""
    staged: list[tuple[Path, Path]] = []
    try:
        for path, data in targets.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            staged.append((Path(tmp), path))
            with os.fdopen(fd, "wb") as f:
                f.write(data)
        for tmp, path in staged:
            os.replace(tmp, path)
    finally:
        for tmp, _ in staged:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def _register_builtin() -> None:
    from gsffkit.export import ply, trajectory

    register(ExportFormat("ply", "3DGS PLY (INRIA layout, SH degree 0); the run's world, OpenCV camera axes, metres", "map.ply", ply.export_ply))
    register(ExportFormat("ply-semantic", "3DGS PLY coloured by label + label/f_feat_* properties and "
                          ".features.npy/.labels.npy sidecars; frame as ply", "map-semantic.ply", ply.export_ply_semantic))
    register(ExportFormat("trajectory-tum", "estimated cam_to_world, TUM text; OpenCV camera axes, run's world", "trajectory.tum.txt",
                          trajectory.export_tum))
    register(ExportFormat("trajectory-kitti", "estimated cam_to_world, KITTI 3x4 rows; OpenCV camera axes, run's world", "trajectory.kitti.txt",
                          trajectory.export_kitti))
    _register_extended()


def _register_extended() -> None:
    """The formats of issue 16; each line states the coordinate frame (gsffkit.export.conventions)."""
    from gsffkit.export import colmap, exr, gltf, mcap, mesh, splat

    exp = ("pygltflib",)
    register(ExportFormat("glb", "3DGS splats, glTF binary with KHR_gaussian_splatting (+COLOR_0, _LABEL, _FEATURE_*);"
                          " glTF y-up, right-handed, metres: (x, y, z) -> (x, -y, -z)", "map.glb",
                          gltf.export_glb, requires=exp, extra="export"))
    register(ExportFormat("gltf", "as glb, but .gltf JSON + .bin buffer; glTF y-up, right-handed, metres",
                          "map.gltf", gltf.export_gltf, requires=exp, extra="export"))
    register(ExportFormat("splat", "antimatter15 .splat, 32 bytes a splat, sorted by size x opacity; OpenCV-axes "
                          "world as in the PLY", "map.splat", splat.export_splat))
    tm = ("trimesh", "open3d")
    register(ExportFormat("mesh", "TSDF mesh of the map's renders at the keyframes, rendered colours (+label); "
                          ".ply/.obj: OpenCV-axes world, .glb: glTF y-up (-o voxel_size=...)", "mesh.ply",
                          mesh.export_mesh, requires=tm, extra="export", options=mesh.MeshOptions))
    register(ExportFormat("mesh-semantic", "the mesh coloured by label palette, per-vertex majority label; "
                          "frames as mesh", "mesh-semantic.ply", mesh.export_mesh_semantic, requires=tm,
                          extra="export", options=mesh.MeshOptions))
    register(ExportFormat("colmap", "COLMAP sparse model (PINHOLE, estimated poses, points3D from the Gaussians) + "
                          "images; COLMAP's OpenCV camera axes, world = run's", "colmap", colmap.export_colmap,
                          requires=("pycolmap",), extra="export", options=colmap.ColmapOptions, folder=True))
    register(ExportFormat("exr", "per keyframe OpenEXR: rgb, depth Z, alpha A, label, feature PCA (or all); "
                          "OpenCV camera axes, cam_to_world in the header", "exr", exr.export_exr,
                          requires=("OpenEXR",), extra="export", options=exr.ExrOptions, folder=True))
    register(ExportFormat("mcap", "Foxglove MCAP: est./GT poses (FrameTransform, PosesInFrame), input and rendered "
                          "images, map points by rgb and label; OpenCV camera axes, frame 'world'", "run.mcap",
                          mcap.export_mcap, options=mcap.McapOptions))


_register_builtin()

__all__ = ["ExportFormat", "FORMATS", "available_formats", "export", "format_options", "get_format", "register"]
