"""The sequence store: one MCAP file (Foxglove protobuf schemas) plus a JSON manifest per sequence.

Layout of a store folder::

    sequence.mcap    every frame's images, calibration and ground truth, chunked + indexed
    manifest.json    schema version, SequenceInfo, source fingerprint, per-frame table,
                     topics and encodings, mcap size and sha256

Topics (all messages of frame ``i`` share one log time, ``log_time_ns[i]``, strictly increasing):

=====================  ==============================  =============================================
topic                  schema                          content
=====================  ==============================  =============================================
``/gsffkit/frame``     ``gsffkit.FrameMeta`` (JSON)    index, timestamp, source name, exact 4x4
                                                       ``cam_to_world`` (float64 via JSON repr),
                                                       how each image was encoded
``/camera/color``      ``foxglove.RawImage`` rgb8, or  colour, lossless (see below)
                       ``foxglove.CompressedImage``
``/camera/depth``      ``foxglove.RawImage``           16UC1 quantised by the depth scale when that
                                                       reproduces every float32 pixel exactly, else
                                                       32FC1 (the float32 bits)
``/camera/labels``     ``foxglove.RawImage``           16UC1 (32SC1 when ids exceed 0..65535)
``/camera/calibration`` ``foxglove.CameraCalibration`` K, P, D (plumb_bob = OpenCV k1 k2 p1 p2 k3)
``/gt/pose``           ``foxglove.PoseInFrame``        cam_to_world in frame "world" (valid poses)
``/tf``                ``foxglove.FrameTransform``     world -> camera, so Foxglove animates it
=====================  ==============================  =============================================

Why these encodings (measured on 7-Scenes redkitchen 640x480 by ``benchmarks/ingest.py``;
numbers in benchmarks/results/ingest.md):

- Colour must come back bit-exact as the reader's float32, which came from uint8. We store
  the uint8 values and the formula that reproduces the float32 (``u8 / 255`` in float32 or
  float64 arithmetic, or a float32 multiply), checked on every frame at write time.
  ``RawImage`` rgb8 in zstd chunks costs ~0.73 MB/frame and decodes in ~1 ms; PNG ~0.48
  MB/frame but ~10-25 ms to decode, which breaks the 10 ms/frame read budget. Neither comes
  near a JPEG source (~52 KB/frame). So when a source can hand over the original encoded bytes
  (optional method ``encoded_rgb(index)`` returning an :class:`EncodedImage`, else a
  SequenceReader's ``records[index].color`` JPEG/PNG file) and decoding
  them here gives exactly the frame's uint8 pixels, the store keeps the original JPEG as a
  ``CompressedImage`` (``color="auto"``, the default). Each frame's meta records a CRC32 of the
  uint8 pixels, so a different JPEG decoder at read time raises StoreError instead of
  silently changing pixels. ``color="raw"`` is the decoder-independent choice.
- Depth ``16UC1``: zstd level 3 (the mcap writer's only level) gives 87 KB/frame against the
  source PNG's ~73 KB, level 6 gives 75 KB for ~20 ms more per frame at ingest; PNG-16 was
  larger (107 KB) and 10x slower to decode. So chunks use zstd 6 when colour is compressed.
- Chunks of 64 KiB with each frame's images written last: every 640x480 chunk holds one
  frame, so a random read decompresses exactly one frame (about half the time of 1 MiB chunks).
- Poses are stored as the 16 float64 values of the matrix (JSON repr round-trips doubles),
  because t+quaternion cannot reproduce a slightly non-orthonormal matrix; ``/gt/pose`` and
  ``/tf`` carry t+q (wxyz -> protobuf x,y,z,w) for viewing and for cross-checks.
- Timestamps are stored as floats in the meta (the ns log time is not exact for float seconds).

Random access goes through the MCAP chunk index (``starting_at``/``ending_before`` = the
frame's log time); ``iter`` reads the file once in order.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from gsffkit._version import __version__
from gsffkit.atomic import atomic_dir
from gsffkit.errors import StoreError, where
from gsffkit.geometry import matrix_to_quat
from gsffkit.log import ProgressFn, report
from gsffkit.structures import Frame, FrameSource, Intrinsics, SequenceInfo

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
MCAP_NAME = "sequence.mcap"
MANIFEST_NAME = "manifest.json"

TOPIC_META = "/gsffkit/frame"
TOPIC_COLOR = "/camera/color"
TOPIC_DEPTH = "/camera/depth"
TOPIC_LABELS = "/camera/labels"
TOPIC_CALIB = "/camera/calibration"
TOPIC_POSE = "/gt/pose"
TOPIC_TF = "/tf"

WORLD_FRAME = "world"
CAMERA_FRAME = "camera"

_COLOR_MODES = ("auto", "raw", "png", "source")
_COMPRESSIONS = ("zstd", "lz4", "none")

# JSON schema of the per-frame meta message (shown by Foxglove's raw message panel).
_FRAME_META_SCHEMA = {
    "title": "gsffkit.FrameMeta",
    "description": "gsffkit per-frame record: exact float64 pose and timestamp, image encodings",
    "type": "object",
    "properties": {
        "position": {"type": "integer", "description": "store frame position"},
        "index": {"type": "integer", "description": "Frame.index from the source"},
        "timestamp": {"type": "number", "description": "seconds (exact float64)"},
        "source_name": {"type": "string"},
        "pose_valid": {"type": "boolean"},
        "cam_to_world": {
            "type": ["array", "null"],
            "items": {"type": ["number", "string"]},
            "description": "row-major 4x4 float64; non-finite values as strings",
        },
        "color": {"type": "object"},
        "depth": {"type": "object"},
        "labels": {"type": ["object", "null"]},
    },
}


@dataclass(frozen=True)
class StoreConfig:
    """How ``write_store`` encodes a sequence."""

    # "auto" (default, our measurement): keep the source's original JPEG/PNG bytes when the
    # source offers them (``encoded_rgb``) and they decode here to exactly the stored pixels,
    # else RawImage rgb8; "raw": always RawImage rgb8 (decoder-independent, ~5x a JPEG
    # source); "png": CompressedImage PNG (~3.4x a JPEG source, ~10 ms decode);
    # "source": like auto but every frame must pass (StoreError otherwise).
    color: str = "auto"
    # "zstd" (default, our measurement: fast decode, ~1 ms per 640x480 rgb8 chunk), "lz4" or
    # "none": MCAP chunk compression.
    compression: str = "zstd"
    # 64 KiB (our measurement; the mcap writer's default is 1 MiB): uncompressed chunk size.
    # A chunk closes after the message that crosses it, and each frame writes its images
    # last, so at 640x480 every chunk holds one frame's messages only and a random read
    # decompresses exactly one frame (7.1 ms vs 12.0 ms per read with 1 MiB; same file size).
    chunk_size: int = 64 << 10
    # None (default, our measurement) = 6 when colour is stored compressed (JPEG/PNG: the
    # chunks are then mostly depth) and 3 for raw colour; or a level 1..22. The mcap writer
    # always uses zstd's default 3; other levels go through :func:`_zstd_level`. On 7-Scenes
    # depth, 3 gives 87 KB/frame (source PNG ~73 KB) and 6 gives 75 KB for ~20 ms more per frame
    # at ingest, decoding as fast; on raw rgb8, 6 saves <2 % and halves ingest speed.
    # 19 would give ~62 KB of depth but costs ~0.5 s per frame.
    zstd_level: int | None = None
    # 3 (default, cv2's own default): zlib level for colour frames stored as PNG.
    png_level: int = 3

    def __post_init__(self) -> None:
        if self.color not in _COLOR_MODES:
            raise StoreError(f"unknown colour mode {self.color!r}, expected one of {_COLOR_MODES}"
                             + where(param="store.color"))
        if self.compression not in _COMPRESSIONS:
            raise StoreError(f"unknown compression {self.compression!r}, expected one of "
                             f"{_COMPRESSIONS}" + where(param="store.compression"))
        if self.zstd_level is not None and not 1 <= self.zstd_level <= 22:
            raise StoreError(f"zstd_level must be in 1..22, got {self.zstd_level}"
                             + where(param="store.zstd_level"))
        if self.chunk_size < 1024:
            raise StoreError(f"chunk_size must be >= 1024, got {self.chunk_size}"
                             + where(param="store.chunk_size"))


@dataclass(frozen=True)
class EncodedImage:
    """Original encoded colour bytes a source may offer through ``encoded_rgb(index)``.

    ``format`` is "jpeg" or "png". A source returns None when it has no such bytes for that
    frame (the store then encodes the decoded pixels itself).
    """

    data: bytes
    format: str


@dataclass(frozen=True)
class StoreCheck:
    """Result of :func:`check_store`."""

    ok: bool
    path: str
    frames: int  # frames listed in the manifest
    messages: dict[str, int] = field(default_factory=dict)  # messages read per topic
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        head = f"{'OK' if self.ok else 'FAILED'}: {self.path}: {self.frames} frames, " + ", ".join(
            f"{t}={n}" for t, n in sorted(self.messages.items()))
        return "\n".join([head] + [f"  - {p}" for p in self.problems])


# --------------------------------------------------------------------------- encoding helpers
def _pb():
    """Foxglove protobuf classes (imported lazily: protobuf import costs ~50 ms)."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    return RawImage, CompressedImage, CameraCalibration, PoseInFrame, FrameTransform


