"""Image decoding for the dataset readers: one place that turns files into gsffkit arrays.

Every function raises :class:`~gsffkit.errors.DatasetError` naming path, frame and parameter
when a file is missing, unreadable, truncated, or has the wrong dtype or channel count.

- colour: 8-bit 3-channel (or 4-channel, alpha dropped) -> float32 HxWx3 RGB in [0, 1]
  (``uint8 / 255``, computed in float32; cv2 decodes BGR, we flip to RGB);
- depth: 16-bit (or float32) single-channel -> float32 metres (``raw / depth_scale`` in float32),
  0 where the raw value is 0, listed as invalid (7-Scenes 65535), negative or non-finite;
- labels: 8/16-bit single-channel -> int32 ids (0 = void).

Damage that a decoder papers over is an error too: libjpeg reports recoverable damage
("Corrupt JPEG data: bad Huffman code", "Premature end of JPEG file") only as a warning on
stderr and OpenCV returns the half-garbage image, so JPEG decoding runs with stderr (fd 2)
redirected to an in-memory file and any libjpeg message becomes a DatasetError naming the
file and frame; PNG chunk CRCs are checked here (libpng only warns about bad ancillary
chunks). Costs: benchmarks/read_verify.py.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import sys
import tempfile
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np

from gsffkit.errors import DatasetError, where
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"  # last 8 bytes of every complete PNG (IEND type + CRC)
_JPEG_MAGIC = b"\xff\xd8"
_JPEG_END = b"\xff\xd9"  # EOI marker

# Some encoders pad JPEGs after EOI; look for the marker in this many tail bytes.
_JPEG_TAIL = 64


def read_bytes(path: Path, frame: int | None, param: str) -> np.ndarray:
    """File content as a uint8 array, or DatasetError if missing/unreadable/truncated."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise DatasetError(f"image file not found{where(path, frame, param)}") from None
    except OSError as exc:
        raise DatasetError(f"cannot read image file: {exc.strerror}{where(path, frame, param)}") from None
    if data.size == 0:
        raise DatasetError(f"image file is empty{where(path, frame, param)}")
    head = data[:8].tobytes()
    if head.startswith(_PNG_MAGIC) and not data[-8:].tobytes() == _PNG_END:
        raise DatasetError(f"PNG is truncated (no IEND chunk at the end){where(path, frame, param)}")
    if head.startswith(_JPEG_MAGIC) and _JPEG_END not in data[-_JPEG_TAIL:].tobytes():
        raise DatasetError(f"JPEG is truncated (no end-of-image marker){where(path, frame, param)}")
    if head.startswith(_PNG_MAGIC):
        _check_png_crcs(data, path, frame, param)
    return data


def _check_png_crcs(data: np.ndarray, path: Path, frame: int | None, param: str) -> None:
    """Every PNG chunk's CRC32 (over its type and data), up to IEND."""
    buf = memoryview(data.data)
    off, n = 8, len(buf)
    while off + 12 <= n:
        length, = struct.unpack_from(">I", buf, off)
        end = off + 8 + length
        if end + 4 > n:
            raise DatasetError(f"PNG chunk at byte {off} runs past the end of the file{where(path, frame, param)}")
        ctype = bytes(buf[off + 4:off + 8])
        crc, = struct.unpack_from(">I", buf, end)
        if zlib.crc32(buf[off + 4:end]) != crc:
            name = ctype.decode("latin-1") if ctype.isalpha() else repr(ctype)
            raise DatasetError(f"PNG is damaged: chunk {name} at byte {off} fails its CRC{where(path, frame, param)}")
        if ctype == b"IEND":
            return
        off = end + 4


