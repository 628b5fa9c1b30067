"""ScanNet reader for the SensReader export (reference/anchors.md 1.4).

Layout::

    scans/scene0000_00/color/0.jpg      # 1296x968
    scans/scene0000_00/depth/0.png      # uint16 mm, 640x480
    scans/scene0000_00/pose/0.txt       # 4x4 cam_to_world (may hold inf/NaN)
    scans/scene0000_00/intrinsic/intrinsic_color.txt (+ intrinsic_depth.txt)   # 4x4
    scans/scene0000_00/label-filt/0.png # optional raw ScanNet ids, colour resolution
    scans/scannetv2-labels.combined.tsv # optional, here or in the scene folder

- Colour is resized to the depth resolution (INTER_LINEAR) with the colour intrinsics
  scaled (SplaTAM's choice, ``intrinsics='color'``); ``intrinsics='depth'`` uses
  ``intrinsic_depth.txt`` instead (Gaussian-SLAM/NICE-SLAM). Labels resize with
  INTER_NEAREST.
- ``crop_edge`` (default 0; Gaussian-SLAM uses 12) crops every image and shifts cx, cy.
- ``label-filt/<i>.png`` ids map to NYU40 through ``scannetv2-labels.combined.tsv``
  (column ``id`` -> ``nyu40id``; ids absent from the tsv -> 0). Without the tsv the raw
  ids are kept (``labels='raw'``) and a warning is logged.
- Frames whose pose has inf/NaN stay frames, flagged: ``pose_valid`` False, no pose,
  counted in ``SequenceInfo.num_invalid_poses``. A finite non-rigid pose is an error.
- No timestamps in the export: frame number / 30 Hz.
"""

from __future__ import annotations

import csv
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
    pair_numbered,
    parse_options,
    read_matrix,
    read_pose_file,
    require_dir,
    require_file,
)
from gsffkit.io.camera import PinholeOverrides, apply_overrides, intrinsics_from_K

log = logging.getLogger(__name__)

# The constants of this reader (anchors 1.4: ScanNet SensReader, SplaTAM configs/data/scannet.yaml).
COLOR_SIZE = (1296, 968)  # SensReader colour export
DEPTH_SIZE = (640, 480)  # SensReader depth export
DEPTH_SCALE = 1000.0  # millimetres (SplaTAM, SGS-SLAM, Gaussian-SLAM)
FPS = 30.0  # ScanNet capture rate, for timestamps
TSV_NAME = "scannetv2-labels.combined.tsv"
NUM_NYU40 = 41  # ids 0 (void) .. 40


@dataclass(frozen=True)
class _IntrinsicsFile:
    """The :class:`ScanNetOptions` field listed before the camera overrides."""

    intrinsics: str = "color"
    """'color' (scaled intrinsic_color, SplaTAM) | 'depth' (intrinsic_depth, Gaussian-SLAM)."""


@dataclass(frozen=True)
class ScanNetOptions(PinholeOverrides, _IntrinsicsFile):
    """Options of :class:`ScanNetReader`.

    Camera overrides (:class:`~gsffkit.io.camera.PinholeOverrides`) are at the output (depth)
    resolution and default to intrinsic/*.txt; the image sizes are the fields below.
    """

    color_width: int = bounded(COLOR_SIZE[0], ge=1)
    """Colour image width; default 1296 (SensReader)."""
    color_height: int = bounded(COLOR_SIZE[1], ge=1)
    """Colour image height; default 968 (SensReader)."""
    width: int = bounded(DEPTH_SIZE[0], ge=1)
    """Depth (= output) width; default 640 (SensReader)."""
    height: int = bounded(DEPTH_SIZE[1], ge=1)
    """Depth (= output) height; default 480 (SensReader)."""
    depth_scale: float = bounded(DEPTH_SCALE, gt=0)
    """Raw depth units per metre; default 1000 (SplaTAM/SGS-SLAM/Gaussian-SLAM)."""
    crop_edge: int = bounded(0, ge=0)
    """Pixels cropped from each border; default 0 (SplaTAM; Gaussian-SLAM uses 12)."""
    labels: str = "auto"
    """'auto' (nyu40 with the tsv, else raw), 'nyu40', 'raw' or 'none'; default 'auto'."""
    label_tsv: str | None = None
    """Path of scannetv2-labels.combined.tsv; default None = scene folder or its parent."""
    num_classes: int | None = bounded(None, ge=0)
    """Raw-label id bound; default None = 41 for nyu40, 0 (unchecked) for raw."""
    fps: float = bounded(FPS, gt=0)
    """Timestamps are frame number / fps; default 30."""


def read_label_tsv(path: Path) -> tuple[np.ndarray, list[str]]:
    """scannetv2-labels.combined.tsv -> (lookup raw id -> NYU40 id, NYU40 class names 0..40)."""
    require_file(path, "label_tsv")
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"cannot read label tsv: {exc}{where(path, param='label_tsv')}") from None
    if not rows or "id" not in rows[0] or "nyu40id" not in rows[0]:
        raise DatasetError(f"label tsv lacks the 'id' / 'nyu40id' columns{where(path, param='label_tsv')}")
    pairs = []
    names = ["void"] + [""] * (NUM_NYU40 - 1)
    for k, row in enumerate(rows, 2):
        try:
            raw, nyu = int(row["id"]), int(row["nyu40id"] or 0)
        except (TypeError, ValueError):
            raise DatasetError(f"non-integer id/nyu40id{where(path, param=f'line {k}')}") from None
        if not 0 <= nyu < NUM_NYU40 or raw < 0:
            raise DatasetError(f"nyu40id {nyu} out of 0..40{where(path, param=f'line {k}')}")
        pairs.append((raw, nyu))
        cls = (row.get("nyu40class") or "").strip()
        if nyu and cls and not names[nyu]:
            names[nyu] = cls
    lut = np.zeros(max(r for r, _ in pairs) + 1, np.int32)
    for raw, nyu in pairs:
        lut[raw] = nyu
    return lut, names


