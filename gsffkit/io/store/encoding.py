"""The store writer's encoding helpers: exact uint8/uint16 codes of float images, poses and
stamps as protobuf fields, the source's own encoded colour bytes, and zstd at a chosen level
for mcap's chunks (see :mod:`gsffkit.io.store.writer` for why these encodings)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from gsffkit.io.store.schema import EncodedImage, _float_recon

RECONS = ("div32", "div64", "mul32")


def exact_codes(x: np.ndarray, scale: float, vmax: int) -> tuple[np.ndarray, str] | None:
    """Integer codes and the formula that reproduce float32 ``x`` bit for bit, or None."""
    if x.dtype != np.float32 or not np.all(np.isfinite(x)):
        return None
    q = np.rint(x.astype(np.float64) * scale)
    if q.size and (q.min() < 0 or q.max() > vmax):
        return None
    dtype = np.uint8 if vmax <= 255 else np.uint16
    q = q.astype(dtype)
    for how in RECONS:
        if np.array_equal(_float_recon(q, scale, how).view(np.uint32), x.view(np.uint32)):
            return q, how
    return None


def pose_list(T: np.ndarray | None) -> list | None:
    if T is None:
        return None
    return [float(v) if math.isfinite(v) else repr(float(v)) for v in np.asarray(T, np.float64).ravel()]


def stamp(pb_ts: Any, log_time: int) -> None:
    pb_ts.seconds, pb_ts.nanos = divmod(int(log_time), 1_000_000_000)


def raw_image(RawImage: Any, arr: np.ndarray, encoding: str, log_time: int, frame_id: str) -> Any:
    arr = np.ascontiguousarray(arr)
    h, w = arr.shape[:2]
    msg = RawImage(frame_id=frame_id, width=w, height=h, encoding=encoding,
                   step=int(arr.strides[0]), data=arr.tobytes())
    stamp(msg.timestamp, log_time)
    return msg


IMAGE_SUFFIXES = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}


def encoded_of(source: Any, i: int) -> tuple[EncodedImage | None, bool]:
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
    fmt = IMAGE_SUFFIXES.get(color.suffix.lower())
    if fmt is None or not color.is_file():
        return None, False
    return EncodedImage(color.read_bytes(), fmt), False


def json_default(o: Any) -> Any:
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


_ZSTD_LOCK = threading.Lock()


class LeveledZstd:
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
def zstd_level(level: int) -> Iterator[LeveledZstd | None]:
    """Make mcap's writer use zstd ``level`` inside the block (any level decodes the same).

    Yields the stand-in (its ``level`` can be changed) or None when mcap.writer has no
    ``zstandard`` attribute to replace (then chunks get zstd's default level)."""
    import mcap.writer as mcap_writer

    if getattr(mcap_writer, "zstandard", None) is None:
        yield None
        return
    with _ZSTD_LOCK:
        original = mcap_writer.zstandard
        shim = LeveledZstd(level)
        mcap_writer.zstandard = shim
        try:
            yield shim
        finally:
            mcap_writer.zstandard = original


class ProtobufChannels:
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