def _float_recon(q: np.ndarray, scale: float, how: str) -> np.ndarray:
    """float32 image from integer codes ``q`` the way a reader may have computed it."""
    if how == "div32":
        return q.astype(np.float32) / np.float32(scale)
    if how == "div64":
        return (q.astype(np.float64) / float(scale)).astype(np.float32)
    if how == "mul32":
        return q.astype(np.float32) * np.float32(1.0 / scale)
    raise StoreError(f"unknown reconstruction {how!r}")  # pragma: no cover - internal


_RECONS = ("div32", "div64", "mul32")


def _exact_codes(x: np.ndarray, scale: float, vmax: int) -> tuple[np.ndarray, str] | None:
    """Integer codes and the formula that reproduce float32 ``x`` bit for bit, or None."""
    if x.dtype != np.float32 or not np.all(np.isfinite(x)):
        return None
    q = np.rint(x.astype(np.float64) * scale)
    if q.size and (q.min() < 0 or q.max() > vmax):
        return None
    dtype = np.uint8 if vmax <= 255 else np.uint16
    q = q.astype(dtype)
    for how in _RECONS:
        if np.array_equal(_float_recon(q, scale, how).view(np.uint32), x.view(np.uint32)):
            return q, how
    return None


def _pose_list(T: np.ndarray | None) -> list | None:
    if T is None:
        return None
    return [float(v) if math.isfinite(v) else repr(float(v)) for v in np.asarray(T, np.float64).ravel()]


def _pose_from_list(v: list | None) -> np.ndarray | None:
    if v is None:
        return None
    return np.array([float(x) for x in v], dtype=np.float64).reshape(4, 4)


def _stamp(pb_ts: Any, log_time: int) -> None:
    pb_ts.seconds, pb_ts.nanos = divmod(int(log_time), 1_000_000_000)


def _raw_image(RawImage: Any, arr: np.ndarray, encoding: str, log_time: int, frame_id: str) -> Any:
    arr = np.ascontiguousarray(arr)
    h, w = arr.shape[:2]
    msg = RawImage(frame_id=frame_id, width=w, height=h, encoding=encoding,
                   step=int(arr.strides[0]), data=arr.tobytes())
    _stamp(msg.timestamp, log_time)
    return msg


