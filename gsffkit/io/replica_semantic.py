"""Replica with semantic ground truth: the three layouts of reference/anchors.md 1.3.

=================  ================================================  ========  ==============
layout             files                                             depth     intrinsics
=================  ================================================  ========  ==============
``semantic-nerf``  Sequence_N/rgb/rgb_%d.png, depth/depth_%d.png,    / 1000    640x480, hfov
                   semantic_class/semantic_class_%d.png, traj_w_c.txt          90 deg
``sni``            rgb/rgb_%d.png, depth/depth_%d.png,                / 1000    1200x680, 600
                   semantic_class/semantic_class_%d.png, traj.txt,
                   optional semantic_classes.pkl / num_semantic_class.pkl
``sgs``            frames/frame%06d.jpg, depths/depth%06d.png,        / 6553.5  1200x680, 600
                   semantic_ids/semantic_id%06d.png, traj.txt
=================  ================================================  ========  ==============

The layout is detected from the folder structure (or forced with ``layout=``). A
Semantic-NeRF scene folder with several ``Sequence_N`` folders needs ``sequence=N``.
Trajectory lines are 16 floats (row-major cam_to_world); frame number N uses line N.
Frame numbers sort naturally (rgb_10 after rgb_9). Timestamps: frame number / 30 Hz.

Label mapping (``label_mapping=``), recorded in ``SequenceInfo.label_mapping``:

- ``raw``: ids as stored (default); ids must be < ``num_classes`` (default 101, the Replica
  class count quoted by Semantic-NeRF and SGS-SLAM).
- ``remap_unique``: ``np.unique`` over all label images (read once in the constructor) ->
  contiguous 1..K; 0 stays void. ``num_classes`` = K + 1.
- ``pkl``: a class list/dict in ``semantic_classes.pkl`` (SNI-SLAM). Read with a restricted
  unpickler that refuses every global, so only plain ints, strings, lists, tuples, dicts
  load; a pickle that names any class or function (numpy arrays included) is refused.
  Convert such a file to JSON.
- ``json``: the same map as JSON (``class_map=``, default ``semantic_classes.json``).

A class list maps ``list[i] -> i`` when it contains 0, else ``list[i] -> i + 1`` (0 stays
void); a dict maps raw id -> class id explicitly. Ids missing from the map become 0.
"""

from __future__ import annotations

import io
import logging
import math
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import gsffkit.io.images as images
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
    require_dir,
    require_file,
)
from gsffkit.io.camera import CameraOverrides, apply_overrides
from gsffkit.io.replica import read_matrix_lines
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)

# The constants of this reader, one row per layout (anchors 1.3):
# semantic-nerf: Semantic-NeRF SSR/training/trainer.py set_params_replica (hfov 90, cx=(W-1)/2),
#   depth mm (replica_datasets.py); sni: SNI-SLAM configs/Replica/replica.yaml (png_depth_scale
#   1000, NICE-SLAM intrinsics); sgs: SGS-SLAM configs/data/replica.yaml (= SplaTAM's, 6553.5).
LAYOUTS: dict[str, dict[str, Any]] = {
    "semantic-nerf": dict(width=640, height=480, hfov=90.0, depth_scale=1000.0, traj="traj_w_c.txt",
                          rgb=("rgb", r"rgb_(\d+)\.(?:png|jpg)"), depth=("depth", r"depth_(\d+)\.png"),
                          labels=("semantic_class", r"semantic_class_(\d+)\.png")),
    "sni": dict(width=1200, height=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5, depth_scale=1000.0,
                traj="traj.txt", rgb=("rgb", r"rgb_(\d+)\.(?:png|jpg)"), depth=("depth", r"depth_(\d+)\.png"),
                labels=("semantic_class", r"semantic_class_(\d+)\.png")),
    "sgs": dict(width=1200, height=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5, depth_scale=6553.5,
                traj="traj.txt", rgb=("frames", r"frame_?(\d+)\.(?:jpg|png)"),
                depth=("depths", r"depth_?(\d+)\.png"), labels=("semantic_ids", r"semantic_id_?(\d+)\.png")),
}
NUM_RAW_CLASSES = 101  # Replica raw class ids (Semantic-NeRF comment; SGS-SLAM num_semantic_classes)
FPS = 30.0
MAPPINGS = ("raw", "remap_unique", "pkl", "json")