class _StderrCapture:
    """Redirects fd 2 into an in-memory file around a C call and returns what was written
    (libjpeg's warnings go there through fprintf). One at a time: a lock serialises users."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._fd: int | None = None

    def _file(self) -> int:
        if self._fd is None:
            if hasattr(os, "memfd_create"):
                self._fd = os.memfd_create("gsffkit-stderr", os.MFD_CLOEXEC)
            else:  # pragma: no cover - non-Linux
                fd, name = tempfile.mkstemp(prefix="gsffkit-stderr-")
                os.unlink(name)
                self._fd = fd
        return self._fd

    @contextlib.contextmanager
    def __call__(self):
        out: list[str] = []
        with self._lock:
            fd = self._file()
            os.ftruncate(fd, 0)
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            try:
                saved = os.dup(2)
            except OSError:  # no fd 2 (a daemon): nothing to capture from
                yield out
                return
            os.dup2(fd, 2)
            try:
                yield out
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                size = os.fstat(fd).st_size
                if size:
                    out.append(os.pread(fd, min(size, 4096), 0).decode("utf-8", "replace"))


_capture_stderr = _StderrCapture()


def decode(path: Path, frame: int | None, param: str) -> np.ndarray:
    """Decode an image file as stored (cv2 IMREAD_UNCHANGED: BGR order, native dtype)."""
    data = read_bytes(path, frame, param)
    if data[:2].tobytes() == _JPEG_MAGIC:
        with _capture_stderr() as said:
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if said and img is not None:
            msg = " ".join(said[0].split())[:160]
            raise DatasetError(f"JPEG is damaged: the decoder reports '{msg}'{where(path, frame, param)}")
    else:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image (corrupt or unsupported format){where(path, frame, param)}")
    return img


def image_size(path: Path, frame: int | None = None, param: str = "rgb") -> tuple[int, int]:
    """(width, height) of an image file (decodes it; used once per reader, not per frame)."""
    img = decode(path, frame, param)
    return int(img.shape[1]), int(img.shape[0])


def color_u8(path: Path, frame: int | None, param: str = "rgb") -> np.ndarray:
    """uint8 HxWx3 RGB as stored (before the float conversion; undistortion works on this)."""
    img = decode(path, frame, param)
    if img.dtype != np.uint8:
        raise DatasetError(f"colour image must be 8-bit, got {img.dtype}{where(path, frame, param)}")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        ch = 1 if img.ndim == 2 else img.shape[2]
        raise DatasetError(f"colour image must have 3 channels, got {ch}{where(path, frame, param)}")
    return np.ascontiguousarray(img[:, :, 2::-1])  # BGR(A) -> RGB


def to_float_rgb(rgb_u8: np.ndarray) -> np.ndarray:
    """uint8 RGB -> float32 in [0, 1] (``x / 255`` in float32)."""
    return rgb_u8.astype(np.float32) / np.float32(255.0)


def depth_raw(path: Path, frame: int | None, param: str = "depth") -> np.ndarray:
    """Single-channel uint16 or float32 depth as stored."""
    img = decode(path, frame, param)
    if img.ndim != 2:
        raise DatasetError(f"depth image must have 1 channel, got {img.shape[2]}{where(path, frame, param)}")
    if img.dtype not in (np.uint16, np.float32):
        raise DatasetError(f"depth image must be 16-bit (or float32), got {img.dtype}{where(path, frame, param)}")
    return img


def depth_to_metres(raw: np.ndarray, depth_scale: float, invalid_values: tuple[int, ...] = ()) -> np.ndarray:
    """Raw depth -> float32 metres (``raw / depth_scale``); invalid markers, <= 0, NaN/inf -> 0."""
    d = raw.astype(np.float32)
    d /= np.float32(depth_scale)
    if raw.dtype.kind == "f":  # float depth may hold NaN/inf/negatives; integer depth cannot
        d[~(d > 0) | ~np.isfinite(d)] = 0.0
    for v in invalid_values:
        if v != 0:  # raw 0 is already 0 m
            d[raw == v] = 0.0
    return d


def read_labels(path: Path, frame: int | None, param: str = "labels") -> np.ndarray:
    """int32 HxW class ids as stored (8- or 16-bit single-channel PNG)."""
    img = decode(path, frame, param)
    if img.ndim != 2:
        raise DatasetError(f"label image must have 1 channel, got {img.shape[2]}{where(path, frame, param)}")
    if img.dtype not in (np.uint8, np.uint16, np.int32):
        raise DatasetError(f"label image must be 8- or 16-bit, got {img.dtype}{where(path, frame, param)}")
    return img.astype(np.int32)


def resize_linear(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear resize (cv2 INTER_LINEAR), used for colour."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)


def resize_nearest(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize (cv2 INTER_NEAREST), used for labels and depth."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)


def undistort_maps(K: np.ndarray, distortion: tuple[float, ...], width: int, height: int):
    """cv2 remap tables that undistort an image keeping the same K (MonoGS's choice)."""
    return cv2.initUndistortRectifyMap(
        np.asarray(K, np.float64), np.asarray(distortion, np.float64), None,
        np.asarray(K, np.float64), (int(width), int(height)), cv2.CV_32FC1,
    )


def registration_maps(color: Intrinsics, depth: Intrinsics):
    """cv2 remap tables that resample a colour image taken through ``color`` into the pixel
    grid of ``depth`` (same viewpoint and orientation, other focal length and principal
    point): depth pixel (u, v) reads the colour at the same viewing ray. Depth-independent,
    so a baseline between the two cameras is not undone (its parallax is a few pixels near
    the camera); pixels centred at (u + 0.5, v + 0.5), as everywhere in gsffkit."""
    u = np.arange(depth.width, dtype=np.float64) + 0.5
    v = np.arange(depth.height, dtype=np.float64) + 0.5
    mx = color.cx + color.fx * (u - depth.cx) / depth.fx - 0.5
    my = color.cy + color.fy * (v - depth.cy) / depth.fy - 0.5
    gx, gy = np.meshgrid(mx, my)
    return gx.astype(np.float32), gy.astype(np.float32)


def remap(img: np.ndarray, maps) -> np.ndarray:
    """Apply undistortion maps (bilinear)."""
    return cv2.remap(img, maps[0], maps[1], interpolation=cv2.INTER_LINEAR)


def crop(img: np.ndarray, edge: int) -> np.ndarray:
    """Remove ``edge`` pixels from each border."""
    if edge <= 0:
        return img
    return img[edge:-edge, edge:-edge]