_RAW_DTYPES = {"rgb8": (np.uint8, 3), "16UC1": (np.dtype("<u2"), 1), "32FC1": (np.dtype("<f4"), 1),
               "32SC1": (np.dtype("<i4"), 1), "32FC3": (np.dtype("<f4"), 3)}


def _raw_array(msg: Any, what: str, path: Path, frame: int) -> np.ndarray:
    spec = _RAW_DTYPES.get(msg.encoding)
    if spec is None:
        raise StoreError(f"unsupported {what} encoding {msg.encoding!r}" + where(path, frame))
    dtype, ch = spec
    n = msg.height * msg.width * ch * np.dtype(dtype).itemsize
    if len(msg.data) != n:
        raise StoreError(f"{what} message has {len(msg.data)} bytes, expected {n} for "
                         f"{msg.width}x{msg.height} {msg.encoding}" + where(path, frame))
    a = np.frombuffer(msg.data, dtype=dtype)
    return a.reshape((msg.height, msg.width, ch) if ch > 1 else (msg.height, msg.width))


def _rgb_flag() -> int | None:
    import cv2

    return getattr(cv2, "IMREAD_COLOR_RGB", None)


_RGB_FLAG = _rgb_flag()


def _decode_compressed(data: bytes, path: Path, frame: int) -> np.ndarray:
    import cv2

    buf = np.frombuffer(data, np.uint8)
    if _RGB_FLAG is not None:  # OpenCV >= 4.10 decodes straight to RGB (2.5x faster than a flip)
        rgb = cv2.imdecode(buf, _RGB_FLAG)
    else:  # pragma: no cover - older OpenCV
        rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        rgb = None if rgb is None else cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB)
    if rgb is None:
        raise StoreError("colour image does not decode" + where(path, frame, TOPIC_COLOR))
    return rgb


_IMAGE_SUFFIXES = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}


def _encoded_of(source: Any, i: int) -> tuple[EncodedImage | None, bool]:
    """The original colour bytes of frame ``i`` and whether the source offered them itself.

    Sources offer them through ``encoded_rgb(i)``. Failing that, a reader with per-frame
    ``records`` whose ``color`` is a JPEG/PNG file (gsffkit.io.base.SequenceReader) is used;
    either way the bytes are kept only if they decode to exactly the frame's pixels.
    """
    fn = getattr(source, "encoded_rgb", None)
    if fn is not None:
        enc = fn(i)
        if enc is None:
            return None, True
        if isinstance(enc, tuple):
            enc = EncodedImage(bytes(enc[0]), str(enc[1]))
        return EncodedImage(bytes(enc.data), str(enc.format).lower().replace("jpg", "jpeg")), True
    records = getattr(source, "records", None)
    try:
        color = Path(records[i].color)
    except (TypeError, IndexError, AttributeError, KeyError):
        return None, False
    fmt = _IMAGE_SUFFIXES.get(color.suffix.lower())
    if fmt is None or not color.is_file():
        return None, False
    return EncodedImage(color.read_bytes(), fmt), False


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    return str(o)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------- writer
_ZSTD_LOCK = threading.Lock()


class _LeveledZstd:
    """Stands in for the ``zstandard`` module inside ``mcap.writer``, which compresses each
    chunk with ``zstandard.compress(data)`` (zstd's default level 3, no option). Stateless
    (a compressor per chunk), so it is safe for any other writer that runs meanwhile."""

    def __init__(self, level: int):
        import zstandard

        self._zstd = zstandard
        self.level = level  # may be changed while writing (set before the first chunk closes)

    def compress(self, data: bytes) -> bytes:
        return self._zstd.ZstdCompressor(level=self.level).compress(data)


@contextlib.contextmanager
def _zstd_level(level: int) -> Iterator[_LeveledZstd | None]:
    """Make mcap's writer use zstd ``level`` inside the block (any level decodes the same).

    Yields the stand-in (its ``level`` can be changed) or None when mcap.writer has no
    ``zstandard`` attribute to replace (then chunks get zstd's default level)."""
    import mcap.writer as mcap_writer

    if getattr(mcap_writer, "zstandard", None) is None:
        yield None
        return
    with _ZSTD_LOCK:
        original = mcap_writer.zstandard
        shim = _LeveledZstd(level)
        mcap_writer.zstandard = shim
        try:
            yield shim
        finally:
            mcap_writer.zstandard = original


class _ProtobufChannels:
    """One protobuf channel per topic on an mcap Writer (schemas via mcap-protobuf-support)."""

    def __init__(self, writer: Any):
        from mcap_protobuf.schema import register_schema

        self._register_schema = register_schema
        self.writer = writer
        self.channels: dict[str, int] = {}

    def write_message(self, topic: str, msg: Any, log_time: int, publish_time: int, sequence: int) -> None:
        cid = self.channels.get(topic)
        if cid is None:
            sid = self._register_schema(self.writer, type(msg))
            cid = self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=sid)
        self.writer.add_message(channel_id=cid, log_time=log_time, publish_time=publish_time,
                                data=msg.SerializeToString(), sequence=sequence)


