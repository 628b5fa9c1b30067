"""The prior cache: priors computed once per (sequence, provider, options) and read by every run.

Layout (``priors/<dataset>/<name>/<kind>-<hash>/`` in the workspace)::

    manifest.json        format + version, kind, output ("labels" | "features" | "dense"), the
                         hash key (everything that changes the output: kind, options, model ids
                         and weight digests, vocabulary, encoder, resolution, the sequence's
                         identity), num_classes / feature_dim, every, the per-frame table
                         (index, position, file, sha256, masks) and the sha256 of every other file
    vocabulary.npz       names (unicode array) + embeddings (float16, L2-normalised rows, (L, M));
                         label kinds store names only (embeddings (L, 0))
    basis.npz            dense kind with -o rank=R: mean (M,) and basis (R, M), float32
    frames/NNNNNN.npz    one per prior frame, by store position:
                           mask kinds: mask_ids int16 HxW (-1 = ignore; larger masks are drawn
                           first, so smaller ones win where they overlap), labels int32 (n,)
                           (label index), scores float32 (n,), boxes float32 (n, 4) as x0 y0 x1 y1
                           pixel edges
                           dense kind: features float16 hxwxM (or hxwxR coefficients)

Every file is written atomically into ``.<kind>-<hash>.partial/``; manifest.json is written last
and the folder is renamed into place, so a cache folder without the dot is complete. A
half-built partial (Ctrl-C) is continued by ``--resume`` (frames already there are reused);
an error while building removes it. One process builds a cache at a time (the entry lock of
:mod:`gsffkit.locks`); a second waits and then finds it complete. ``.npz`` files are plain numpy
archives read with ``allow_pickle=False``.

Every-k caches (``-o every=k``) list only every k-th position; a frame between two prior frames
is served the nearest one by frame index (ties: the earlier). A listed frame without a file
(sparse labels, frames without ground truth) has no prior.

The hash is the first 12 hex digits of sha256 over the canonical JSON of the key, so the same
inputs always name the same folder and a second build finds it ("cached").
"""

from __future__ import annotations

import bisect
import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Protocol

import numpy as np

from gsffkit.atomic import atomic_write_bytes, atomic_write_text
from gsffkit.errors import GsffError, PriorError, where
from gsffkit.hashing import sha256_file
from gsffkit.locks import entry_lock
from gsffkit.log import ProgressFn, report
from gsffkit.structures import FrameSource, PriorFrame, Vocabulary

log = logging.getLogger(__name__)

FORMAT = "gsffkit-prior-cache"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
VOCAB_FILE = "vocabulary.npz"
BASIS_FILE = "basis.npz"
FRAMES_DIR = "frames"
OUTPUTS = ("labels", "features", "dense")


# ----------------------------------------------------------------------------- per-frame records
@dataclass(frozen=True)
class MaskFrame:
    """One prior frame as masks: an id image and a table row per mask."""

    mask_ids: np.ndarray  # int16 HxW, -1 = ignore
    labels: np.ndarray  # int32 (n,) label index (class id for label kinds, vocabulary index otherwise)
    scores: np.ndarray  # float32 (n,) in [0, 1]
    boxes: np.ndarray  # float32 (n, 4) x0 y0 x1 y1 in pixels (edges)

    def __post_init__(self):
        n = len(self.labels)
        if self.mask_ids.dtype != np.int16 or self.mask_ids.ndim != 2:
            raise ValueError(f"mask_ids must be int16 HxW, got {self.mask_ids.dtype} {self.mask_ids.shape}")
        if self.scores.shape != (n,) or self.boxes.shape != (n, 4):
            raise ValueError("mask table columns disagree")
        if self.mask_ids.size and int(self.mask_ids.max(initial=-1)) >= n:
            raise ValueError("mask id past the mask table")

    @classmethod
    def empty(cls, height: int, width: int) -> "MaskFrame":
        return cls(np.full((height, width), -1, np.int16), np.zeros(0, np.int32), np.zeros(0, np.float32),
                   np.zeros((0, 4), np.float32))


@dataclass(frozen=True)
class DenseFrame:
    """One prior frame as a dense feature map (float16 hxwxC, C = M or the PCA rank)."""

    features: np.ndarray


