"""The one place dataset readers validate their input and turn files into frames.

A format module (tum.py, replica.py, ...) only lists files, reads calibration and builds
:class:`FrameRecord` rows; :class:`SequenceReader` does the rest:

- eager, cheap checks in the constructor (folders and files exist, counts agree, poses are
  finite and rigid, intrinsics are sane), so an error surfaces before any store is written;
- lazy image decoding in ``__getitem__`` (:mod:`gsffkit.io.images`), where a bad image
  raises :class:`~gsffkit.errors.DatasetError` naming path, frame and parameter;
- one image pipeline for every format: colour/depth size checks, optional colour resize to
  the depth resolution (ScanNet), colour-only undistortion (TUM fr1/fr2), a border crop,
  label id mapping.

Every error message is one line that names path, frame and parameter.
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

import gsffkit.io.images as images
from gsffkit.config import FieldError, from_dict, to_dict
from gsffkit.errors import ConfigError, DatasetError, where
from gsffkit.structures import DepthNoise, DroppedFrame, Frame, Intrinsics, SequenceInfo
from gsffkit.trajectory import check_pose

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class FrameRecord:
    """One frame as a reader found it on disk (nothing decoded yet)."""

    timestamp: float
    color: Path
    depth: Path
    labels: Path | None = None
    cam_to_world: np.ndarray | None = None  # float64 4x4, None without GT or when invalid
    pose_valid: bool = True
    source_index: int = -1  # index in the dataset's own numbering (for messages), -1 = position


@dataclass(frozen=True)
class ImageSpec:
    """How every frame of one reader is decoded (fixed at construction)."""

    depth_scale: float  # raw depth units per metre
    depth_size: tuple[int, int]  # (W, H) the depth images must have
    color_size: tuple[int, int]  # (W, H) the colour images must have
    resize_color: bool = False  # resize colour to depth_size (INTER_LINEAR); ScanNet
    undistort: bool = False  # remap colour (never depth) with the intrinsics' distortion
    crop_edge: int = 0  # pixels removed from each border of every image
    depth_invalid: tuple[int, ...] = ()  # raw depth values meaning "no measurement"
    label_lut: np.ndarray | None = None  # raw id -> class id (ids past the end -> 0)
    num_classes: int = 0  # > 0: mapped ids must be < num_classes
    rgb_depth_registered: bool = True  # False: colour comes from a second camera not registered to depth
    # the colour camera's own intrinsics (at color_size) where they differ from depth's: colour
    # is resampled into the depth camera's pixel grid (images.registration_maps); 7-Scenes
    color_intrinsics: Intrinsics | None = None
    depth_noise: DepthNoise = "unknown"  # the sensor's depth-noise kind


# ----------------------------------------------------------------------------- helpers

_NUM = re.compile(r"(\d+)")


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically (rgb_9 < rgb_10)."""
    return [int(t) if t.isdigit() else t.lower() for t in _NUM.split(name)]


def require_dir(path: Path, param: str, what: str = "folder") -> Path:
    path = Path(path)
    if not path.is_dir():
        if path.exists():
            raise DatasetError(f"expected a {what}, found a file{where(path, param=param)}")
        raise DatasetError(f"{what} not found{where(path, param=param)}")
    return path


def require_file(path: Path, param: str, what: str = "file") -> Path:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} not found{where(path, param=param)}")
    return path


def list_numbered(folder: Path, regex: str, param: str, required: bool = True) -> list[tuple[int, Path]]:
    """Files in ``folder`` whose name fully matches ``regex`` (one group: the frame number),
    as (number, path) sorted by number. Duplicate numbers are an error."""
    pat = re.compile(regex)
    out = []
    if folder.is_dir():
        for p in folder.iterdir():
            m = pat.fullmatch(p.name)
            if m and p.is_file():
                out.append((int(m.group(1)), p))
    out.sort(key=lambda x: (x[0], natural_key(x[1].name)))
    nums = [n for n, _ in out]
    if len(set(nums)) != len(nums):
        dup = next(n for n, c in Counter(nums).items() if c > 1)
        raise DatasetError(f"two files for frame number {dup}{where(folder, dup, param)}")
    if required and not out:
        raise DatasetError(f"no files matching '{regex}'{where(folder, param=param)}")
    return out


def pair_numbered(a: list[tuple[int, Path]], b: list[tuple[int, Path]], name_a: str, name_b: str,
                  folder: Path) -> list[tuple[int, Path, Path]]:
    """Strict pairing of two numbered file lists: same count and the same frame numbers."""
    if len(a) != len(b):
        raise DatasetError(f"{len(a)} {name_a} files but {len(b)} {name_b} files"
                           f"{where(folder, param=name_b)}")
    out = []
    for (na, pa), (nb, pb) in zip(a, b, strict=True):
        if na != nb:
            raise DatasetError(f"{name_a} frame {na} has no {name_b} file (next {name_b} is frame {nb})"
                               f"{where(pb.parent, na, name_b)}")
        out.append((na, pa, pb))
    return out