class _FrameWriter:
    """Encodes frames into an open mcap Writer (one per store)."""

    def __init__(self, raw_writer: Any, info: SequenceInfo, cfg: StoreConfig, source: Any,
                 zstd: _LeveledZstd | None):
        self.zstd = zstd
        self.w = _ProtobufChannels(raw_writer)
        self.raw = raw_writer
        self.info = info
        self.cfg = cfg
        self.source = source
        self.classes = _pb()
        self.color_schema: str | None = None  # "raw" | "compressed", fixed at frame 0
        schema_id = raw_writer.register_schema(
            name="gsffkit.FrameMeta", encoding="jsonschema",
            data=json.dumps(_FRAME_META_SCHEMA).encode())
        self.meta_channel = raw_writer.register_channel(
            topic=TOPIC_META, message_encoding="json", schema_id=schema_id)
        self.color_encodings: dict[str, int] = {}
        self.depth_encodings: dict[str, int] = {}
        self.label_encodings: dict[str, int] = {}
        self._warned = False
        self._try_source = True

    def _color(self, pos: int, frame: Frame, lt: int, path: Path) -> tuple[Any, dict]:
        RawImage, CompressedImage = self.classes[0], self.classes[1]
        rgb = np.asarray(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise StoreError(f"rgb must be HxWx3, got shape {rgb.shape}" + where(path, pos, "rgb"))
        if rgb.dtype == np.uint8:
            u8, how = rgb, "uint8"
        else:
            codes = _exact_codes(rgb, 255.0, 255)
            u8, how = (codes if codes is not None else (None, None))
        enc, offered = (None, False)
        if self.cfg.color in ("auto", "source") and u8 is not None and self._try_source:
            enc, offered = _encoded_of(self.source, pos)
        if enc is not None and not (enc.format in ("jpeg", "png")
                                    and np.array_equal(_decode_compressed(enc.data, path, pos), u8)):
            if not self._warned:
                log.log(logging.WARNING if offered else logging.DEBUG,
                        "frame %d: the source's %s bytes do not decode to the frame's pixels "
                        "(undistorted/cropped colour?); encoding the pixels instead", pos, enc.format)
                self._warned = True
            enc = None
        if self.color_schema is None:  # fixed by frame 0
            want_comp = self.cfg.color in ("png", "source") or (self.cfg.color == "auto" and enc is not None)
            self.color_schema = "compressed" if want_comp else "raw"
            self._try_source = want_comp  # raw topic: no need to read source bytes again
            if self.zstd is not None:
                self.zstd.level = self.cfg.zstd_level or (6 if want_comp else 3)
        meta: dict[str, Any] = {"recon": how}
        if u8 is None:
            if self.color_schema == "compressed":
                raise StoreError("colour is not exactly uint8/255, so it cannot be stored as "
                                 "JPEG/PNG; use --set store.color=raw" + where(path, pos, "store.color"))
            meta.update(encoding="32FC3", recon="float32")
            msg = _raw_image(RawImage, np.ascontiguousarray(rgb, dtype="<f4"), "32FC3", lt, CAMERA_FRAME)
            return msg, meta
        meta["crc32"] = zlib.crc32(np.ascontiguousarray(u8).data)
        if self.color_schema == "raw":
            meta["encoding"] = "rgb8"
            return _raw_image(RawImage, u8, "rgb8", lt, CAMERA_FRAME), meta
        if enc is None and self.cfg.color == "source":
            raise StoreError("the source's colour bytes are missing or do not reproduce the frame; "
                             "use --set store.color=auto" + where(path, pos, "store.color"))
        if enc is not None:
            data, fmt = enc.data, enc.format
        else:  # lossless fallback inside a CompressedImage topic
            import cv2

            ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(u8), cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_PNG_COMPRESSION, int(self.cfg.png_level)])
            if not ok:  # pragma: no cover - cv2 failure
                raise StoreError("PNG encoding failed" + where(path, pos, "rgb"))
            data, fmt = buf.tobytes(), "png"
        msg = CompressedImage(frame_id=CAMERA_FRAME, data=data, format=fmt)
        _stamp(msg.timestamp, lt)
        meta["encoding"] = fmt
        return msg, meta

    def _depth(self, pos: int, frame: Frame, lt: int, path: Path) -> tuple[Any, dict]:
        RawImage = self.classes[0]
        d = np.asarray(frame.depth)
        if d.ndim != 2:
            raise StoreError(f"depth must be HxW, got shape {d.shape}" + where(path, pos, "depth"))
        scale = float(self.info.depth_scale or 0.0)
        codes = _exact_codes(d, scale, 65535) if scale > 0 else None
        if codes is not None:
            q, how = codes
            return (_raw_image(RawImage, q.astype("<u2"), "16UC1", lt, CAMERA_FRAME),
                    {"encoding": "16UC1", "scale": scale, "recon": how})
        if d.dtype != np.float32:
            raise StoreError(f"depth must be float32 metres, got {d.dtype}" + where(path, pos, "depth"))
        return (_raw_image(RawImage, d.astype("<f4"), "32FC1", lt, CAMERA_FRAME),
                {"encoding": "32FC1"})

    def _labels(self, pos: int, frame: Frame, lt: int, path: Path) -> tuple[Any, dict] | tuple[None, None]:
        if frame.labels is None:
            return None, None
        RawImage = self.classes[0]
        lab = np.asarray(frame.labels)
        if lab.ndim != 2 or lab.dtype.kind not in "iu":
            raise StoreError(f"labels must be an HxW integer array, got {lab.dtype} {lab.shape}"
                             + where(path, pos, "labels"))
        if lab.size == 0 or (lab.min() >= 0 and lab.max() <= 65535):
            enc, arr = "16UC1", lab.astype("<u2")
        elif lab.min() >= -(2**31) and lab.max() < 2**31:
            enc, arr = "32SC1", lab.astype("<i4")
        else:
            raise StoreError("label ids exceed int32" + where(path, pos, "labels"))
        return _raw_image(RawImage, arr, enc, lt, CAMERA_FRAME), {"encoding": enc, "dtype": lab.dtype.str}

    def write(self, pos: int, frame: Frame, lt: int, path: Path) -> dict:
        _, _, CameraCalibration, PoseInFrame, FrameTransform = self.classes
        color_msg, color_meta = self._color(pos, frame, lt, path)
        depth_msg, depth_meta = self._depth(pos, frame, lt, path)
        label_msg, label_meta = self._labels(pos, frame, lt, path)
        h, w = np.asarray(frame.depth).shape
        if np.asarray(frame.rgb).shape[:2] != (h, w):
            raise StoreError(f"rgb {np.asarray(frame.rgb).shape[:2]} and depth {(h, w)} sizes differ"
                             + where(path, pos, "rgb"))
        T = None if frame.cam_to_world is None else np.asarray(frame.cam_to_world, np.float64)
        if T is not None and T.shape != (4, 4):
            raise StoreError(f"cam_to_world must be 4x4, got {T.shape}" + where(path, pos, "cam_to_world"))
        has_pose = bool(frame.pose_valid) and T is not None and bool(np.all(np.isfinite(T)))
        meta = {
            "position": pos, "index": int(frame.index), "timestamp": float(frame.timestamp),
            "source_name": str(frame.source_name), "pose_valid": bool(frame.pose_valid),
            "cam_to_world": _pose_list(T), "color": color_meta, "depth": depth_meta,
            "labels": label_meta,
        }
        # meta first: a sequential reader starts a new frame at each meta message
        self.raw.add_message(channel_id=self.meta_channel, log_time=lt, publish_time=lt,
                             data=json.dumps(meta, separators=(",", ":")).encode(), sequence=pos)
        intr = frame.intrinsics
        K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
        P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        cal = CameraCalibration(frame_id=CAMERA_FRAME, width=int(intr.width), height=int(intr.height),
                                distortion_model="plumb_bob" if intr.distortion else "",
                                D=[float(x) for x in intr.distortion], K=K,
                                R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P)
        _stamp(cal.timestamp, lt)
        self.w.write_message(TOPIC_CALIB, cal, log_time=lt, publish_time=lt, sequence=pos)
        if has_pose:
            q = matrix_to_quat(T[:3, :3])  # wxyz
            pose = PoseInFrame(frame_id=WORLD_FRAME)
            _stamp(pose.timestamp, lt)
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in T[:3, 3])
            o = pose.pose.orientation
            o.w, o.x, o.y, o.z = (float(v) for v in q)
            self.w.write_message(TOPIC_POSE, pose, log_time=lt, publish_time=lt, sequence=pos)
            tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=CAMERA_FRAME)
            _stamp(tf.timestamp, lt)
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
            tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = (float(v) for v in q)
            self.w.write_message(TOPIC_TF, tf, log_time=lt, publish_time=lt, sequence=pos)
        if label_msg is not None:
            self.w.write_message(TOPIC_LABELS, label_msg, log_time=lt, publish_time=lt, sequence=pos)
        # the big messages last: with a chunk size below one image, chunks end at frame ends
        self.w.write_message(TOPIC_COLOR, color_msg, log_time=lt, publish_time=lt, sequence=pos)
        self.w.write_message(TOPIC_DEPTH, depth_msg, log_time=lt, publish_time=lt, sequence=pos)
        for table, key in ((self.color_encodings, color_meta["encoding"]),
                           (self.depth_encodings, depth_meta["encoding"]),
                           (self.label_encodings, label_meta["encoding"] if label_meta else None)):
            if key is not None:
                table[key] = table.get(key, 0) + 1
        return {
            "index": int(frame.index), "timestamp": float(frame.timestamp), "log_time_ns": int(lt),
            "source_name": str(frame.source_name), "pose_valid": has_pose,
            "has_labels": label_msg is not None, "width": int(w), "height": int(h),
        }


