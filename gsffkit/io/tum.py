"""TUM RGB-D reader (``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt``).

Layout::

    rgbd_dataset_freiburg1_desk/
        rgb.txt  depth.txt  groundtruth.txt   # "timestamp path" / "timestamp tx ty tz qx qy qz qw"
        rgb/<stamp>.png  depth/<stamp>.png    # 640x480, depth uint16 / 5000 = metres

- The camera (fr1/fr2/fr3) comes from the folder name (``freiburg1`` -> fr1) or the
  ``camera`` option; each constant of :data:`CAMERAS` can be overridden (``fx=...``).
- Streams are associated with ``assoc='slam80ms'`` (default, MonoGS/SplaTAM) or ``'tum20ms'``
  (the benchmark tool); see :mod:`gsffkit.io.associate`. Frames that do not associate are
  recorded in ``SequenceInfo.dropped``.
- ``undistort='color'`` (default when the camera has distortion: fr1, fr2) remaps the colour
  image with cv2 keeping K, as MonoGS does; depth is never undistorted. The frames'
  intrinsics then carry no distortion. ``undistort='none'`` keeps the images as recorded and
  the distortion coefficients in the intrinsics.
- ``groundtruth.txt`` is optional: without it frames have no pose (``has_pose`` False).
  A NaN or non-unit quaternion in it is an error.
- Timestamps are the seconds written in ``rgb.txt``.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded
from gsffkit.errors import DatasetError, where
from gsffkit.io.associate import DEFAULT_FRAME_RATE, associate
from gsffkit.io.base import (
    FrameRecord,
    ImageSpec,
    SequenceReader,
    drops_from_association,
    parse_options,
    require_dir,
    require_file,
)
from gsffkit.io.camera import LensOverrides, apply_overrides
from gsffkit.structures import Intrinsics
from gsffkit.trajectory import read_tum

log = logging.getLogger(__name__)

# The constants of this reader (reference/anchors.md 1.1). Intrinsics and OpenCV distortion
# (k1 k2 p1 p2 k3) are MonoGS configs/rgbd/tum/fr{1,2,3}_*.yaml, which equal the TUM
# benchmark's published calibration with more digits; fr3 images are already undistorted.
CAMERAS: dict[str, dict] = {
    "fr1": dict(fx=517.306408, fy=516.469215, cx=318.643040, cy=255.313989,
                distortion=(0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "fr2": dict(fx=520.908620, fy=521.007327, cx=325.141442, cy=249.701764,
                distortion=(0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "fr3": dict(fx=535.4, fy=539.2, cx=320.1, cy=247.6, distortion=()),
}
WIDTH, HEIGHT = 640, 480  # every TUM RGB-D sequence
DEPTH_SCALE = 5000.0  # TUM: uint16 / 5000 = metres (all anchors)

# Short names used on the command line -> the benchmark's folder names (MonoGS calls
# fr3/long_office_household "fr3_office").
ALIASES = {"fr3_office": "fr3_long_office_household"}


@dataclass(frozen=True)
class _TumCamera:
    """The :class:`TumOptions` field listed before the camera overrides."""

    camera: str | None = None
    """'fr1' | 'fr2' | 'fr3'; default None = from the folder name (freiburgN)."""


@dataclass(frozen=True)
class TumOptions(LensOverrides, _TumCamera):
    """Options of :class:`TumReader` (every constant above can be overridden).

    Camera overrides (:class:`~gsffkit.io.camera.LensOverrides`): fx, fy, cx, cy and distortion
    default to CAMERAS[camera] (MonoGS/TUM calibration; fr3 has no distortion), width and height
    to 640 x 480 (TUM).
    """

    depth_scale: float = bounded(DEPTH_SCALE, gt=0)
    """Raw depth units per metre; default 5000 (TUM, all anchors)."""
    undistort: str | None = None
    """'color' | 'none'; default None = 'color' when there is distortion (MonoGS), else 'none'."""
    assoc: str = "slam80ms"
    """'slam80ms' (MonoGS/SplaTAM, default) or 'tum20ms' (TUM associate.py)."""
    max_dt: float | None = bounded(None, gt=0)
    """Association window in s; default None = 0.08 (slam80ms) / 0.02 (tum20ms)."""
    frame_rate: float = bounded(DEFAULT_FRAME_RATE, gt=0)
    """slam80ms frame-rate filter in Hz; default 32 (MonoGS/SplaTAM)."""
    offset: float = bounded(0.0)
    """tum20ms time offset added to the depth stamps, s; default 0 (TUM associate.py)."""
    crop_edge: int = bounded(0, ge=0)
    """Pixels cropped from each border; default 0 (MonoGS; Gaussian-SLAM uses 50 on fr1)."""
    groundtruth: str | None = None
    """Pose file relative to the folder; default None = groundtruth.txt when present."""


def camera_from_folder(folder: str) -> str | None:
    """'rgbd_dataset_freiburg2_xyz' -> 'fr2'; also accepts 'fr2_xyz'; None if unknown."""
    m = re.search(r"freiburg(\d)", folder) or re.match(r"fr(\d)(?:_|$)", folder)
    if m and f"fr{m.group(1)}" in CAMERAS:
        return f"fr{m.group(1)}"
    return None


def short_name(folder: str) -> str:
    """'rgbd_dataset_freiburg1_desk' -> 'fr1_desk' (other names unchanged)."""
    m = re.fullmatch(r"rgbd_dataset_freiburg(\d)_(.+)", folder)
    return f"fr{m.group(1)}_{m.group(2)}" if m else folder


def folder_name(name: str) -> str:
    """'fr1_desk' -> 'rgbd_dataset_freiburg1_desk' (aliases applied; full names unchanged)."""
    name = ALIASES.get(name, name)
    m = re.fullmatch(r"fr(\d)_(.+)", name)
    return f"rgbd_dataset_freiburg{m.group(1)}_{m.group(2)}" if m else name


def read_list(path: Path, param: str) -> tuple[np.ndarray, list[str]]:
    """A TUM 'timestamp filename' list (comments '#')."""
    require_file(path, param)
    stamps, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise DatasetError(f"expected 'timestamp filename'{where(path, param=f'{param} line {lineno}')}")
        try:
            t = float(parts[0])
        except ValueError:
            raise DatasetError(f"bad timestamp {parts[0]!r}{where(path, param=f'{param} line {lineno}')}") from None
        stamps.append(t)
        names.append(parts[1])
    if not stamps:
        raise DatasetError(f"no entries{where(path, param=param)}")
    return np.asarray(stamps, np.float64), names


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


class TumReader(SequenceReader):
    """TUM RGB-D sequence folder -> frames (see the module docstring)."""

    dataset = "tum"

    def __init__(self, path: str | Path, **options):
        root = require_dir(Path(path), "path", "TUM sequence folder")
        opts = parse_options(TumOptions, options, root)
        cam = opts.camera or camera_from_folder(root.name)
        if cam is not None and cam not in CAMERAS:
            raise DatasetError(f"unknown TUM camera '{cam}', expected one of {', '.join(CAMERAS)}"
                               f"{where(root, param='camera')}")
        base = None
        if cam is not None:
            c = CAMERAS[cam]
            base = Intrinsics(c["fx"], c["fy"], c["cx"], c["cy"], WIDTH, HEIGHT, c["distortion"])
        sized = dataclasses.replace(opts, width=opts.width or WIDTH, height=opts.height or HEIGHT)
        intr = apply_overrides(base, sized, root, " (pass camera=fr1|fr2|fr3, or fx, fy, cx, cy)")
        undistort = opts.undistort or ("color" if intr.distortion else "none")
        if undistort not in ("color", "none"):
            raise DatasetError(f"undistort must be 'color' or 'none', got {undistort!r}"
                               f"{where(root, param='undistort')}")
        rgb_ts, rgb_names = read_list(root / "rgb.txt", "rgb.txt")
        depth_ts, depth_names = read_list(root / "depth.txt", "depth.txt")
        gt_path = root / (opts.groundtruth or "groundtruth.txt")
        traj = None
        if opts.groundtruth is not None or gt_path.is_file():
            traj = read_tum(require_file(gt_path, "groundtruth"))
        assoc = associate(opts.assoc, rgb_ts, depth_ts, None if traj is None else traj.timestamps,
                          opts.max_dt, opts.frame_rate, opts.offset,
                          names=("rgb", "depth", "groundtruth"), path=root)
        records = []
        for k, (i, j) in enumerate(zip(assoc.rgb, assoc.depth, strict=True)):
            color, depth = root / rgb_names[i], root / depth_names[j]
            for p, prm in ((color, "rgb"), (depth, "depth")):
                if not p.is_file():
                    raise DatasetError(f"listed image file not found{where(p, k, prm)}")
            T = None if traj is None else traj.cam_to_world[assoc.pose[k]]
            records.append(FrameRecord(timestamp=float(rgb_ts[i]), color=color, depth=depth,
                                       cam_to_world=T, source_index=k))
        spec = ImageSpec(depth_scale=opts.depth_scale, depth_size=intr.size, color_size=intr.size,
                         undistort=undistort == "color" and bool(intr.distortion),
                         crop_edge=opts.crop_edge, depth_noise="quadratic")  # Kinect v1 / Xtion
        if undistort == "color" and not intr.distortion:
            log.debug("undistort='color' but the camera has no distortion; nothing to do")
        calib = [root / "rgb.txt", root / "depth.txt"] + ([gt_path] if traj is not None else [])
        self._setup(
            root=root, name=short_name(root.name), records=records, intrinsics=intr, spec=spec,
            options=opts, calibration_files=calib,
            dropped=drops_from_association(assoc.dropped, rgb_names),
            extra={"camera": cam, "undistort": undistort, "assoc": assoc.method, "max_dt": assoc.max_dt,
                   "num_rgb": len(rgb_ts), "num_depth": len(depth_ts),
                   "num_poses": 0 if traj is None else len(traj)},
        )