def masks_from_labels(labels: np.ndarray) -> MaskFrame:
    """Label image (int, 0 = void, -1 = ignore) -> one mask per class present, largest first;
    label index = class id, score 1."""
    labels = np.asarray(labels)
    h, w = labels.shape
    valid = labels > 0
    if not valid.any():
        return MaskFrame.empty(h, w)
    classes, inverse, counts = np.unique(labels[valid], return_inverse=True, return_counts=True)
    order = np.argsort(-counts, kind="stable")  # mask 0 = the largest class region
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    ids = np.full((h, w), -1, np.int16)
    ids[valid] = rank[inverse].astype(np.int16)
    ys, xs = np.nonzero(valid)
    m = rank[inverse]
    n = len(classes)
    x0 = np.full(n, w, np.int64)
    y0 = np.full(n, h, np.int64)
    x1 = np.zeros(n, np.int64)
    y1 = np.zeros(n, np.int64)
    np.minimum.at(x0, m, xs)
    np.minimum.at(y0, m, ys)
    np.maximum.at(x1, m, xs + 1)
    np.maximum.at(y1, m, ys + 1)
    return MaskFrame(ids, classes[order].astype(np.int32), np.ones(n, np.float32),
                     np.stack([x0, y0, x1, y1], 1).astype(np.float32))


def draw_masks(masks: Iterable[np.ndarray], height: int, width: int) -> tuple[np.ndarray, list[int]]:
    """Boolean masks -> int16 id image, larger masks drawn first so smaller ones win; returns the
    id image and, per input mask, its id (its position in the input order)."""
    masks = list(masks)
    if len(masks) > np.iinfo(np.int16).max:
        raise PriorError(f"{len(masks)} masks do not fit an int16 id image")
    ids = np.full((height, width), -1, np.int16)
    areas = [int(m.sum()) for m in masks]
    for i in sorted(range(len(masks)), key=lambda k: -areas[k]):
        ids[masks[i]] = i
    return ids, list(range(len(masks)))


# ----------------------------------------------------------------------------- producers
class Producer(Protocol):
    """What a provider hands the cache builder."""

    kind: str  # provider name: gt, noisy, sparse, text, oracle-text, features
    output: str  # "labels" | "features" | "dense"

    def key(self) -> dict[str, Any]:
        """Everything besides the sequence and the kind that changes the output (JSON-able)."""
        ...

    def prepare(self) -> None:
        """Load models / validate inputs; called only when something must be computed."""
        ...

    def meta(self) -> dict[str, Any]:
        """num_classes / feature_dim / encoder and other facts for the manifest."""
        ...

    def vocabulary(self) -> tuple[tuple[str, ...], np.ndarray | None, str]:
        """(names, embeddings float32 (L, M) or None, encoder name)."""
        ...

    def plan(self) -> list[tuple[int, bool]]:
        """(store position, has a prior) for every prior frame, in position order."""
        ...

    def compute(self, positions: list[int]) -> Iterator[tuple[int, MaskFrame | DenseFrame]]:
        """The prior of each position (may batch internally)."""
        ...


# ----------------------------------------------------------------------------- identity + hashing
def sequence_identity(source: FrameSource) -> dict[str, Any]:
    """dataset, name and a content id: the store's sequence.mcap sha256 (its manifest), else a
    hash of the SequenceInfo (in-memory sources)."""
    info = source.info
    manifest = getattr(source, "manifest", None)
    content = None
    if isinstance(manifest, dict):
        content = (manifest.get("mcap") or {}).get("sha256")
    if not content:
        content = hashlib.sha256(json.dumps(info.to_dict(), sort_keys=True, default=str).encode()).hexdigest()
    return {"dataset": info.dataset, "name": info.name, "id": content, "num_frames": len(source),
            "width": info.intrinsics.width, "height": info.intrinsics.height}


def cache_hash(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]


def frame_table(source: FrameSource) -> list[dict[str, Any]]:
    """Per store position: index, source_name, has_labels (from the store's manifest when it
    has one, else by reading the frames)."""
    manifest = getattr(source, "manifest", None)
    rows = manifest.get("frames") if isinstance(manifest, dict) else None
    if rows and len(rows) == len(source):
        return [{"index": int(r["index"]), "source_name": str(r.get("source_name", "")),
                 "has_labels": bool(r.get("has_labels", False))} for r in rows]
    out = []
    for i in range(len(source)):
        f = source[i]
        out.append({"index": int(f.index), "source_name": f.source_name, "has_labels": f.labels is not None})
    return out


# ----------------------------------------------------------------------------- building
@dataclass(frozen=True)
class BuildResult:
    path: Path
    kind: str
    frames_computed: int
    frames_total: int  # prior frames in the cache
    cached: bool  # True: the cache existed, nothing computed
    seconds: float


def _npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()



def frame_file(position: int) -> str:
    return f"{FRAMES_DIR}/{position:06d}.npz"