def detect(path: Path) -> bool:
    return (path.is_dir() and (path / "color").is_dir() and (path / "depth").is_dir()
            and (path / "intrinsic").is_dir())


class ScanNetReader(SequenceReader):
    """ScanNet SensReader export folder -> frames (see the module docstring)."""

    dataset = "scannet"

    def __init__(self, path: str | Path, **options):
        root = require_dir(Path(path), "path", "ScanNet scene folder")
        opts = parse_options(ScanNetOptions, options, root)
        if opts.intrinsics not in ("color", "depth"):
            raise DatasetError(f"intrinsics must be 'color' or 'depth', got {opts.intrinsics!r}"
                               f"{where(root, param='intrinsics')}")
        if opts.labels not in ("auto", "nyu40", "raw", "none"):
            raise DatasetError(f"labels must be auto|nyu40|raw|none, got {opts.labels!r}"
                               f"{where(root, param='labels')}")
        colors = list_numbered(require_dir(root / "color", "color"), r"(\d+)\.jpg", "rgb")
        depths = list_numbered(require_dir(root / "depth", "depth"), r"(\d+)\.png", "depth")
        pairs = pair_numbered(colors, depths, "colour", "depth", root / "depth")
        poses = list_numbered(root / "pose", r"(\d+)\.txt", "pose", required=False)
        pose_of = {}
        if poses:
            pose_of = {n: p for n, _, p in pair_numbered([(n, c) for n, c, _ in pairs], poses,
                                                         "colour", "pose", root / "pose")}
        calib = []
        W, H = opts.width, opts.height
        if opts.intrinsics == "color":
            f = root / "intrinsic" / "intrinsic_color.txt"
            K = read_matrix(f, [(4, 4), (3, 3)], None, "intrinsic_color")
            base = intrinsics_from_K(K, opts.color_width, opts.color_height).resized(W, H)
        else:
            f = root / "intrinsic" / "intrinsic_depth.txt"
            K = read_matrix(f, [(4, 4), (3, 3)], None, "intrinsic_depth")
            base = intrinsics_from_K(K, W, H)
        calib.append(f)
        intr = apply_overrides(base, opts, f)

        # labels
        label_dir = root / "label-filt"
        mode = opts.labels
        lut, names, tsv = None, (), None
        label_of = {}
        if mode != "none" and label_dir.is_dir():
            labs = list_numbered(label_dir, r"(\d+)\.png", "labels")
            label_of = {n: p for n, _, p in pair_numbered([(n, c) for n, c, _ in pairs], labs,
                                                          "colour", "label", label_dir)}
            if opts.label_tsv is not None:
                tsv = require_file(Path(opts.label_tsv), "label_tsv")
            else:
                tsv = next((c for c in (root / TSV_NAME, root.parent / TSV_NAME) if c.is_file()), None)
            if mode == "nyu40" and tsv is None:
                raise DatasetError(f"labels='nyu40' needs {TSV_NAME} (pass label_tsv=...)"
                                   f"{where(root, param='label_tsv')}")
            if mode in ("auto", "nyu40") and tsv is not None:
                lut, names = read_label_tsv(tsv)
                mode = "nyu40"
                calib.append(tsv)
            else:
                if mode == "auto":
                    log.warning("%s: no %s next to the scene; labels kept as raw ScanNet ids",
                                root.name, TSV_NAME)
                mode = "raw"
        elif mode == "nyu40":
            raise DatasetError(f"labels='nyu40' but there is no label-filt folder{where(label_dir, param='labels')}")
        num_classes = 0
        if label_of:
            num_classes = opts.num_classes if opts.num_classes is not None else (NUM_NYU40 if mode == "nyu40" else 0)

        records = []
        for n, c, d in pairs:
            T, ok = (None, True)
            if pose_of:
                T, ok = read_pose_file(pose_of[n], n, allow_invalid=True)
                calib.append(pose_of[n])
            records.append(FrameRecord(timestamp=n / opts.fps, color=c, depth=d, labels=label_of.get(n),
                                       cam_to_world=T, pose_valid=ok, source_index=n))
        spec = ImageSpec(depth_scale=opts.depth_scale, depth_size=(W, H),
                         color_size=(opts.color_width, opts.color_height),
                         resize_color=(opts.color_width, opts.color_height) != (W, H),
                         crop_edge=opts.crop_edge, label_lut=lut, num_classes=num_classes,
                         depth_noise="quadratic")  # Structure sensor (structured light)
        self._setup(root=root, name=root.name, records=records, intrinsics=intr, spec=spec, options=opts,
                    calibration_files=calib, label_mapping=mode if label_of else "", class_names=names,
                    extra={"intrinsics_file": str(f), "label_tsv": None if tsv is None else str(tsv),
                           "timestamps": f"frame number / {opts.fps:g} Hz"})
