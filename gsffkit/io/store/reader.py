"""Reading a sequence store: :class:`SequenceStore` (a FrameSource) and frame decoding.

Random access goes through the MCAP chunk index (``starting_at``/``ending_before`` = the
frame's log time); ``iter`` reads the file once in order.

Reading is verified (``verify=True``, the default): the summary section's CRC (footer) is
checked at open, and every chunk's CRC of its uncompressed records when the chunk is read,
so a flipped bit in the data a run trains on is a one-line StoreError naming the file and
frame instead of silently different pixels. What the CRCs do not cover (the header record,
message indexes, the chunk header's time range) is not read to build frames. The cost is one
CRC32 pass over each decompressed chunk (benchmarks/read_verify.py, BENCHMARKS.md).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from gsffkit.errors import StoreError, where
from gsffkit.io.store.schema import (
    MANIFEST_NAME,
    MCAP_NAME,
    SCHEMA_VERSION,
    TOPIC_CALIB,
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_LABELS,
    TOPIC_META,
    _decode_compressed,
    _float_recon,
    _pb,
)
from gsffkit.structures import Frame, Intrinsics, SequenceInfo


# --------------------------------------------------------------------------- decoding helpers
def _pose_from_list(v: list | None) -> np.ndarray | None:
    if v is None:
        return None
    return np.array([float(x) for x in v], dtype=np.float64).reshape(4, 4)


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

    def __init__(self, folder: str | Path, *, verify: bool = True):
        self.folder = Path(folder)
        self.verify = bool(verify)  # chunk + summary CRCs (module docstring)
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
            if self.verify:
                _check_summary_crc(self._f, self.path)
            summary = self._reader.get_summary()
        except StoreError:
            self._f.close()
            raise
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
        return {"folder": str(self.folder), "verify": self.verify}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["folder"], verify=state.get("verify", True))

    def __repr__(self) -> str:
        return f"SequenceStore({str(self.folder)!r}, frames={len(self)})"

    def _open_file(self) -> None:
        from mcap.reader import SeekingReader

        self._f = open(self.path, "rb")
        self._reader = SeekingReader(self._f, validate_crcs=self.verify)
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
            raise _read_error(exc, self.path, i) from None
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
        except Exception as exc:  # the frame being assembled when the chunk failed
            raise _read_error(exc, self.path, pos if cur else pos + 1) from None
        if cur:
            yield self._dec.assemble(pos, cur)
        if pos + 1 != len(self):
            raise StoreError(f"read {pos + 1} frames, manifest lists {len(self)}" + where(self.path))


def open_store(folder: str | Path, *, verify: bool = True) -> SequenceStore:
    """Open a sequence store folder (same as ``SequenceStore(folder)``)."""
    return SequenceStore(folder, verify=verify)


def _read_error(exc: Exception, path: Path, frame: int) -> StoreError:
    from mcap.stream_reader import CRCValidationError

    if isinstance(exc, CRCValidationError):
        return StoreError("sequence.mcap is damaged: a chunk's CRC does not match its data; re-ingest the "
                          "sequence (gsffkit check lists the damage)" + where(path, frame))
    return StoreError(f"sequence.mcap is damaged: cannot read frame ({type(exc).__name__}: {exc}); re-ingest "
                      "the sequence" + where(path, frame))


_FOOTER = struct.Struct("<BQQQI")  # opcode, record length, summary_start, summary_offset_start, summary_crc
_MAGIC_LEN = 8


def _check_summary_crc(f, path: Path) -> None:
    """The footer's CRC32 over the summary section (MCAP spec: from summary_start through the
    footer's summary_offset_start field); 0 means the writer computed none."""
    f.seek(0, os.SEEK_END)
    end = f.tell()
    footer_at = end - _MAGIC_LEN - _FOOTER.size
    if footer_at < _MAGIC_LEN:
        raise StoreError("sequence.mcap is too short to hold a footer" + where(path))
    f.seek(footer_at)
    opcode, _, summary_start, _, crc = _FOOTER.unpack(f.read(_FOOTER.size))
    if opcode != 0x02 or summary_start > footer_at:
        raise StoreError("sequence.mcap is damaged: its footer is not readable" + where(path))
    if crc == 0 or summary_start == 0:
        return
    f.seek(summary_start)
    data = f.read(footer_at + _FOOTER.size - 4 - summary_start)
    if zlib.crc32(data) != crc:
        raise StoreError("sequence.mcap is damaged: the summary section's CRC does not match; re-ingest the "
                         "sequence" + where(path))
