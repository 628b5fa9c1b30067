"""Replica reader, NICE-SLAM / iMAP render layout (reference/anchors.md 1.2).

Layout::

    Replica/cam_params.json                 # optional, here or in the scene folder
    Replica/room0/results/frame000000.jpg   # 1200x680 colour
    Replica/room0/results/depth000000.png   # uint16, / 6553.5 = metres
    Replica/room0/traj.txt                  # 16 floats a line: row-major cam_to_world

- The images decide the length. Frame number N uses line N of ``traj.txt`` (0-based), so
  a longer ``traj.txt`` is fine (the shared office0 has 4 images and 2000 lines) and a
  shorter one is an error.
- Intrinsics and depth scale come from ``cam_params.json`` (key ``"camera"``: w h fx fy cx
  cy scale) in the scene folder or its parent, else from :data:`CAMERA`; keyword options
  override both.
- Replica has no timestamps: frame number / ``fps`` (30 Hz, the render rate NICE-SLAM
  assumes) is used.
- Poses are OpenCV camera axes, used as they are (no NeRF axis flip).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded
from gsffkit.errors import DatasetError, where
from gsffkit.io.base import (
    FrameRecord,
    ImageSpec,
    SequenceReader,
    list_numbered,
    load_json,
    pair_numbered,
    parse_options,
    pose_or_invalid,
    require_dir,
    require_file,
)
from gsffkit.io.camera import CameraOverrides, apply_overrides
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)

# The constants of this reader: NICE-SLAM configs/Replica/replica.yaml, identical in MonoGS,
# SplaTAM, Gaussian-SLAM and nvblox's cam_params.json (anchors 1.2).
CAMERA = dict(w=1200, h=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5, scale=6553.5)
FPS = 30.0  # assumed frame rate for timestamps (Replica renders have none)


@dataclass(frozen=True)
class ReplicaOptions(CameraOverrides):
    """Options of :class:`ReplicaReader`.

    Camera overrides (:class:`~gsffkit.io.camera.CameraOverrides`) default to cam_params.json,
    else to :data:`CAMERA` (NICE-SLAM: 1200 x 680, fx = fy = 600, cx 599.5, cy 339.5).
    """

    depth_scale: float | None = bounded(None, gt=0)
    """Raw depth units per metre; default None = cam_params.json, else 6553.5 (NICE-SLAM)."""
    cam_params: str | None = None
    """Path of a cam_params.json; default None = <scene>/cam_params.json or <scene>/../."""
    fps: float = bounded(FPS, gt=0)
    """Timestamps are frame number / fps; default 30 (our choice; renders have no clock)."""
    crop_edge: int = bounded(0, ge=0)
    """Pixels cropped from each border; default 0 (NICE-SLAM/MonoGS)."""


def find_cam_params(root: Path, explicit: str | None) -> Path | None:
    if explicit is not None:
        return require_file(Path(explicit), "cam_params")
    for cand in (root / "cam_params.json", root.parent / "cam_params.json"):
        if cand.is_file():
            return cand
    return None


def read_cam_params(path: Path) -> tuple[Intrinsics, float]:
    """cam_params.json -> (intrinsics, depth scale)."""
    data = load_json(path, "cam_params")
    cam = data.get("camera") if isinstance(data, dict) else None
    if not isinstance(cam, dict):
        raise DatasetError(f"cam_params.json has no 'camera' object{where(path, param='camera')}")
    try:
        intr = Intrinsics(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]),
                          int(cam["w"]), int(cam["h"]))
        scale = float(cam.get("scale", CAMERA["scale"]))
    except KeyError as exc:
        raise DatasetError(f"cam_params.json camera lacks {exc.args[0]!r}{where(path, param=exc.args[0])}") from None
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"cam_params.json has a non-numeric value: {exc}{where(path, param='camera')}") from None
    return intr, scale


def read_matrix_lines(path: Path, n: int, param: str = "traj.txt", allow_invalid: bool = False,
                      skip_comments: bool = True) -> list[tuple[np.ndarray | None, bool]]:
    """The first ``n`` lines of a 16-floats-a-line trajectory as validated 4x4 matrices."""
    require_file(path, param)
    lines = [ln for ln in path.read_text().splitlines()
             if ln.strip() and not (skip_comments and ln.lstrip().startswith("#"))]
    if len(lines) < n:
        raise DatasetError(f"{param} has {len(lines)} poses but the images need {n}"
                           f"{where(path, len(lines), param)}")
    out = []
    for i, line in enumerate(lines[:n]):
        try:
            vals = np.array([float(v) for v in line.replace(",", " ").split()], np.float64)
        except ValueError:
            raise DatasetError(f"non-numeric value in pose line {i + 1}{where(path, i, param)}") from None
        if vals.size != 16:
            raise DatasetError(f"pose line {i + 1} has {vals.size} numbers, expected 16{where(path, i, param)}")
        out.append(pose_or_invalid(vals.reshape(4, 4), path, i, allow_invalid))
    return out


def detect(path: Path) -> bool:
    res = path / "results"
    if not (res.is_dir() and (path / "traj.txt").is_file()):
        return False
    return any(res.glob("frame*.jpg")) or any(res.glob("frame*.png"))


class ReplicaReader(SequenceReader):
    """Replica NICE-SLAM scene folder -> frames (see the module docstring)."""

    dataset = "replica"

    def __init__(self, path: str | Path, **options):
        root = require_dir(Path(path), "path", "Replica scene folder")
        opts = parse_options(ReplicaOptions, options, root)
        res = require_dir(root / "results", "results")
        colors = list_numbered(res, r"frame(\d+)\.(?:jpg|png)", "rgb")
        depths = list_numbered(res, r"depth(\d+)\.png", "depth")
        pairs = pair_numbered(colors, depths, "colour", "depth", res)
        cp = find_cam_params(root, opts.cam_params)
        if cp is not None:
            base, scale = read_cam_params(cp)
        else:
            base = Intrinsics(CAMERA["fx"], CAMERA["fy"], CAMERA["cx"], CAMERA["cy"], CAMERA["w"], CAMERA["h"])
            scale = CAMERA["scale"]
        intr = apply_overrides(base, opts, root)
        scale = opts.depth_scale if opts.depth_scale is not None else scale
        traj_path = root / "traj.txt"
        need = max(n for n, _, _ in pairs) + 1
        poses = read_matrix_lines(traj_path, need)
        records = [FrameRecord(timestamp=n / opts.fps, color=c, depth=d, cam_to_world=poses[n][0],
                               source_index=n) for n, c, d in pairs]
        spec = ImageSpec(depth_scale=scale, depth_size=intr.size, color_size=intr.size,
                         crop_edge=opts.crop_edge, depth_noise="none")  # rendered depth
        self._setup(root=root, name=root.name, records=records, intrinsics=intr, spec=spec, options=opts,
                    calibration_files=[traj_path] + ([cp] if cp else []),
                    extra={"cam_params": None if cp is None else str(cp), "depth_scale": scale,
                           "timestamps": f"frame number / {opts.fps:g} Hz"})
