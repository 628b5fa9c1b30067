"""A plain folder from your own RGB-D camera.

Layout::

    my_capture/rgb/<stem>.png|.jpg          # colour
    my_capture/depth/<stem>.png|.tif        # uint16 (or float32 TIFF) depth
    my_capture/intrinsics.json | .txt       # {"fx","fy","cx","cy"[,"width","height"]} or a 3x3 matrix
    my_capture/pose/<stem>.txt              # optional: one 4x4 cam_to_world per frame
    my_capture/groundtruth.txt              # optional instead: TUM 'timestamp tx ty tz qx qy qz qw'

- Colour and depth pair by equal file stem, or by sorted order when the stems differ
  (``match='auto'``, the default; force with ``'stem'`` / ``'order'``). The counts must agree.
- Intrinsics come from ``fx= fy= cx= cy=`` options or an intrinsics file (``intrinsics=``,
  default ``intrinsics.json`` / ``intrinsics.txt`` in the folder). Without either, the error
  says which options to pass. The image size is read from the first colour image unless
  given (``width=``, ``height=`` or in the JSON).
- ``depth_scale`` defaults to 1000: most RGB-D cameras (RealSense, Kinect, Azure, OAK) write
  millimetres. Pass 5000 for TUM-style PNGs, 1 for float metres.
- Timestamps: numeric file stems (times ``timestamp_scale``; 1e-9 for nanosecond stems) when
  every stem is a number and they increase, else frame index / ``fps``.
- A TUM pose file is associated by timestamp (nearest within ``max_dt``) when the stems are
  timestamps, else by order (then it needs one pose per frame).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import gsffkit.io.images as images
from gsffkit.config import bounded
from gsffkit.errors import DatasetError, where
from gsffkit.io.associate import nearest
from gsffkit.io.base import (
    FrameRecord,
    ImageSpec,
    SequenceReader,
    load_json,
    natural_key,
    parse_options,
    read_matrix,
    read_pose_file,
    require_dir,
    require_file,
)
from gsffkit.io.camera import LensOverrides, PinholeOverrides, apply_overrides, intrinsics_from_K
from gsffkit.structures import DepthNoise, Intrinsics
from gsffkit.trajectory import read_tum

log = logging.getLogger(__name__)

# The constants of this reader (our choices, documented above).
DEPTH_SCALE = 1000.0  # millimetres: RealSense / Kinect / Azure Kinect default units
FPS = 30.0  # timestamps from the index when the stems are not numbers
COLOR_EXT = (".png", ".jpg", ".jpeg")
DEPTH_EXT = (".png", ".tif", ".tiff")
INTRINSICS_FILES = ("intrinsics.json", "intrinsics.txt")
POSE_FILES = ("groundtruth.txt",)
POSE_DIRS = ("pose", "poses")
_HINT = " (pass --fx ... --fy ... --cx ... --cy ..., or -o intrinsics=<file>)"


@dataclass(frozen=True)
class FolderOptions(LensOverrides):
    """Options of :class:`FolderReader`.

    Camera overrides (:class:`~gsffkit.io.camera.LensOverrides`): fx, fy, cx, cy default to
    the intrinsics file (required one way or the other); width, height to the intrinsics JSON,
    else the first colour image; distortion (recorded, images are not undistorted) to none.
    """

    intrinsics: str | None = None
    """Intrinsics file (3x3 txt or JSON); default None = intrinsics.json/.txt in the folder."""
    depth_scale: float = bounded(DEPTH_SCALE, gt=0)
    """Raw depth units per metre; default 1000 (millimetres; most RGB-D cameras)."""
    invalid_depth: tuple[int, ...] = bounded((), ge=0)
    """Extra raw depth values meaning no measurement (0 always is); default none."""
    rgb_dir: str = "rgb"
    """Colour sub-folder; default 'rgb'."""
    depth_dir: str = "depth"
    """Depth sub-folder; default 'depth'."""
    match: str = "auto"
    """'auto' | 'stem' | 'order' pairing of colour and depth; default 'auto' (stem, else order)."""
    poses: str | None = None
    """TUM file or folder of 4x4 txt; default None = pose/ or groundtruth.txt when present."""
    timestamps: str = "auto"
    """'auto' | 'stem' | 'index'; default 'auto' (numeric increasing stems, else index / fps)."""
    timestamp_scale: float = bounded(1.0, gt=0)
    """Seconds per stem unit; default 1 (1e-9 for nanosecond stems)."""
    fps: float = bounded(FPS, gt=0)
    """Frame rate for index timestamps; default 30."""
    max_dt: float = bounded(0.08, gt=0)
    """TUM pose association window in s; default 0.08 (MonoGS/SplaTAM)."""
    crop_edge: int = bounded(0, ge=0)
    """Pixels cropped from each border; default 0."""
    registered: bool = True
    """Colour is registered to depth (pixel (u, v) of both shows the same point; what RealSense
    ``align`` / Azure Kinect transformation give); default True. False: tracking uses depth
    alone."""
    color_fx: float | None = bounded(None, gt=0)
    """The colour camera's own focal length in px, where colour comes from a second camera
    whose intrinsics differ from depth's (set color_fx, color_fy, color_cx, color_cy together):
    colour is resampled into the depth camera's pixel grid through them (the two cameras
    taken to share a viewpoint: a baseline between them is not undone); default None = none."""
    color_fy: float | None = bounded(None, gt=0)
    """See color_fx."""
    color_cx: float | None = None
    """See color_fx."""
    color_cy: float | None = None
    """See color_fx."""
    depth_noise: DepthNoise = "unknown"
    """How the depth error grows with range: "quadratic" for structured-light and stereo
    cameras (Kinect v1, RealSense D4xx, Structure sensor), "constant", "none" (rendered), or
    "unknown" (default). With "quadratic" tracking weights far depth less; with "none" or
    "constant" mapping and tracking read the rendered depth divided by alpha
    (gsffkit.engine.config.adapt_to_sequence)."""


def _images(folder: Path, exts: tuple[str, ...]) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts]
    return sorted(files, key=lambda p: natural_key(p.name))


def _as_number(stem: str) -> float | None:
    try:
        v = float(stem)
    except ValueError:
        return None
    return v if np.isfinite(v) else None


def read_intrinsics_file(path: Path) -> tuple[dict, str]:
    """A 3x3 (or 4x4) matrix text file or a JSON {fx, fy, cx, cy[, width, height]} -> dict."""
    require_file(path, "intrinsics")
    if path.suffix.lower() == ".json":
        d = load_json(path, "intrinsics")
        if not isinstance(d, dict):
            raise DatasetError(f"intrinsics JSON must be an object with fx, fy, cx, cy{where(path, param='intrinsics')}")
        out = {}
        for k in ("fx", "fy", "cx", "cy", "width", "height"):
            if k in d:
                try:
                    out[k] = int(d[k]) if k in ("width", "height") else float(d[k])
                except (TypeError, ValueError):
                    raise DatasetError(f"intrinsics {k}={d[k]!r} is not a number{where(path, param=k)}") from None
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in out]
        if missing:
            raise DatasetError(f"intrinsics JSON lacks {', '.join(missing)}{where(path, param='intrinsics')}")
        return out, "json"
    K = read_matrix(path, [(3, 3), (4, 4)], None, "intrinsics")
    if abs(K[2, 2] - 1.0) > 1e-6 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise DatasetError(f"not a camera matrix [[fx 0 cx] [0 fy cy] [0 0 1]]{where(path, param='intrinsics')}")
    i = intrinsics_from_K(K, 1, 1)
    return {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}, "matrix"


def detect(path: Path) -> bool:
    return (path.is_dir() and (path / "rgb").is_dir() and (path / "depth").is_dir()
            and not (path / "rgb.txt").exists() and not (path / "semantic_class").exists())


class FolderReader(SequenceReader):
    """A plain rgb/ + depth/ folder -> frames (see the module docstring)."""

    dataset = "folder"

    def __init__(self, path: str | Path, **options):
        root = require_dir(Path(path), "path", "RGB-D folder")
        opts = parse_options(FolderOptions, options, root)
        for name, val, allowed in (("match", opts.match, ("auto", "stem", "order")),
                                   ("timestamps", opts.timestamps, ("auto", "stem", "index"))):
            if val not in allowed:
                raise DatasetError(f"{name} must be one of {', '.join(allowed)}, got {val!r}{where(root, param=name)}")
        rgb_dir = require_dir(root / opts.rgb_dir, "rgb_dir")
        depth_dir = require_dir(root / opts.depth_dir, "depth_dir")
        colors = _images(rgb_dir, COLOR_EXT)
        depths = _images(depth_dir, DEPTH_EXT)
        if not colors:
            raise DatasetError(f"no {'/'.join(COLOR_EXT)} images{where(rgb_dir, param='rgb')}")
        pairs = self._pair(colors, depths, opts.match, root)
        stems = [c.stem for c, _ in pairs]

        # timestamps
        nums = [_as_number(s) for s in stems]
        numeric = all(v is not None for v in nums) and all(b > a for a, b in zip(nums, nums[1:]))
        if opts.timestamps == "stem" and not numeric:
            bad = next((s for s, v in zip(stems, nums) if v is None), stems[0])
            raise DatasetError(f"timestamps='stem' but stem {bad!r} is not an increasing number"
                               f"{where(rgb_dir, param='timestamps')}")
        use_stem = numeric and opts.timestamps != "index"
        ts = (np.array(nums, np.float64) * opts.timestamp_scale if use_stem
              else np.arange(len(pairs), dtype=np.float64) / opts.fps)

        # intrinsics
        calib: list[Path] = []
        file_vals: dict = {}
        ipath = Path(opts.intrinsics) if opts.intrinsics is not None else next(
            (root / n for n in INTRINSICS_FILES if (root / n).is_file()), None)
        if ipath is not None:
            file_vals, _ = read_intrinsics_file(ipath)
            calib.append(ipath)
        pinhole = PinholeOverrides(opts.fx, opts.fy, opts.cx, opts.cy)
        missing = [k for k in ("fx", "fy", "cx", "cy") if getattr(pinhole, k) is None and k not in file_vals]
        if missing:
            raise DatasetError(f"no intrinsics: missing {', '.join(missing)}{_HINT}{where(root, param='intrinsics')}")
        # The size falls back to the first image and the distortion is recorded as given, so
        # only the camera matrix goes through apply_overrides.
        size = [getattr(opts, k) if getattr(opts, k) is not None else file_vals.get(k) for k in ("width", "height")]
        if None in size:
            w, h = images.image_size(pairs[0][0], 0, "rgb")
            size = [size[0] or w, size[1] or h]
        base = Intrinsics(*(file_vals.get(k, 0.0) for k in ("fx", "fy", "cx", "cy")), int(size[0]), int(size[1]),
                          tuple(opts.distortion or ()))
        intr = apply_overrides(base, pinhole, ipath or root)

        # poses
        poses, pose_src = self._poses(opts, root, stems, ts if use_stem else None, calib)
        records = [FrameRecord(timestamp=float(t), color=c, depth=d, cam_to_world=None if poses is None else poses[k],
                               source_index=k) for k, (t, (c, d)) in enumerate(zip(ts, pairs, strict=True))]
        color = [opts.color_fx, opts.color_fy, opts.color_cx, opts.color_cy]
        if any(v is not None for v in color) and None in color:
            missing = [k for k, v in zip(("color_fx", "color_fy", "color_cx", "color_cy"), color) if v is None]
            raise DatasetError(f"colour intrinsics need all four of color_fx, color_fy, color_cx, color_cy "
                               f"(missing {', '.join(missing)}){where(root, param=missing[0])}")
        color_intr = None if color[0] is None else Intrinsics(*(float(v) for v in color), intr.width, intr.height)
        spec = ImageSpec(depth_scale=opts.depth_scale, depth_size=intr.size, color_size=intr.size,
                         crop_edge=opts.crop_edge, depth_invalid=tuple(int(v) for v in opts.invalid_depth),
                         rgb_depth_registered=bool(opts.registered), depth_noise=opts.depth_noise,
                         color_intrinsics=color_intr)
        self._setup(root=root, name=root.name, records=records, intrinsics=intr, spec=spec, options=opts,
                    calibration_files=calib,
                    extra={"intrinsics_file": None if ipath is None else str(ipath), "poses": pose_src,
                           "timestamps": "stem" if use_stem else f"index / {opts.fps:g} Hz"})

    @staticmethod
    def _pair(colors: list[Path], depths: list[Path], match: str, root: Path) -> list[tuple[Path, Path]]:
        cs = {c.stem: c for c in colors}
        ds = {d.stem: d for d in depths}
        same = len(cs) == len(colors) and len(ds) == len(depths) and cs.keys() == ds.keys()
        if match == "stem" or (match == "auto" and same):
            if not same:
                miss = next((s for s in cs if s not in ds), None)
                if miss is not None:
                    raise DatasetError(f"colour '{cs[miss].name}' has no depth image with stem '{miss}'"
                                       f"{where(root, colors.index(cs[miss]), 'depth')}")
                extra = next(s for s in ds if s not in cs)
                raise DatasetError(f"depth '{ds[extra].name}' has no colour image with stem '{extra}'"
                                   f"{where(root, param='rgb')}")
            return [(cs[c.stem], ds[c.stem]) for c in colors]
        if len(colors) != len(depths):
            raise DatasetError(f"{len(colors)} colour images but {len(depths)} depth images"
                               f"{where(root, param='depth')}")
        log.info("%s: colour and depth stems differ; pairing %d images by sorted order", root.name, len(colors))
        return list(zip(colors, depths, strict=True))

    @staticmethod
    def _poses(opts: FolderOptions, root: Path, stems: list[str], ts: np.ndarray | None,
               calib: list[Path]) -> tuple[list[np.ndarray] | None, str | None]:
        src = Path(opts.poses) if opts.poses is not None else None
        if src is not None and not src.is_absolute():
            src = root / src
        if src is None:
            src = next((root / d for d in POSE_DIRS if (root / d).is_dir()), None) or next(
                (root / f for f in POSE_FILES if (root / f).is_file()), None)
            if src is None:
                return None, None
        if src.is_dir():
            files = {p.stem: p for p in src.iterdir() if p.is_file() and p.suffix == ".txt"}
            if set(stems) <= files.keys():
                chosen = [files[s] for s in stems]
            elif len(files) == len(stems):
                chosen = sorted(files.values(), key=lambda p: natural_key(p.name))
            else:
                raise DatasetError(f"{len(files)} pose files for {len(stems)} frames{where(src, param='poses')}")
            calib += chosen
            return [read_pose_file(p, k)[0] for k, p in enumerate(chosen)], str(src)
        traj = read_tum(require_file(src, "poses"))
        calib.append(src)
        if ts is not None:
            k, dt = nearest(traj.timestamps, ts)
            bad = np.flatnonzero(dt >= opts.max_dt)
            if bad.size:
                raise DatasetError(f"no pose within max_dt={opts.max_dt:g} s of frame stamp {ts[bad[0]]:.6f}"
                                   f"{where(src, int(bad[0]), 'max_dt')}")
            return [traj.cam_to_world[j] for j in k], str(src)
        if len(traj) != len(stems):
            raise DatasetError(f"{len(traj)} poses for {len(stems)} frames (stems are not timestamps, so poses "
                               f"pair by order){where(src, param='poses')}")
        return list(traj.cam_to_world), str(src)

