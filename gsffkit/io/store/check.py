"""Checking a sequence store: :func:`check_store` re-reads every message against the manifest."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from gsffkit.errors import StoreError, where
from gsffkit.hashing import sha256_file
from gsffkit.io.store.reader import _Decoder, _read_manifest
from gsffkit.io.store.schema import MCAP_NAME, TOPIC_LABELS, TOPIC_META, TOPIC_POSE
from gsffkit.log import ProgressFn, report
from gsffkit.structures import SequenceInfo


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
    sha = sha256_file(path)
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
