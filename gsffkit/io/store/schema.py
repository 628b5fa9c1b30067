"""Sequence store constants and schemas: file names, topics, the per-frame meta schema,
StoreConfig and EncodedImage, plus the helpers both writer and reader use.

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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded, check_fields
from gsffkit.errors import StoreError, where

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
    # 64 KiB (our measurement; the mcap writer's default is 1 MiB): uncompressed chunk size, at
    # least 1 KiB (our bound).
    # A chunk closes after the message that crosses it, and each frame writes its images
    # last, so at 640x480 every chunk holds one frame's messages only and a random read
    # decompresses exactly one frame (7.1 ms vs 12.0 ms per read with 1 MiB; same file size).
    chunk_size: int = bounded(64 << 10, ge=1024)
    # None (default, our measurement) = 6 when colour is stored compressed (JPEG/PNG: the
    # chunks are then mostly depth) and 3 for raw colour; or a level 1..22. The mcap writer
    # always uses zstd's default 3; other levels go through :func:`zstd_level`. On 7-Scenes
    # depth, 3 gives 87 KB/frame (source PNG ~73 KB) and 6 gives 75 KB for ~20 ms more per frame
    # at ingest, decoding as fast; on raw rgb8, 6 saves <2 % and halves ingest speed.
    # 19 would give ~62 KB of depth but costs ~0.5 s per frame.
    zstd_level: int | None = bounded(None, ge=1, le=22)
    # 3 (default, cv2's own default): zlib level for colour frames stored as PNG, 0..9.
    png_level: int = bounded(3, ge=0, le=9)

    def __post_init__(self) -> None:
        check_fields(self, prefix="store.")
        if self.color not in _COLOR_MODES:
            raise StoreError(f"unknown colour mode {self.color!r}, expected one of {_COLOR_MODES}"
                             + where(param="store.color"))
        if self.compression not in _COMPRESSIONS:
            raise StoreError(f"unknown compression {self.compression!r}, expected one of "
                             f"{_COMPRESSIONS}" + where(param="store.compression"))


@dataclass(frozen=True)
class EncodedImage:
    """Original encoded colour bytes a source may offer through ``encoded_rgb(index)``.

    ``format`` is "jpeg" or "png". A source returns None when it has no such bytes for that
    frame (the store then encodes the decoded pixels itself).
    """

    data: bytes
    format: str


# --------------------------------------------------------------------------- shared helpers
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