def read_matrix(path: Path, shape: tuple[int, ...] | Sequence[tuple[int, ...]], frame: int | None,
                param: str) -> np.ndarray:
    """A whitespace/comma separated text matrix (``np.savetxt`` style) of one of ``shape``."""
    require_file(path, param)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read matrix file: {exc}{where(path, frame, param)}") from None
    rows = [ln.replace(",", " ").split() for ln in text.splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]
    try:
        vals = np.array([float(v) for r in rows for v in r], np.float64)
    except ValueError:
        raise DatasetError(f"non-numeric value in matrix file{where(path, frame, param)}") from None
    shapes = [shape] if isinstance(shape[0], int) else list(shape)
    for s in shapes:
        if vals.size == int(np.prod(s)):
            return vals.reshape(s)
    want = " or ".join("x".join(map(str, s)) for s in shapes)
    raise DatasetError(f"expected a {want} matrix, found {vals.size} numbers{where(path, frame, param)}")


def pose_or_invalid(T: np.ndarray, path: Path, frame: int, allow_invalid: bool) -> tuple[np.ndarray | None, bool]:
    """Validate a cam_to_world: non-finite -> (None, False) if ``allow_invalid`` else error;
    finite but not rigid -> always an error."""
    T = np.asarray(T, np.float64)
    if not np.all(np.isfinite(T)):
        if allow_invalid:
            return None, False
        raise DatasetError(f"pose has NaN/inf{where(path, frame, 'pose')}")
    return check_pose(T, path, frame), True


def read_pose_file(path: Path, frame: int, allow_invalid: bool = False) -> tuple[np.ndarray | None, bool]:
    """One 4x4 cam_to_world text file (ScanNet, 7-Scenes, folder)."""
    return pose_or_invalid(read_matrix(path, (4, 4), frame, "pose"), path, frame, allow_invalid)


def parse_options(cls, options: dict[str, Any], path) -> Any:
    """Reader options (keyword arguments / CLI ``--set``) -> the reader's frozen dataclass."""
    try:
        return from_dict(cls, dict(options))
    except FieldError as exc:  # a value out of range: it names its own key
        raise exc.within(path=path) from None
    except ConfigError as exc:
        raise ConfigError(f"{exc}{where(path, param='options')}") from None


def load_json(path: Path, param: str) -> Any:
    require_file(path, param)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"invalid JSON: {exc}{where(path, param=param)}") from None


# ----------------------------------------------------------------------------- the reader