def write_store(source: FrameSource, folder: str | Path, *, overwrite: bool = False,
                progress: ProgressFn | None = None, fingerprint: str = "",
                config: StoreConfig | None = None) -> SequenceInfo:
    """Write every frame of ``source`` to ``folder/sequence.mcap`` + ``folder/manifest.json``.

    The store is built in a temp folder beside ``folder`` and renamed into place at the end,
    so an exception or Ctrl-C leaves no partial store and any previous store intact. An
    existing store is refused (StoreError) unless ``overwrite``. Returns the stored
    SequenceInfo (frame count and invalid-pose count as observed while writing).
    """
    from mcap.writer import CompressionType, Writer

    cfg = config or StoreConfig()
    folder = Path(folder)
    if folder.exists() and not overwrite:
        raise StoreError("sequence store already exists (pass --overwrite to replace it)"
                         + where(folder, param="overwrite"))
    if folder.exists() and not (folder.is_dir() and ((folder / MANIFEST_NAME).is_file()
                                                     or not any(folder.iterdir()))):
        raise StoreError("refusing to overwrite a folder that is not a sequence store (no "
                         "manifest.json)" + where(folder, param="overwrite"))
    info: SequenceInfo = source.info
    n = len(source)
    if info.num_frames != n:
        log.warning("source info says %d frames but len(source) is %d; storing %d",
                    info.num_frames, n, n)
    compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                   "none": CompressionType.NONE}[cfg.compression]
    with atomic_dir(folder, overwrite=overwrite, what="sequence store") as tmp:
        mcap_path = tmp / MCAP_NAME
        rows: list[dict] = []
        with open(mcap_path, "wb") as f, _zstd_level(cfg.zstd_level or 3) as zstd:
            writer = Writer(f, chunk_size=cfg.chunk_size, compression=compression)
            writer.start(profile="", library=f"gsffkit {__version__}")
            fw = _FrameWriter(writer, info, cfg, source, zstd)
            last_lt = -1
            report(progress, "ingest", 0, n)
            for pos in range(n):
                frame = source[pos]
                if not math.isfinite(float(frame.timestamp)):
                    raise StoreError(f"timestamp {frame.timestamp} is not finite" + where(folder, pos, "timestamp"))
                lt = max(int(round(float(frame.timestamp) * 1e9)), 0)
                lt = max(lt, last_lt + 1)  # strictly increasing even when stamps repeat
                last_lt = lt
                rows.append(fw.write(pos, frame, lt, folder))
                report(progress, "ingest", pos + 1, n)
            writer.finish()
        invalid = [r["index"] for r in rows if not r["pose_valid"]]
        has_labels = any(r["has_labels"] for r in rows)
        stored_info = dataclasses.replace(
            info, num_frames=n, num_invalid_poses=len(invalid) if info.has_pose else info.num_invalid_poses,
            has_labels=info.has_labels or has_labels)
        color_schema = "foxglove.CompressedImage" if fw.color_schema == "compressed" else "foxglove.RawImage"
        import cv2

        manifest = {
            "schema_version": SCHEMA_VERSION,
            "gsffkit_version": __version__,
            "info": stored_info.to_dict(),
            "fingerprint": fingerprint,
            "store_config": dataclasses.asdict(cfg) | {
                "zstd_level_used": fw.zstd.level if fw.zstd is not None else 3},
            "color_decoder": f"opencv {cv2.__version__}",
            "invalid_pose_frames": invalid,
            "topics": {
                TOPIC_META: {"schema": "gsffkit.FrameMeta", "message_encoding": "json", "messages": n},
                TOPIC_COLOR: {"schema": color_schema, "message_encoding": "protobuf",
                              "encodings": fw.color_encodings, "messages": n},
                TOPIC_DEPTH: {"schema": "foxglove.RawImage", "message_encoding": "protobuf",
                              "encodings": fw.depth_encodings, "messages": n},
                TOPIC_LABELS: {"schema": "foxglove.RawImage", "message_encoding": "protobuf",
                               "encodings": fw.label_encodings,
                               "messages": sum(r["has_labels"] for r in rows)},
                TOPIC_CALIB: {"schema": "foxglove.CameraCalibration", "message_encoding": "protobuf",
                              "messages": n},
                TOPIC_POSE: {"schema": "foxglove.PoseInFrame", "message_encoding": "protobuf",
                             "messages": n - len(invalid)},
                TOPIC_TF: {"schema": "foxglove.FrameTransform", "message_encoding": "protobuf",
                           "messages": n - len(invalid)},
            },
            "mcap": {"file": MCAP_NAME, "size": mcap_path.stat().st_size, "sha256": _sha256(mcap_path)},
            "frames": rows,
        }
        if not manifest["topics"][TOPIC_LABELS]["messages"]:
            del manifest["topics"][TOPIC_LABELS]
        if not manifest["topics"][TOPIC_POSE]["messages"]:
            del manifest["topics"][TOPIC_POSE], manifest["topics"][TOPIC_TF]
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1, default=_json_default))
    log.info("wrote store %s: %d frames, %.1f MB, colour %s, depth %s", folder, n,
             manifest["mcap"]["size"] / 1e6, fw.color_encodings, fw.depth_encodings)
    return stored_info