@dataclass(frozen=True)
class _LayoutAndLabels:
    """The :class:`ReplicaSemanticOptions` fields listed before the camera overrides."""

    layout: str | None = None
    """'semantic-nerf' | 'sni' | 'sgs'; default None = detected from the folders."""
    sequence: str | None = None
    """Semantic-NeRF Sequence_N folder ('1' or 'Sequence_1'); default None = the only one."""
    label_mapping: str = "raw"
    """'raw' | 'remap_unique' | 'pkl' | 'json'; default 'raw' (ids fit GSFF's 128 logits)."""
    class_map: str | None = None
    """pkl/json map path; default None = semantic_classes.{pkl,json} here or in the parent."""
    num_classes: int | None = bounded(None, ge=1)
    """Raw id bound; default None = 101 (Replica) for 'raw', derived for the other mappings."""


@dataclass(frozen=True)
class ReplicaSemanticOptions(CameraOverrides, _LayoutAndLabels):
    """Options of :class:`ReplicaSemanticReader`.

    Camera overrides (:class:`~gsffkit.io.camera.CameraOverrides`) default to the layout's row
    of :data:`LAYOUTS`: 640 x 480 semantic-nerf (fx = fy = W / 2 / tan(hfov / 2), cx = (W - 1) / 2,
    cy = (H - 1) / 2), 1200 x 680 sni/sgs (fx = fy = 600, cx 599.5, cy 339.5).
    """

    hfov: float = bounded(90.0, gt=0, lt=180)
    """Semantic-NeRF horizontal field of view in degrees; default 90 (Semantic-NeRF)."""
    depth_scale: float | None = bounded(None, gt=0)
    """Raw depth units per metre; default None = the layout row (1000 / 1000 / 6553.5)."""
    opengl_poses: bool = False
    """Convert OpenGL-axis (y up, z back) trajectories to OpenCV; default False (stored as OpenCV)."""
    fps: float = bounded(FPS, gt=0)
    """Timestamps are frame number / fps; default 30."""
    crop_edge: int = bounded(0, ge=0)
    """Pixels cropped from each border; default 0."""


# ----------------------------------------------------------------------------- safe class maps


class _PlainUnpickler(pickle.Unpickler):
    """Unpickler that loads only built-in containers and scalars: every global is refused."""

    def find_class(self, module, name):  # noqa: D401
        raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed")


def load_plain_pickle(path: Path) -> Any:
    """Load a pickle holding only ints/floats/strs/lists/tuples/dicts, never code."""
    require_file(path, "class_map")
    try:
        data = path.read_bytes()
        return _PlainUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as exc:
        raise DatasetError(f"refusing to unpickle: {exc} (only plain lists/dicts of ints load; "
                           f"convert the map to JSON){where(path, param='class_map')}") from None
    except Exception as exc:  # malformed data raises many types (EOFError, ValueError, ...)
        raise DatasetError(f"cannot read pickle: {type(exc).__name__}: {exc}{where(path, param='class_map')}") from None


def class_map_lut(obj: Any, path: Path) -> np.ndarray:
    """A class list or {raw: id} dict -> lookup array raw id -> class id (absent -> 0)."""
    pairs: list[tuple[int, int]] = []
    try:
        if isinstance(obj, dict):
            pairs = [(int(k), int(v)) for k, v in obj.items()]
        elif isinstance(obj, (list, tuple)):
            raw = [int(v) for v in obj]
            shift = 0 if 0 in raw else 1
            pairs = [(r, i + shift) for i, r in enumerate(raw)]
        else:
            raise TypeError(type(obj).__name__)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"class map must be a list of ids or a {{raw: id}} dict of ints ({exc})"
                           f"{where(path, param='class_map')}") from None
    if not pairs or any(r < 0 or c < 0 for r, c in pairs):
        raise DatasetError(f"class map is empty or has negative ids{where(path, param='class_map')}")
    lut = np.zeros(max(r for r, _ in pairs) + 1, np.int32)
    for r, c in pairs:
        lut[r] = c
    return lut


