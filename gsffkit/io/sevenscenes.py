"""Microsoft 7-Scenes reader: the original layout and the 3DMatch / tsdf-fusion flat layout.

Layouts::

    redkitchen/seq-01/frame-000000.color.png  .depth.png  .pose.txt   # original
    redkitchen/frame-000000.color.jpg  .depth.png  .pose.txt          # 3DMatch / tsdf-fusion
    redkitchen/camera-intrinsics.txt                                  # flat layout, 3x3

- Given a scene folder with several ``seq-XX`` folders, pick one with ``seq='seq-01'``
  (or ``seq=1``); with exactly one it is used.
- Depth is uint16 millimetres; 0 and 65535 both mean "no measurement" (65535 is the
  original 7-Scenes invalid marker and also appears in the tsdf-fusion frames).
- Intrinsics: ``camera-intrinsics.txt`` (in the folder or the scene folder above it) when
  present, else :data:`CAMERA` (Microsoft's page: fx = fy = 585, cx 320, cy 240). These are
  the depth camera's. Colour comes from the Kinect's second camera, which has a shorter focal
  length and an offset principal point (:data:`COLOR_CAMERA`), and the anchors use it as if it
  were the depth camera: its pixels then span a view about 10 % wider than depth's, and a
  colour loss reads a rotation of the camera as about 9 % smaller than depth does. With
  ``register_color=true`` colour is resampled into the depth camera's pixel grid; the
  cameras' baseline (about 2.5 cm) is not undone. Either way the sequence is
  ``rgb_depth_registered=False`` (the engine tracks on depth alone).
- ``frame-N.pose.txt`` is a 4x4 cam_to_world; without any pose files frames have no pose.
- No timestamps: frame number / 30 Hz (the Kinect rate).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

from gsffkit.config import bounded
from gsffkit.errors import DatasetError, where
from gsffkit.io.base import (
    FrameRecord,
    ImageSpec,
    SequenceReader,
    list_numbered,
    pair_numbered,
    parse_options,
    read_matrix,
    read_pose_file,
    require_dir,
    require_file,
)
from gsffkit.io.camera import CameraOverrides, apply_overrides, intrinsics_from_K
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)

# The constants of this reader (Microsoft 7-Scenes page; the shared data notes, SOURCES.md).
CAMERA = dict(fx=585.0, fy=585.0, cx=320.0, cy=240.0, width=640, height=480)
DEPTH_SCALE = 1000.0  # millimetres
INVALID_DEPTH = (0, 65535)  # 65535 = 7-Scenes "no depth"
FPS = 30.0  # Kinect v1 frame rate, for timestamps
COLOR_CAMERA = dict(fx=531.0, fy=531.0, cx=311.0, cy=238.5)
"""The colour camera at 640 x 480 (ours: fitted on redkitchen frames 0-599 by matching colour
edges to depth edges through a zoom and a shift, two sets of six frames: fx 528 / 534, cx 310
/ 311, cy 238 / 238.5; on twelve other frames the registered colour's best further zoom is 1.00
and shift under 1 px. Read as if taken by the 585 px depth camera, every angle in the colour
image comes out 0.91x too small. Relocalisation work on 7-Scenes uses 525 for colour.)"""

_COLOR = r"frame-(\d+)\.color\.(?:png|jpg)"
_DEPTH = r"frame-(\d+)\.depth\.png"
_POSE = r"frame-(\d+)\.pose\.txt"


@dataclass(frozen=True)
class _Sequence:
    """The :class:`SevenScenesOptions` field listed before the camera overrides."""

    seq: str | None = None
    """Sequence folder in a scene folder ('seq-01' or '1'); default None = the only one."""


@dataclass(frozen=True)
class SevenScenesOptions(CameraOverrides, _Sequence):
    """Options of :class:`SevenScenesReader`.

    Camera overrides (:class:`~gsffkit.io.camera.CameraOverrides`): fx, fy, cx, cy default to
    camera-intrinsics.txt, else :data:`CAMERA` (Microsoft: 585, 585, 320, 240); width and height
    to 640 x 480 (Kinect v1).
    """

    intrinsics: str | None = None
    """A 3x3 intrinsics file; default None = camera-intrinsics.txt when present."""
    depth_scale: float = bounded(DEPTH_SCALE, gt=0)
    """Raw depth units per metre; default 1000 (millimetres, Microsoft)."""
    invalid_depth: tuple[int, ...] = bounded(INVALID_DEPTH, ge=0)
    """Raw depth values meaning no measurement; default (0, 65535) (Microsoft)."""
    fps: float = bounded(FPS, gt=0)
    """Timestamps are frame number / fps; default 30 (Kinect v1)."""
    crop_edge: int = bounded(0, ge=0)
    """Pixels cropped from each border; default 0."""
    register_color: bool = False
    """Resample colour into the depth camera's pixel grid through the colour camera's
    intrinsics (color_fx .. color_cy). Default False: the files' pixels, as the anchors read
    them. True gives a map whose colour lines up with its geometry (redkitchen 0-299: PSNR
    18.8 -> 20.5 dB, SSIM 0.60 -> 0.68, depth L1 6.4 -> 4.1 cm) and a trajectory that turns
    as far as the camera did (rotation scale 0.92 -> 0.96), but its ATE is better on one
    redkitchen window and worse on the other (benchmarks/results/tracking_ablation.md), so it
    is not the default."""
    color_fx: float = bounded(COLOR_CAMERA["fx"], gt=0)
    """Colour camera focal length in px at 640 x 480; default :data:`COLOR_CAMERA` (ours)."""
    color_fy: float = bounded(COLOR_CAMERA["fy"], gt=0)
    """Colour camera focal length in px at 640 x 480; default :data:`COLOR_CAMERA` (ours)."""
    color_cx: float = COLOR_CAMERA["cx"]
    """Colour camera principal point in px at 640 x 480; default :data:`COLOR_CAMERA` (ours)."""
    color_cy: float = COLOR_CAMERA["cy"]
    """Colour camera principal point in px at 640 x 480; default :data:`COLOR_CAMERA` (ours)."""


def _has_frames(folder: Path) -> bool:
    pat = re.compile(_COLOR)
    return folder.is_dir() and any(pat.fullmatch(p.name) for p in folder.iterdir())


def _seq_dirs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and re.fullmatch(r"seq-\d+", p.name)) \
        if folder.is_dir() else []


def detect(path: Path) -> bool:
    return path.is_dir() and (_has_frames(path) or any(_has_frames(s) for s in _seq_dirs(path)))


class SevenScenesReader(SequenceReader):
    """7-Scenes sequence (or scene) folder -> frames (see the module docstring)."""

    dataset = "7scenes"

    def __init__(self, path: str | Path, **options):
        root = require_dir(Path(path), "path", "7-Scenes folder")
        opts = parse_options(SevenScenesOptions, options, root)
        scene = root
        folder = root
        if not _has_frames(root):
            seqs = _seq_dirs(root)
            if opts.seq is not None:
                want = opts.seq if str(opts.seq).startswith("seq-") else f"seq-{int(opts.seq):02d}"
                folder = root / want
                if not _has_frames(folder):
                    raise DatasetError(f"no 7-Scenes frames in {want} (have: "
                                       f"{', '.join(s.name for s in seqs) or 'none'}){where(folder, param='seq')}")
            elif len(seqs) == 1 and _has_frames(seqs[0]):
                folder = seqs[0]
            elif seqs:
                raise DatasetError(f"several sequences ({', '.join(s.name for s in seqs)}); pick one with "
                                   f"seq=seq-XX{where(root, param='seq')}")
            else:
                raise DatasetError(f"no frame-XXXXXX.color.png/.jpg files and no seq-XX folders"
                                   f"{where(root, param='path')}")
        elif root.name.startswith("seq-"):
            scene = root.parent
        colors = list_numbered(folder, _COLOR, "rgb")
        depths = list_numbered(folder, _DEPTH, "depth")
        pairs = pair_numbered(colors, depths, "colour", "depth", folder)
        poses = list_numbered(folder, _POSE, "pose", required=False)
        calib = []
        intr_file = None
        if opts.intrinsics is not None:
            intr_file = require_file(Path(opts.intrinsics), "intrinsics")
        else:
            for cand in (folder / "camera-intrinsics.txt", scene / "camera-intrinsics.txt"):
                if cand.is_file():
                    intr_file = cand
                    break
        w = opts.width or CAMERA["width"]
        h = opts.height or CAMERA["height"]
        if intr_file is not None:
            K = read_matrix(intr_file, [(3, 3), (4, 4)], None, "intrinsics")
            base = intrinsics_from_K(K, w, h)
            calib.append(intr_file)
        else:
            base = Intrinsics(CAMERA["fx"], CAMERA["fy"], CAMERA["cx"], CAMERA["cy"], w, h)
        intr = apply_overrides(base, opts, intr_file or folder)
        pose_of = {}
        if poses:
            pose_pairs = pair_numbered([(n, c) for n, c, _ in pairs], poses, "colour", "pose", folder)
            pose_of = {n: p for n, _, p in pose_pairs}
        records = []
        for n, c, d in pairs:
            T = None
            if pose_of:
                T, _ = read_pose_file(pose_of[n], n)
                calib.append(pose_of[n])
            records.append(FrameRecord(timestamp=n / opts.fps, color=c, depth=d, cam_to_world=T,
                                       source_index=n))
        color_intr = None
        if opts.register_color:
            color_intr = Intrinsics(opts.color_fx, opts.color_fy, opts.color_cx, opts.color_cy, CAMERA["width"],
                                    CAMERA["height"]).resized(intr.width, intr.height)
        spec = ImageSpec(depth_scale=opts.depth_scale, depth_size=intr.size, color_size=intr.size,
                         color_intrinsics=color_intr,
                         crop_edge=opts.crop_edge, depth_invalid=tuple(int(v) for v in opts.invalid_depth),
                         rgb_depth_registered=False,  # two Kinect cameras, no registration
                         depth_noise="quadratic")  # Kinect v1 structured light
        name = f"{root.name}_{folder.name}" if folder is not root else (
            f"{scene.name}_{root.name}" if scene is not root else root.name)
        layout = "3dmatch" if intr_file is not None and intr_file.parent == folder else "original"
        self._setup(root=root, name=name, records=records, intrinsics=intr, spec=spec, options=opts,
                    calibration_files=calib,
                    extra={"layout": layout, "sequence": folder.name if folder is not root else None,
                           "intrinsics_file": None if intr_file is None else str(intr_file),
                           "timestamps": f"frame number / {opts.fps:g} Hz",
                           "color_intrinsics": None if color_intr is None else
                           [color_intr.fx, color_intr.fy, color_intr.cx, color_intr.cy]})