# --------------------------------------------------------------------------- reader
def _read_manifest(folder: Path) -> dict:
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise StoreError("not a sequence store: manifest.json is missing" + where(path))
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StoreError(f"manifest is not valid JSON ({exc})" + where(path)) from exc
    for key in ("schema_version", "info", "frames", "mcap"):
        if key not in m:
            raise StoreError(f"manifest lacks '{key}'" + where(path, param=key))
    if m["schema_version"] > SCHEMA_VERSION:
        raise StoreError(f"manifest schema_version {m['schema_version']} is newer than this "
                         f"gsffkit supports ({SCHEMA_VERSION}); upgrade gsffkit" + where(path))
    return m


class _Decoder:
    """Turns one frame's messages back into a :class:`Frame` (shared by reader and checker)."""

    def __init__(self, path: Path, manifest: dict, info: SequenceInfo | None):
        self.path = path
        self.manifest = manifest
        self.info = info
        self._classes = _pb()
        self._intr_cache: dict[tuple, Intrinsics] = {}

    def _intrinsics(self, data: bytes) -> Intrinsics:
        cal = self._classes[2].FromString(data)
        key = (tuple(cal.K), tuple(cal.D), cal.width, cal.height)
        intr = self._intr_cache.get(key)
        if intr is None:
            intr = Intrinsics(fx=cal.K[0], fy=cal.K[4], cx=cal.K[2], cy=cal.K[5], width=int(cal.width),
                              height=int(cal.height), distortion=tuple(cal.D))
            if self.info is not None and intr == self.info.intrinsics:
                intr = self.info.intrinsics
            self._intr_cache[key] = intr
        return intr

    def assemble(self, i: int, msgs: dict[str, bytes]) -> Frame:
        RawImage, CompressedImage = self._classes[0], self._classes[1]
        for topic in (TOPIC_META, TOPIC_COLOR, TOPIC_DEPTH, TOPIC_CALIB):
            if topic not in msgs:
                raise StoreError(f"frame lacks its {topic} message" + where(self.path, i, topic))
        try:
            meta = json.loads(msgs[TOPIC_META])
            cm, dm, lm = meta["color"], meta["depth"], meta["labels"]
            # colour
            if cm["encoding"] in ("jpeg", "png"):
                u8 = _decode_compressed(CompressedImage.FromString(msgs[TOPIC_COLOR]).data, self.path, i)
            else:
                u8 = _raw_array(RawImage.FromString(msgs[TOPIC_COLOR]), "colour", self.path, i)
            if cm["encoding"] in ("jpeg", "png") and zlib.crc32(u8.data if u8.flags.c_contiguous else u8.tobytes()) != cm["crc32"]:
                raise StoreError(
                    f"decoded colour differs from the ingested pixels ({cm['encoding']} decoder "
                    f"changed? ingested with {self.manifest.get('color_decoder')}); re-ingest with "
                    "--set store.color=raw" + where(self.path, i, TOPIC_COLOR))
            if cm["recon"] == "uint8":
                rgb = u8.copy()
            elif cm["recon"] == "float32":
                rgb = u8.astype(np.float32)
            else:
                rgb = _float_recon(u8, 255.0, cm["recon"])
            # depth
            dq = _raw_array(RawImage.FromString(msgs[TOPIC_DEPTH]), "depth", self.path, i)
            depth = dq.astype(np.float32) if dm["encoding"] == "32FC1" else _float_recon(dq, dm["scale"], dm["recon"])
            # labels
            labels = None
            if lm is not None:
                if TOPIC_LABELS not in msgs:
                    raise StoreError("frame lacks its labels message" + where(self.path, i, TOPIC_LABELS))
                labels = _raw_array(RawImage.FromString(msgs[TOPIC_LABELS]), "labels", self.path, i)
                labels = labels.astype(np.dtype(lm["dtype"]).newbyteorder("="))
            return Frame(index=int(meta["index"]), timestamp=float(meta["timestamp"]), rgb=rgb, depth=depth,
                         intrinsics=self._intrinsics(msgs[TOPIC_CALIB]),
                         cam_to_world=_pose_from_list(meta["cam_to_world"]), labels=labels,
                         pose_valid=bool(meta["pose_valid"]), source_name=str(meta["source_name"]))
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(f"frame does not decode ({type(exc).__name__}: {exc})" + where(self.path, i)) from exc



