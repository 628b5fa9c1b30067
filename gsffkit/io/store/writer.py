"""Writing a sequence store: :func:`write_store` and the frame encoder.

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
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from gsffkit._version import __version__
from gsffkit.atomic import atomic_dir
from gsffkit.errors import ConfigError, DatasetError, StoreError, where
from gsffkit.geometry import matrix_to_quat
from gsffkit.hashing import sha256_file
from gsffkit.io.store.encoding import (
    LeveledZstd,
    ProtobufChannels,
    encoded_of,
    exact_codes,
    json_default,
    pose_list,
    raw_image,
    stamp,
    zstd_level,
)
from gsffkit.io.store.schema import (
    _FRAME_META_SCHEMA,
    CAMERA_FRAME,
    MANIFEST_NAME,
    MCAP_NAME,
    SCHEMA_VERSION,
    TOPIC_CALIB,
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_LABELS,
    TOPIC_META,
    TOPIC_POSE,
    TOPIC_TF,
    WORLD_FRAME,
    StoreConfig,
    _decode_compressed,
    _pb,
)
from gsffkit.log import ProgressFn, report
from gsffkit.structures import DroppedFrame, Frame, FrameSource, SequenceInfo

log = logging.getLogger(__name__)


class _FrameWriter:
    """Encodes frames into an open mcap Writer (one per store)."""

    def __init__(self, raw_writer: Any, info: SequenceInfo, cfg: StoreConfig, source: Any,
                 zstd: LeveledZstd | None):
        self.zstd = zstd
        self.w = ProtobufChannels(raw_writer)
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

    def _color(self, pos: int, frame: Frame, lt: int, path: Path, src: int) -> tuple[Any, dict]:
        RawImage, CompressedImage = self.classes[0], self.classes[1]
        rgb = np.asarray(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise StoreError(f"rgb must be HxWx3, got shape {rgb.shape}" + where(path, pos, "rgb"))
        if rgb.dtype == np.uint8:
            u8, how = rgb, "uint8"
        else:
            codes = exact_codes(rgb, 255.0, 255)
            u8, how = (codes if codes is not None else (None, None))
        enc, offered = (None, False)
        if self.cfg.color in ("auto", "source") and u8 is not None and self._try_source:
            enc, offered = encoded_of(self.source, src)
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
            msg = raw_image(RawImage, np.ascontiguousarray(rgb, dtype="<f4"), "32FC3", lt, CAMERA_FRAME)
            return msg, meta
        meta["crc32"] = zlib.crc32(np.ascontiguousarray(u8).data)
        if self.color_schema == "raw":
            meta["encoding"] = "rgb8"
            return raw_image(RawImage, u8, "rgb8", lt, CAMERA_FRAME), meta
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
        stamp(msg.timestamp, lt)
        meta["encoding"] = fmt
        return msg, meta

    def _depth(self, pos: int, frame: Frame, lt: int, path: Path) -> tuple[Any, dict]:
        RawImage = self.classes[0]
        d = np.asarray(frame.depth)
        if d.ndim != 2:
            raise StoreError(f"depth must be HxW, got shape {d.shape}" + where(path, pos, "depth"))
        scale = float(self.info.depth_scale or 0.0)
        codes = exact_codes(d, scale, 65535) if scale > 0 else None
        if codes is not None:
            q, how = codes
            return (raw_image(RawImage, q.astype("<u2"), "16UC1", lt, CAMERA_FRAME),
                    {"encoding": "16UC1", "scale": scale, "recon": how})
        if d.dtype != np.float32:
            raise StoreError(f"depth must be float32 metres, got {d.dtype}" + where(path, pos, "depth"))
        return (raw_image(RawImage, d.astype("<f4"), "32FC1", lt, CAMERA_FRAME),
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
        return raw_image(RawImage, arr, enc, lt, CAMERA_FRAME), {"encoding": enc, "dtype": lab.dtype.str}

    def write(self, pos: int, frame: Frame, lt: int, path: Path, src: int | None = None) -> dict:
        """Store frame ``frame`` (the source's frame ``src``, default ``pos``) at store position ``pos``."""
        _, _, CameraCalibration, PoseInFrame, FrameTransform = self.classes
        color_msg, color_meta = self._color(pos, frame, lt, path, pos if src is None else src)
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
            "cam_to_world": pose_list(T), "color": color_meta, "depth": depth_meta,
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
        stamp(cal.timestamp, lt)
        self.w.write_message(TOPIC_CALIB, cal, log_time=lt, publish_time=lt, sequence=pos)
        if has_pose:
            q = matrix_to_quat(T[:3, :3])  # wxyz
            pose = PoseInFrame(frame_id=WORLD_FRAME)
            stamp(pose.timestamp, lt)
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in T[:3, 3])
            o = pose.pose.orientation
            o.w, o.x, o.y, o.z = (float(v) for v in q)
            self.w.write_message(TOPIC_POSE, pose, log_time=lt, publish_time=lt, sequence=pos)
            tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=CAMERA_FRAME)
            stamp(tf.timestamp, lt)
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
                config: StoreConfig | None = None, on_bad_frame: str = "error") -> SequenceInfo:
    """Write every frame of ``source`` to ``folder/sequence.mcap`` + ``folder/manifest.json``.

    The store is built in a temp folder beside ``folder`` and renamed into place at the end,
    so an exception or Ctrl-C leaves no partial store and any previous store intact. An
    existing store is refused (StoreError) unless ``overwrite``. Returns the stored
    SequenceInfo (frame count and invalid-pose count as observed while writing).

    ``on_bad_frame``: "error" (default): a source frame that does not read (a damaged image: a
    DatasetError naming file and frame) stops the ingest; "skip": the frame is left out and
    recorded in the manifest's ``info.dropped`` list with the error as its reason.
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
    if on_bad_frame not in ("error", "skip"):
        raise ConfigError(f"on_bad_frame={on_bad_frame!r} must be 'error' or 'skip' (param=on_bad_frame)")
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
        skipped: list[DroppedFrame] = []
        with open(mcap_path, "wb") as f, zstd_level(cfg.zstd_level or 3) as zstd:
            writer = Writer(f, chunk_size=cfg.chunk_size, compression=compression)
            writer.start(profile="", library=f"gsffkit {__version__}")
            fw = _FrameWriter(writer, info, cfg, source, zstd)
            last_lt = -1
            report(progress, "ingest", 0, n)
            for pos in range(n):
                try:
                    frame = source[pos]
                except DatasetError as exc:
                    if on_bad_frame != "skip":
                        raise
                    log.warning("skipping frame %d (on_bad_frame=skip): %s", pos, exc)
                    skipped.append(DroppedFrame(pos, _source_name(source, pos), f"unreadable: {exc}"))
                    continue
                if not math.isfinite(float(frame.timestamp)):
                    raise StoreError(f"timestamp {frame.timestamp} is not finite" + where(folder, pos, "timestamp"))
                lt = max(int(round(float(frame.timestamp) * 1e9)), 0)
                lt = max(lt, last_lt + 1)  # strictly increasing even when stamps repeat
                last_lt = lt
                rows.append(fw.write(len(rows), frame, lt, folder, src=pos))
                report(progress, "ingest", pos + 1, n)
            if not rows:
                raise DatasetError(f"none of the {n} frames is readable (on_bad_frame=skip)" + where(folder))
            writer.finish()
        n_in = n
        n = len(rows)  # the stored frames (n_in - len(skipped))
        invalid = [r["index"] for r in rows if not r["pose_valid"]]
        has_labels = any(r["has_labels"] for r in rows)
        stored_info = dataclasses.replace(
            info, num_frames=n, num_invalid_poses=len(invalid) if info.has_pose else info.num_invalid_poses,
            has_labels=info.has_labels or has_labels)
        if skipped:
            stored_info = dataclasses.replace(stored_info, dropped=tuple(info.dropped) + tuple(skipped))
            log.warning("stored %d of %d frames; %d unreadable ones are listed in the manifest's info.dropped",
                        n, n_in, len(skipped))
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
            "mcap": {"file": MCAP_NAME, "size": mcap_path.stat().st_size, "sha256": sha256_file(mcap_path)},
            "frames": rows,
        }
        if not manifest["topics"][TOPIC_LABELS]["messages"]:
            del manifest["topics"][TOPIC_LABELS]
        if not manifest["topics"][TOPIC_POSE]["messages"]:
            del manifest["topics"][TOPIC_POSE], manifest["topics"][TOPIC_TF]
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1, default=json_default))
    log.info("wrote store %s: %d frames, %.1f MB, colour %s, depth %s", folder, n,
             manifest["mcap"]["size"] / 1e6, fw.color_encodings, fw.depth_encodings)
    return stored_info


def _source_name(source: Any, pos: int) -> str:
    """The source's name for frame ``pos`` (its colour file for file readers), for the dropped list."""
    records = getattr(source, "records", None)
    try:
        return str(Path(records[pos].color).name)
    except (TypeError, IndexError, AttributeError, KeyError):
        return str(pos)