# ----------------------------------------------------------------------------- layout detection


def _layout_of(folder: Path) -> str | None:
    if not folder.is_dir():
        return None
    for name, row in LAYOUTS.items():
        dirs = [row["rgb"][0], row["depth"][0], row["labels"][0]]
        if all((folder / d).is_dir() for d in dirs) and (folder / row["traj"]).is_file():
            return name
    return None


def _sequences(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    seqs = [p for p in folder.iterdir() if p.is_dir() and re.fullmatch(r"Sequence_\d+", p.name)]
    return sorted(seqs, key=lambda p: int(p.name.split("_")[1]))


def detect(path: Path) -> bool:
    return _layout_of(path) is not None or any(_layout_of(s) == "semantic-nerf" for s in _sequences(path))


class ReplicaSemanticReader(SequenceReader):
    """Replica semantic folder (Semantic-NeRF / SNI-SLAM / SGS-SLAM) -> frames with labels."""

    dataset = "replica-semantic"

    def __init__(self, path: str | Path, **options):
        root = require_dir(Path(path), "path", "Replica semantic folder")
        opts = parse_options(ReplicaSemanticOptions, options, root)
        if opts.label_mapping not in MAPPINGS:
            raise DatasetError(f"label_mapping must be one of {', '.join(MAPPINGS)}, got "
                               f"{opts.label_mapping!r}{where(root, param='label_mapping')}")
        folder = root
        layout = _layout_of(root)
        if layout is None:
            seqs = [s for s in _sequences(root) if _layout_of(s) == "semantic-nerf"]
            if opts.sequence is not None:
                want = opts.sequence if str(opts.sequence).startswith("Sequence_") else f"Sequence_{opts.sequence}"
                folder = root / want
                if _layout_of(folder) != "semantic-nerf":
                    raise DatasetError(f"{want} is not a Semantic-NeRF sequence (have: "
                                       f"{', '.join(s.name for s in seqs) or 'none'}){where(folder, param='sequence')}")
            elif len(seqs) == 1:
                folder = seqs[0]
            elif seqs:
                raise DatasetError(f"several sequences ({', '.join(s.name for s in seqs)}); pick one with "
                                   f"sequence=N{where(root, param='sequence')}")
            else:
                raise DatasetError("no Replica semantic layout found: looked for rgb/ depth/ semantic_class/ + "
                                   "traj_w_c.txt (Semantic-NeRF) or traj.txt (SNI-SLAM), frames/ depths/ "
                                   f"semantic_ids/ + traj.txt (SGS-SLAM){where(root, param='layout')}")
            layout = "semantic-nerf"
        if opts.layout is not None:
            if opts.layout not in LAYOUTS:
                raise DatasetError(f"layout must be one of {', '.join(LAYOUTS)}, got {opts.layout!r}"
                                   f"{where(root, param='layout')}")
            layout = opts.layout
        row = LAYOUTS[layout]
        rgb = list_numbered(require_dir(folder / row["rgb"][0], "rgb"), row["rgb"][1], "rgb")
        dep = list_numbered(require_dir(folder / row["depth"][0], "depth"), row["depth"][1], "depth")
        lab = list_numbered(require_dir(folder / row["labels"][0], "labels"), row["labels"][1], "labels")
        pairs = pair_numbered(rgb, dep, "colour", "depth", folder / row["depth"][0])
        lab_of = {n: p for n, _, p in pair_numbered([(n, c) for n, c, _ in pairs], lab, "colour", "label",
                                                   folder / row["labels"][0])}

        # intrinsics
        W = opts.width or row["width"]
        H = opts.height or row["height"]
        if layout == "semantic-nerf":
            f = W / 2.0 / math.tan(math.radians(opts.hfov / 2.0))
            base = Intrinsics(f, f, (W - 1) / 2.0, (H - 1) / 2.0, W, H)
        else:
            base = Intrinsics(row["fx"], row["fy"], row["cx"], row["cy"], W, H)
        intr = apply_overrides(base, opts, folder)
        scale = opts.depth_scale if opts.depth_scale is not None else row["depth_scale"]

        # poses
        traj_path = folder / row["traj"]
        need = max(n for n, _, _ in pairs) + 1
        poses = read_matrix_lines(traj_path, need, row["traj"])
        flip = np.diag([1.0, -1.0, -1.0, 1.0])

        # labels
        calib = [traj_path]
        lut, num_classes, map_file = self._label_map(opts, layout, folder, root, [lab_of[n] for n, _, _ in pairs])
        if map_file is not None:
            calib.append(map_file)

        records = []
        for n, c, d in pairs:
            T = poses[n][0]
            if opts.opengl_poses:
                T = T @ flip
            records.append(FrameRecord(timestamp=n / opts.fps, color=c, depth=d, labels=lab_of[n],
                                       cam_to_world=T, source_index=n))
        spec = ImageSpec(depth_scale=scale, depth_size=intr.size, color_size=intr.size, crop_edge=opts.crop_edge,
                         label_lut=lut, num_classes=num_classes, depth_noise="none")  # rendered depth
        name = root.name if folder is root else f"{root.name}_{folder.name}"
        self._setup(root=root, name=name, records=records, intrinsics=intr, spec=spec, options=opts,
                    calibration_files=calib, label_mapping=opts.label_mapping,
                    extra={"layout": layout, "sequence": None if folder is root else folder.name,
                           "class_map": None if map_file is None else str(map_file), "depth_scale": scale,
                           "timestamps": f"frame number / {opts.fps:g} Hz"})

    @staticmethod
    def _label_map(opts: ReplicaSemanticOptions, layout: str, folder: Path, root: Path,
                   label_files: list[Path]) -> tuple[np.ndarray | None, int, Path | None]:
        mode = opts.label_mapping
        if mode == "raw":
            return None, opts.num_classes if opts.num_classes is not None else NUM_RAW_CLASSES, None
        if mode == "remap_unique":
            ids: set[int] = set()
            for k, p in enumerate(label_files):
                ids.update(int(v) for v in np.unique(images.read_labels(p, k)))
            ids.discard(0)
            ordered = sorted(ids)
            lut = np.zeros((ordered[-1] + 1) if ordered else 1, np.int32)
            for i, v in enumerate(ordered, 1):
                lut[v] = i
            log.info("remap_unique: %d classes found in %d label images", len(ordered), len(label_files))
            return lut, len(ordered) + 1, None
        ext = "pkl" if mode == "pkl" else "json"
        if opts.class_map is not None:
            path = require_file(Path(opts.class_map), "class_map")
        else:
            cands = [d / f"semantic_classes.{ext}" for d in dict.fromkeys([folder, root, root.parent])]
            path = next((c for c in cands if c.is_file()), None)
            if path is None:
                raise DatasetError(f"label_mapping='{mode}' needs semantic_classes.{ext} (or class_map=...)"
                                   f"{where(folder, param='class_map')}")
        obj = load_plain_pickle(path) if mode == "pkl" else load_json(path, "class_map")
        lut = class_map_lut(obj, path)
        n = int(lut.max()) + 1
        if opts.num_classes is not None:
            if opts.num_classes < n:
                raise DatasetError(f"num_classes={opts.num_classes} but the class map uses id {n - 1}"
                                   f"{where(path, param='num_classes')}")
            n = opts.num_classes
        return lut, n, path