class SequenceStore:
    """A written sequence store, opened for reading. Implements :class:`FrameSource`.

    ``store[i]`` returns frame ``i`` exactly as it was written (arrays bit-exact, poses and
    intrinsics exact float64) through the MCAP chunk index; iterating reads the file once.
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise StoreError("sequence store folder does not exist" + where(self.folder))
        self.manifest = _read_manifest(self.folder)
        try:
            self.info = SequenceInfo.from_dict(self.manifest["info"])
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"manifest info is malformed ({exc})" + where(self.folder / MANIFEST_NAME)) from exc
        self._rows = self.manifest["frames"]
        self._log_times = [int(r["log_time_ns"]) for r in self._rows]
        self.path = self.folder / self.manifest["mcap"].get("file", MCAP_NAME)
        if not self.path.is_file():
            raise StoreError("sequence.mcap is missing" + where(self.path))
        size = self.path.stat().st_size
        if size != self.manifest["mcap"].get("size", size):
            raise StoreError(f"sequence.mcap is {size} bytes but the manifest says "
                             f"{self.manifest['mcap']['size']} (truncated or replaced?)" + where(self.path))
        if self.info.num_frames != len(self._rows):
            raise StoreError(f"manifest counts disagree: info.num_frames={self.info.num_frames} but "
                             f"{len(self._rows)} frame rows" + where(self.folder / MANIFEST_NAME))
        self._open_file()
        try:
            summary = self._reader.get_summary()
        except Exception as exc:  # mcap raises several types for a damaged file
            self._f.close()
            raise StoreError(f"sequence.mcap is corrupt ({type(exc).__name__}: {exc})" + where(self.path)) from exc
        if summary is None or summary.statistics is None:
            self._f.close()
            raise StoreError("sequence.mcap has no summary/index" + where(self.path))
        meta_ids = [c.id for c in summary.channels.values() if c.topic == TOPIC_META]
        n_meta = sum(summary.statistics.channel_message_counts.get(i, 0) for i in meta_ids)
        if n_meta != len(self._rows):
            self._f.close()
            raise StoreError(f"manifest lists {len(self._rows)} frames but sequence.mcap holds "
                             f"{n_meta}" + where(self.path))
        self._dec = _Decoder(self.path, self.manifest, self.info)
        self.closed = False

    # ---------------------------------------------------------------- protocol
    def __len__(self) -> int:
        return len(self._rows)

    def __enter__(self) -> "SequenceStore":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if not self.closed:
            self._f.close()
            self.closed = True

    def __del__(self) -> None:  # pragma: no cover - safety net
        f = getattr(self, "_f", None)
        if f is not None and not f.closed:
            f.close()

    def __getstate__(self) -> dict:
        """Pickles as its folder (spawned workers reopen the store)."""
        return {"folder": str(self.folder)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["folder"])

    def __repr__(self) -> str:
        return f"SequenceStore({str(self.folder)!r}, frames={len(self)})"

    def _open_file(self) -> None:
        from mcap.reader import SeekingReader

        self._f = open(self.path, "rb")
        self._reader = SeekingReader(self._f)
        self._pid = os.getpid()

    def _check_open(self) -> None:
        if self.closed:
            raise StoreError("sequence store is closed" + where(self.folder))
        if self._pid != os.getpid():  # forked (e.g. a DataLoader worker): own handle, own offset
            self._f.close()  # closes the child's copy of the descriptor only
            self._open_file()

    def __getitem__(self, index: int) -> Frame:
        self._check_open()
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {index} out of range for {n} frames ({self.folder})")
        lt = self._log_times[i]
        try:
            msgs = {ch.topic: m.data for _, ch, m in
                    self._reader.iter_messages(starting_at=lt, ending_before=lt + 1)}
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(f"cannot read frame ({type(exc).__name__}: {exc})" + where(self.path, i)) from exc
        return self._dec.assemble(i, msgs)

    def __iter__(self) -> Iterator[Frame]:
        self._check_open()
        cur: dict[str, bytes] = {}
        pos = -1
        try:
            for _, ch, m in self._reader.iter_messages():
                if ch.topic == TOPIC_META:
                    if cur:
                        yield self._dec.assemble(pos, cur)
                    pos += 1
                    cur = {}
                    if m.log_time != self._log_times[pos]:
                        raise StoreError(f"frame log time {m.log_time} != manifest "
                                         f"{self._log_times[pos]}" + where(self.path, pos))
                cur[ch.topic] = m.data
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(f"cannot read frames ({type(exc).__name__}: {exc})" + where(self.path, pos)) from exc
        if cur:
            yield self._dec.assemble(pos, cur)
        if pos + 1 != len(self):
            raise StoreError(f"read {pos + 1} frames, manifest lists {len(self)}" + where(self.path))

def open_store(folder: str | Path) -> SequenceStore:
    """Open a sequence store folder (same as ``SequenceStore(folder)``)."""
    return SequenceStore(folder)


# --------------------------------------------------------------------------- checker
def check_store(folder: str | Path, progress: ProgressFn | None = None) -> StoreCheck:
    """Re-read every message of a store and compare it with its manifest.

    Verifies: manifest and mcap present and parseable, sha256 and size match, chunk and data
    CRCs, every message decodes (images to the manifest's sizes), one meta/colour/depth/
    calibration message per frame, label/pose counts match the per-frame table, log times
    match. Never raises for a damaged store; problems are listed in the result.
    """
    from mcap.reader import NonSeekingReader

    folder = Path(folder)
    problems: list[str] = []
    counts: dict[str, int] = {}
    try:
        m = _read_manifest(folder)
    except StoreError as exc:
        return StoreCheck(False, str(folder), 0, {}, [str(exc)])
    rows = m.get("frames", [])
    n = len(rows)
    try:
        info = SequenceInfo.from_dict(m["info"])
        if info.num_frames != n:
            problems.append(f"manifest counts disagree: info.num_frames={info.num_frames}, {n} frame rows")
    except (KeyError, TypeError, ValueError) as exc:
        problems.append(f"manifest info is malformed: {exc}")
    path = folder / m["mcap"].get("file", MCAP_NAME)
    if not path.is_file():
        return StoreCheck(False, str(folder), n, {}, problems + [f"sequence.mcap is missing{where(path)}"])
    size = path.stat().st_size
    if size != m["mcap"].get("size"):
        problems.append(f"mcap size {size} != manifest {m['mcap'].get('size')}{where(path)}")
    sha = _sha256(path)
    if sha != m["mcap"].get("sha256"):
        problems.append(f"mcap sha256 {sha[:12]}... != manifest {str(m['mcap'].get('sha256'))[:12]}...{where(path)}")

    try:
        dec = _Decoder(path, m, SequenceInfo.from_dict(m["info"]))
    except (KeyError, TypeError, ValueError):  # reported above
        dec = _Decoder(path, m, None)
    lts = [r.get("log_time_ns") for r in rows]
    frame_msgs: dict[str, bytes] = {}
    pos = -1
    decoded = 0

    def finish_frame() -> None:
        nonlocal decoded
        if pos < 0 or pos >= n:
            return
        try:
            fr = dec.assemble(pos, frame_msgs)
        except StoreError as exc:
            problems.append(str(exc))
            return
        row = rows[pos]
        decoded += 1
        if fr.depth.shape != (row["height"], row["width"]) or fr.rgb.shape[:2] != fr.depth.shape:
            problems.append(f"frame {pos}: image size {fr.rgb.shape[:2]}/{fr.depth.shape} != manifest "
                            f"{row['height']}x{row['width']}")
        if (fr.labels is not None) != bool(row["has_labels"]):
            problems.append(f"frame {pos}: labels present={fr.labels is not None}, manifest says {row['has_labels']}")
        has_pose = TOPIC_POSE in frame_msgs
        if has_pose != bool(row["pose_valid"]):
            problems.append(f"frame {pos}: pose message present={has_pose}, manifest pose_valid={row['pose_valid']}")

    try:
        with open(path, "rb") as f:
            for _, ch, msg in NonSeekingReader(f, validate_crcs=True).iter_messages():
                counts[ch.topic] = counts.get(ch.topic, 0) + 1
                if ch.topic == TOPIC_META:
                    finish_frame()
                    pos += 1
                    frame_msgs = {}
                    if pos < n and msg.log_time != lts[pos]:
                        problems.append(f"frame {pos}: log time {msg.log_time} != manifest {lts[pos]}")
                    report(progress, "check", pos, n)
                frame_msgs[ch.topic] = msg.data
            finish_frame()
    except Exception as exc:  # truncated or corrupt file: mcap raises various types
        problems.append(f"sequence.mcap is unreadable after {sum(counts.values())} messages "
                        f"({type(exc).__name__}: {exc}){where(path)}")
    report(progress, "check", n, n)
    if pos + 1 != n:
        problems.append(f"sequence.mcap holds {pos + 1} frames, manifest lists {n}")
    expected = {t: spec.get("messages") for t, spec in m.get("topics", {}).items()}
    expected_labels = sum(bool(r.get("has_labels")) for r in rows)
    expected_pose = sum(bool(r.get("pose_valid")) for r in rows)
    for topic, want in expected.items():
        if counts.get(topic, 0) != want:
            problems.append(f"topic {topic}: {counts.get(topic, 0)} messages, manifest says {want}")
    if counts.get(TOPIC_LABELS, 0) != expected_labels:
        problems.append(f"topic {TOPIC_LABELS}: {counts.get(TOPIC_LABELS, 0)} messages, frame table has {expected_labels}")
    if counts.get(TOPIC_POSE, 0) != expected_pose:
        problems.append(f"topic {TOPIC_POSE}: {counts.get(TOPIC_POSE, 0)} messages, frame table has {expected_pose}")
    # de-duplicate while keeping order
    problems = list(dict.fromkeys(problems))
    ok = not problems and decoded == n
    return StoreCheck(ok, str(folder), n, counts, problems)