def write_frame(folder: Path, position: int, prior: MaskFrame | DenseFrame) -> Path:
    path = folder / frame_file(position)
    if isinstance(prior, MaskFrame):
        data = _npz_bytes(mask_ids=prior.mask_ids, labels=prior.labels, scores=prior.scores, boxes=prior.boxes)
    else:
        data = _npz_bytes(features=np.asarray(prior.features, np.float16))
    atomic_write_bytes(path, data)
    return path


def cache_dir_for(priors_root: Path, kind: str, key_hash: str) -> Path:
    return Path(priors_root) / f"{kind}-{key_hash}"


def build_cache(producer: Producer, source: FrameSource, priors_root: str | Path, *, resume: bool = False,
                overwrite: bool = False, progress: ProgressFn | None = None, batch: int = 8) -> BuildResult:
    """Build (or find) the cache of ``producer`` over ``source`` under ``priors_root``."""
    t0 = time.perf_counter()
    seq = sequence_identity(source)
    key = {"format": FORMAT_VERSION, "kind": producer.kind, "sequence": seq, **producer.key()}
    digest = cache_hash(key)
    final = cache_dir_for(Path(priors_root), producer.kind, digest)
    root = Path(priors_root)
    created = [d for d in (root, root.parent, root.parent.parent) if not d.exists()]
    root.mkdir(parents=True, exist_ok=True)
    try:
        # one writer per cache (gsffkit.locks); a second one (runs of one sequence started
        # together) waits for it and then finds the cache complete
        with entry_lock(final, what="prior cache", wait=True):
            return _build(producer, source, key, seq, digest, final, resume=resume, overwrite=overwrite,
                          progress=progress, batch=batch, t0=t0)
    except GsffError:
        for d in created:  # folders made for a cache that was refused
            with contextlib.suppress(OSError):
                d.rmdir()
        raise