class SequenceReader:
    """Random-access frames of one dataset sequence (implements ``FrameSource``).

    Subclasses list their files and call :meth:`_setup` at the end of ``__init__``.
    """

    dataset: str = ""

    def _setup(self, *, root: Path, name: str, records: list[FrameRecord], intrinsics: Intrinsics,
               spec: ImageSpec, options: Any, extra: dict[str, Any] | None = None,
               dropped: Sequence[DroppedFrame] = (), calibration_files: Sequence[Path] = (),
               label_mapping: str = "", class_names: Sequence[str] = ()) -> None:
        if not records:
            raise DatasetError(f"no frames found{where(root)}")
        self.root = Path(root)
        self._records = list(records)
        self._spec = spec
        self._native = intrinsics  # at depth resolution, before undistortion and crop
        out = intrinsics.undistorted() if spec.undistort else intrinsics
        if spec.crop_edge:
            if 2 * spec.crop_edge >= min(out.width, out.height):
                raise DatasetError(f"crop_edge={spec.crop_edge} leaves no image of "
                                   f"{out.width}x{out.height}{where(root, param='crop_edge')}")
            out = out.cropped(spec.crop_edge)
        self._out_intrinsics = out
        self._maps = None
        self._register = None
        self._calibration_files = [Path(p) for p in calibration_files]
        n_invalid = sum(1 for r in self._records if not r.pose_valid)
        has_pose = any(r.cam_to_world is not None for r in self._records)
        has_labels = any(r.labels is not None for r in self._records)
        if has_labels and any(r.labels is None for r in self._records):
            missing = next(i for i, r in enumerate(self._records) if r.labels is None)
            raise DatasetError(f"some frames have labels and some do not{where(root, missing, 'labels')}")
        info_extra = {"options": to_dict(options)} if options is not None else {}
        info_extra.update(extra or {})
        if dropped:
            why = Counter(d.reason for d in dropped)
            log.info("%s: dropped %d source frames: %s", name, len(dropped),
                     "; ".join(f"{c} x {r}" for r, c in why.most_common()))
        if n_invalid:
            log.warning("%s: %d frames have invalid (inf/NaN) poses; kept as frames without pose",
                        name, n_invalid)
        self.info = SequenceInfo(
            dataset=self.dataset, name=name, num_frames=len(self._records), intrinsics=out,
            has_pose=has_pose, has_labels=has_labels, depth_scale=float(spec.depth_scale),
            source_path=str(self.root), num_classes=int(spec.num_classes) if has_labels else 0,
            class_names=tuple(class_names) if has_labels else (),
            label_mapping=label_mapping if has_labels else "", num_invalid_poses=n_invalid,
            dropped=tuple(dropped), extra=info_extra, rgb_depth_registered=spec.rgb_depth_registered,
            depth_noise=spec.depth_noise,
        )

    # -- FrameSource

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> Frame:
        n = len(self._records)
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for {n} frames")
        return self._load(int(index))

    # -- extras

    @property
    def records(self) -> tuple[FrameRecord, ...]:
        return tuple(self._records)

    def files(self) -> list[Path]:
        """Every file this reader reads (for the source fingerprint)."""
        out = list(self._calibration_files)
        for r in self._records:
            out += [r.color, r.depth] + ([r.labels] if r.labels is not None else [])
        return out

    def relative_name(self, path: Path) -> str:
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return Path(path).as_posix()

    # -- decoding

    def _load(self, i: int) -> Frame:
        r = self._records[i]
        s = self._spec
        fi = i if r.source_index < 0 else r.source_index
        rgb = images.color_u8(r.color, fi, "rgb")
        raw = images.depth_raw(r.depth, fi, "depth")
        dw, dh = s.depth_size
        if raw.shape != (dh, dw):
            raise DatasetError(f"depth is {raw.shape[1]}x{raw.shape[0]} but the intrinsics are for "
                               f"{dw}x{dh}{where(r.depth, fi, 'depth')}")
        cw, ch = s.color_size
        if rgb.shape[:2] != (ch, cw):
            what = "the colour intrinsics are for" if s.resize_color else "depth is"
            raise DatasetError(f"colour is {rgb.shape[1]}x{rgb.shape[0]} but {what} {cw}x{ch}"
                               f"{where(r.color, fi, 'rgb')}")
        if s.resize_color:
            rgb = images.resize_linear(rgb, dw, dh)
        if s.color_intrinsics is not None:
            if self._register is None:
                self._register = images.registration_maps(s.color_intrinsics, self._native)
            rgb = images.remap(rgb, self._register)
        if s.undistort:
            if self._maps is None:
                self._maps = images.undistort_maps(self._native.K, self._native.distortion, dw, dh)
            rgb = images.remap(rgb, self._maps)
        depth = images.depth_to_metres(raw, s.depth_scale, s.depth_invalid)
        labels = None
        if r.labels is not None:
            labels = self._labels(r.labels, fi)
        e = s.crop_edge
        rgb = images.to_float_rgb(np.ascontiguousarray(images.crop(rgb, e)))
        depth = np.ascontiguousarray(images.crop(depth, e))
        if labels is not None:
            labels = np.ascontiguousarray(images.crop(labels, e))
        return Frame(
            index=i, timestamp=float(r.timestamp), rgb=rgb, depth=depth,
            intrinsics=self._out_intrinsics,
            cam_to_world=None if r.cam_to_world is None else r.cam_to_world.copy(),
            labels=labels, pose_valid=r.pose_valid, source_name=self.relative_name(r.color),
        )

    def _labels(self, path: Path, fi: int) -> np.ndarray:
        s = self._spec
        lab = images.read_labels(path, fi, "labels")
        size = (lab.shape[1], lab.shape[0])
        if size != s.depth_size:
            if size != s.color_size:
                raise DatasetError(f"labels are {size[0]}x{size[1]} but colour is {s.color_size[0]}x"
                                   f"{s.color_size[1]}{where(path, fi, 'labels')}")
            lab = images.resize_nearest(lab, *s.depth_size)
        if s.label_lut is not None:
            lut = s.label_lut
            inside = lab < len(lut)
            lab = np.where(inside, lut[np.minimum(lab, len(lut) - 1)], 0).astype(np.int32)
        if s.num_classes > 0:
            mx = int(lab.max()) if lab.size else 0
            if mx >= s.num_classes:
                raise DatasetError(f"label id {mx} >= num_classes={s.num_classes} (raise num_classes or "
                                   f"pick a label_mapping){where(path, fi, 'labels')}")
        return lab


def drops_from_association(dropped: Sequence[tuple[int, str]], names: Sequence[str]) -> list[DroppedFrame]:
    """(source index, reason) pairs -> DroppedFrame records with the file names."""
    return [DroppedFrame(int(i), str(names[i]), reason) for i, reason in dropped]