def _build(producer: Producer, source: FrameSource, key: dict[str, Any], seq: dict[str, Any], digest: str,
           final: Path, *,
           resume: bool, overwrite: bool, progress: ProgressFn | None, batch: int, t0: float) -> BuildResult:
    if (final / MANIFEST).is_file() and not overwrite:
        manifest = read_manifest(final)
        log.info("priors %s: cached (%s)", producer.kind, final)
        return BuildResult(final, producer.kind, 0, len(manifest["frames"]), True, time.perf_counter() - t0)
    partial = final.with_name(f".{final.name}.partial")
    if partial.exists() and not resume:
        shutil.rmtree(partial)
    plan = producer.plan()
    producer.prepare()  # model loading, input validation: before anything is written
    fresh = not partial.exists()
    partial.mkdir(parents=True, exist_ok=True)
    computed = 0
    try:
        atomic_write_text(partial / "key.json", json.dumps(key, indent=1, sort_keys=True, default=str))
        names, emb, encoder = producer.vocabulary()
        emb16 = (np.zeros((len(names), 0), np.float16) if emb is None else np.asarray(emb, np.float16))
        atomic_write_bytes(partial / VOCAB_FILE, _npz_bytes(names=np.array(names, dtype=str), embeddings=emb16))
        extra_files = [VOCAB_FILE]
        basis = getattr(producer, "basis", None)
        if callable(basis) and basis() is not None:
            mean, b = basis()
            atomic_write_bytes(partial / BASIS_FILE, _npz_bytes(mean=np.asarray(mean, np.float32),
                                                                basis=np.asarray(b, np.float32)))
            extra_files.append(BASIS_FILE)
        todo = [pos for pos, has in plan if has and not _usable(partial / frame_file(pos))]
        done_before = sum(1 for _, has in plan if has) - len(todo)
        if not fresh and done_before:
            log.info("priors %s: resuming, %d frames already in %s", producer.kind, done_before, partial)
        total = len(todo)
        for start in range(0, total, batch):
            chunk = todo[start:start + batch]
            for pos, prior in producer.compute(chunk):
                write_frame(partial, pos, prior)
                computed += 1
                report(progress, "priors", computed, total)
        table = frame_table(source)
        frames = []
        for pos, has in plan:
            row = {"position": pos, "index": table[pos]["index"], "file": None}
            if has:
                p = partial / frame_file(pos)
                row["file"] = frame_file(pos)
                row["sha256"] = sha256_file(p)
                if producer.output != "dense":
                    with np.load(p, allow_pickle=False) as z:
                        row["masks"] = int(len(z["labels"]))
            frames.append(row)
        manifest = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "kind": producer.kind, "output": producer.output,
            "hash": digest, "key": key, "sequence": seq, "every": int(getattr(producer, "every", 1)),
            **producer.meta(), "vocabulary": {"names": list(names), "encoder": encoder,
                                              "dim": int(emb16.shape[1])},
            "files": {name: sha256_file(partial / name) for name in extra_files},
            "frames": frames, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "build_seconds": round(time.perf_counter() - t0, 3),
        }
        atomic_write_text(partial / MANIFEST, json.dumps(manifest, indent=1))
        (partial / "key.json").unlink()
        if final.exists():
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(partial, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(partial, final)
    except GsffError:
        shutil.rmtree(partial, ignore_errors=True)  # bad input: nothing half-written stays
        raise
    seconds = time.perf_counter() - t0
    log.info("priors %s: %d frames computed in %.1f s -> %s", producer.kind, computed, seconds, final)
    return BuildResult(final, producer.kind, computed, sum(1 for _, h in plan if h), False, seconds)


def _usable(path: Path) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            z.files  # noqa: B018 - reads the zip directory
        return True
    except (OSError, ValueError, EOFError):
        return False


# ----------------------------------------------------------------------------- reading
def read_manifest(folder: str | Path) -> dict[str, Any]:
    folder = Path(folder)
    p = folder / MANIFEST
    if not p.is_file():
        raise PriorError("not a prior cache: manifest.json missing" + where(path=folder))
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise PriorError(f"prior cache manifest is not valid JSON: {exc}" + where(path=p)) from None
    if m.get("format") != FORMAT or m.get("output") not in OUTPUTS:
        raise PriorError("not a gsffkit prior cache manifest" + where(path=p))
    if int(m.get("format_version", 0)) > FORMAT_VERSION:
        raise PriorError(f"prior cache format {m.get('format_version')} is newer than this gsffkit reads "
                         f"({FORMAT_VERSION})" + where(path=p))
    return m


class CachedPriors:
    """A PriorSource over a cache folder, resampled to ``size`` = (W, H) (None: as stored).

    kind "labels" (gt, noisy, sparse): ``PriorFrame.labels`` int32, ignore pixels as 0 (void).
    kind "features" (text, oracle-text): ``features`` HxWxM float32 where each pixel holds its
    mask's label embedding, ``confidence`` the mask's score (0 where no mask), ``vocabulary``.
    Dense caches (features kind): the stored maps, decompressed, at their own resolution (the
    engine resamples them), confidence None. A frame without its own prior gets the nearest prior frame by index (ties:
    the earlier); a listed frame without a prior (sparse) gets None.
    """

    def __init__(self, folder: str | Path, size: tuple[int, int] | None = None, *,
                 expect_sequence: dict[str, Any] | None = None):
        self.path = Path(folder)
        self.manifest = read_manifest(self.path)
        m = self.manifest
        if expect_sequence is not None:
            check_sequence(m, expect_sequence, self.path)
        self.provider = m["kind"]
        self.output = m["output"]
        self.kind = "labels" if self.output == "labels" else "features"
        self.size = tuple(size) if size else None
        self.num_classes = int(m.get("num_classes", 0)) if self.kind == "labels" else 0
        with np.load(self.path / VOCAB_FILE, allow_pickle=False) as z:
            names = tuple(str(x) for x in z["names"])
            emb = z["embeddings"].astype(np.float32)
        self.class_names = names
        enc = m["vocabulary"].get("encoder", "")
        self.vocabulary: Vocabulary | None = Vocabulary(names, emb, enc) if emb.shape[1] and names else None
        self._basis = None
        if self.output == "dense":
            self.feature_dim = int(m["feature_dim"])
            if (self.path / BASIS_FILE).is_file():
                with np.load(self.path / BASIS_FILE, allow_pickle=False) as z:
                    self._basis = (z["mean"].astype(np.float32), z["basis"].astype(np.float32))
        else:
            self.feature_dim = int(emb.shape[1]) if self.kind == "features" else 0
        self._frames = sorted(m["frames"], key=lambda r: r["index"])
        self._indices = [int(r["index"]) for r in self._frames]

    def __repr__(self) -> str:
        return f"CachedPriors({self.provider}, {self.path.name}, {len(self._frames)} frames)"

    def entry(self, index: int) -> dict[str, Any] | None:
        """The manifest row serving frame ``index`` (its own or the nearest), or None."""
        if not self._indices:
            return None
        k = bisect.bisect_left(self._indices, index)
        if k < len(self._indices) and self._indices[k] == index:
            return self._frames[k]
        cands = [j for j in (k - 1, k) if 0 <= j < len(self._indices)]
        best = min(cands, key=lambda j: (abs(self._indices[j] - index), self._indices[j]))
        return self._frames[best]

    def get(self, index: int) -> PriorFrame | None:
        row = self.entry(index)
        if row is None or not row.get("file"):
            return None
        with np.load(self.path / row["file"], allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if self.output == "dense":
            feats = arrays["features"].astype(np.float32)
            if self._basis is not None:
                mean, basis = self._basis
                feats = feats @ basis + mean
            return PriorFrame(index=index, features=np.ascontiguousarray(feats, np.float32))
        ids = self._resize_ids(arrays["mask_ids"])
        if self.kind == "labels":
            lut = np.concatenate([[0], arrays["labels"]]).astype(np.int32)
            return PriorFrame(index=index, labels=lut[ids.astype(np.int64) + 1])
        emb = self.vocabulary.embeddings if self.vocabulary is not None else None
        table = np.concatenate([np.zeros((1, emb.shape[1]), np.float32), emb[arrays["labels"]]])
        score = np.concatenate([[0.0], arrays["scores"]]).astype(np.float32)
        k = ids.astype(np.int64) + 1
        return PriorFrame(index=index, features=table[k], confidence=score[k])

    def _resize_ids(self, ids: np.ndarray) -> np.ndarray:
        ids = ids.astype(np.int32)
        if self.size is None or (ids.shape[1], ids.shape[0]) == self.size:
            return ids
        import cv2

        return cv2.resize(ids, self.size, interpolation=cv2.INTER_NEAREST)


def check_sequence(manifest: dict[str, Any], expect: dict[str, Any], path: Path) -> None:
    """A cache is only valid for the sequence it was built from (same content id)."""
    got = manifest.get("sequence", {})
    if got.get("id") != expect.get("id"):
        raise PriorError(f"prior cache was built for sequence {got.get('dataset')}/{got.get('name')} "
                         f"(id {str(got.get('id'))[:12]}), not {expect.get('dataset')}/{expect.get('name')} "
                         f"(id {str(expect.get('id'))[:12]})" + where(path=path, param="priors"))


# ----------------------------------------------------------------------------- listing + checking
@dataclass(frozen=True)
class CacheSummary:
    path: Path
    kind: str
    output: str
    frames: int
    size_bytes: int
    manifest: dict[str, Any] = field(repr=False, default_factory=dict)


def list_caches(priors_root: str | Path) -> list[CacheSummary]:
    """Complete caches under ``priors/<dataset>/<name>/`` (partial folders are hidden)."""
    root = Path(priors_root)
    out = []
    if not root.is_dir():
        return out
    for d in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        with contextlib.suppress(PriorError):
            m = read_manifest(d)
            size = sum(p.stat().st_size for p in d.rglob("*") if p.is_file())
            out.append(CacheSummary(d, m["kind"], m["output"], sum(1 for r in m["frames"] if r.get("file")), size, m))
    return out


@dataclass(frozen=True)
class CacheCheck:
    path: Path
    ok: bool
    frames: int
    problems: tuple[str, ...] = ()


def verify_cache(folder: str | Path, expect_sequence: dict[str, Any] | None = None) -> CacheCheck:
    """Re-hash every file against the manifest and load every frame; problems as one-liners."""
    folder = Path(folder)
    problems: list[str] = []
    try:
        m = read_manifest(folder)
    except PriorError as exc:
        return CacheCheck(folder, False, 0, (str(exc),))
    if expect_sequence is not None:
        try:
            check_sequence(m, expect_sequence, folder)
        except PriorError as exc:
            problems.append(str(exc))
    for name, digest in m.get("files", {}).items():
        p = folder / name
        if not p.is_file():
            problems.append(f"{name} is missing")
        elif sha256_file(p) != digest:
            problems.append(f"{name}: sha256 differs from the manifest")
    n = 0
    for row in m["frames"]:
        if not row.get("file"):
            continue
        p = folder / row["file"]
        if not p.is_file():
            problems.append(f"{row['file']} is missing (frame {row['index']})")
        elif sha256_file(p) != row.get("sha256"):
            problems.append(f"{row['file']}: sha256 differs from the manifest (frame {row['index']})")
        elif not _usable(p):
            problems.append(f"{row['file']}: not a readable .npz (frame {row['index']})")
        else:
            n += 1
    return CacheCheck(folder, not problems, n, tuple(problems))


__all__ = ["BuildResult", "CacheCheck", "CacheSummary", "CachedPriors", "DenseFrame", "MaskFrame", "Producer",
           "build_cache", "cache_hash", "check_sequence", "draw_masks", "frame_table", "list_caches",
           "masks_from_labels", "read_manifest", "sequence_identity", "verify_cache"]
