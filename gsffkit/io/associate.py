"""Timestamp association of colour, depth and pose streams (TUM RGB-D and plain folders).

Two methods, both measured against the anchors (reference/anchors.md section 1.1):

``slam80ms`` (MonoGS, SplaTAM, Gaussian-SLAM)
    For each colour stamp t take the nearest depth stamp and the nearest pose stamp; keep the
    frame when both are within ``max_dt`` (strictly less, default 0.08 s). Not one-to-one: a
    depth image or pose may serve several colour frames. Then a frame-rate filter keeps a frame
    only if it is more than ``1 / frame_rate`` (default 1/32 s) after the last kept frame; the
    first associated frame is always kept.

``tum20ms`` (the benchmark's own ``associate.py``)
    Greedy one-to-one matching: all pairs with ``|a - (b + offset)| < max_difference``
    (default 0.02 s, offset 0) sorted by the difference, taken while both are unused. Colour is
    matched to depth this way, then the matched colour stamps to the poses the same way.

An association with no match at all raises :class:`~gsffkit.errors.SyncError` naming the two
streams and ``max_dt``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gsffkit.errors import SyncError, where

log = logging.getLogger(__name__)

METHODS = ("slam80ms", "tum20ms")
# method: (default max_dt in s, source)
DEFAULT_MAX_DT = {
    "slam80ms": 0.08,  # MonoGS utils/dataset.py L58-75, SplaTAM tum.py L50-67
    "tum20ms": 0.02,  # TUM associate.py --max_difference default
}
DEFAULT_FRAME_RATE = 32.0  # MonoGS / SplaTAM frame_rate=32 filter


@dataclass(frozen=True)
class Association:
    """Which sample of each stream makes up each kept frame.

    ``rgb``, ``depth`` [F] int64 indices into the colour and depth streams; ``pose`` [F] into
    the pose stream, or None without poses. ``dropped`` lists (colour index, reason) for colour
    samples that did not become frames, in colour order.
    """

    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray | None
    dropped: tuple[tuple[int, str], ...]
    method: str
    max_dt: float

    def __len__(self) -> int:
        return len(self.rgb)


def nearest(ref: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp, the index of the nearest ``ref`` stamp and |difference|.

    Ties go to the earlier reference sample (as ``np.argmin`` does on a sorted stream).
    """
    ref = np.asarray(ref, np.float64)
    query = np.asarray(query, np.float64)
    order = np.argsort(ref, kind="stable")
    r = ref[order]
    pos = np.searchsorted(r, query)
    lo = np.clip(pos - 1, 0, len(r) - 1)
    hi = np.clip(pos, 0, len(r) - 1)
    dlo = np.abs(r[lo] - query)
    dhi = np.abs(r[hi] - query)
    pick = np.where(dhi < dlo, hi, lo)
    return order[pick], np.minimum(dlo, dhi)


def greedy_pairs(a: np.ndarray, b: np.ndarray, max_difference: float = 0.02,
                 offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """TUM's one-to-one greedy matching; returns (index into a, index into b) sorted by a."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64) + offset
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # Candidate pairs only within the window (b sorted), so this stays O(N log N + pairs).
    order = np.argsort(b, kind="stable")
    bs = b[order]
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(a)), counts)
    starts = np.repeat(lo, counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    ib_sorted = starts + within
    diff = np.abs(a[ia] - bs[ib_sorted])
    keep = diff < max_difference
    ia, ib, diff = ia[keep], order[ib_sorted[keep]], diff[keep]
    # TUM sorts (diff, a, b) tuples: smallest difference first, ties by the stamps.
    sel = np.lexsort((b[ib], a[ia], diff))
    used_a = np.zeros(len(a), bool)
    used_b = np.zeros(len(b), bool)
    out_a, out_b = [], []
    for k in sel:
        i, j = ia[k], ib[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            out_a.append(i)
            out_b.append(j)
    out_a = np.asarray(out_a, np.int64)
    out_b = np.asarray(out_b, np.int64)
    s = np.argsort(out_a, kind="stable")
    return out_a[s], out_b[s]


def greedy_pairs_reference(a, b, max_difference: float = 0.02, offset: float = 0.0) -> list[tuple[int, int]]:
    """The slow reference of :func:`greedy_pairs`: the TUM benchmark's documented algorithm
    transcribed literally (every pair within the window, sorted by difference, taken greedily
    one-to-one), O(N * M). Returns sorted (index into a, index into b) pairs. For tests and
    benchmarks only."""
    cands = sorted((abs(x - (y + offset)), ia, ib) for ia, x in enumerate(a)
                   for ib, y in enumerate(b) if abs(x - (y + offset)) < max_difference)
    used_a, used_b, out = set(), set(), []
    for _, ia, ib in cands:
        if ia not in used_a and ib not in used_b:
            used_a.add(ia)
            used_b.add(ib)
            out.append((ia, ib))
    return sorted(out)


def _no_match(a: str, b: str, max_dt: float, path, method: str) -> SyncError:
    return SyncError(f"no '{a}' stamp has a '{b}' stamp within max_dt={max_dt:g} s ({method})"
                     f"{where(path, param='max_dt')}")


def associate_slam80ms(rgb_ts, depth_ts, pose_ts=None, max_dt: float = 0.08,
                       frame_rate: float = DEFAULT_FRAME_RATE, names=("rgb", "depth", "pose"),
                       path=None) -> Association:
    """MonoGS/SplaTAM association (nearest within ``max_dt``, then the frame-rate filter)."""
    rgb_ts = np.asarray(rgb_ts, np.float64)
    if len(rgb_ts) == 0 or len(depth_ts) == 0:
        raise _no_match(names[0], names[1], max_dt, path, "slam80ms")
    j, dj = nearest(depth_ts, rgb_ts)
    ok_d = dj < max_dt
    if not ok_d.any():
        raise _no_match(names[0], names[1], max_dt, path, "slam80ms")
    reasons: dict[int, str] = {int(i): f"no {names[1]} within {max_dt:g} s" for i in np.flatnonzero(~ok_d)}
    ok = ok_d
    k = None
    if pose_ts is not None:
        if len(pose_ts) == 0:
            raise _no_match(names[0], names[2], max_dt, path, "slam80ms")
        k, dk = nearest(pose_ts, rgb_ts)
        ok_p = dk < max_dt
        if not (ok_d & ok_p).any():
            raise _no_match(names[0], names[2], max_dt, path, "slam80ms")
        for i in np.flatnonzero(ok_d & ~ok_p):
            reasons[int(i)] = f"no {names[2]} within {max_dt:g} s"
        ok = ok_d & ok_p
    cand = np.flatnonzero(ok)
    kept = [cand[0]]
    period = 1.0 / frame_rate if frame_rate and frame_rate > 0 else 0.0
    for i in cand[1:]:
        if rgb_ts[i] - rgb_ts[kept[-1]] > period:
            kept.append(i)
        else:
            reasons[int(i)] = f"frame-rate filter: within 1/{frame_rate:g} s of the previous frame"
    kept = np.asarray(kept, np.int64)
    return Association(
        rgb=kept, depth=j[kept].astype(np.int64), pose=None if k is None else k[kept].astype(np.int64),
        dropped=tuple(sorted(reasons.items())), method="slam80ms", max_dt=float(max_dt),
    )


def associate_tum20ms(rgb_ts, depth_ts, pose_ts=None, max_dt: float = 0.02, offset: float = 0.0,
                      names=("rgb", "depth", "pose"), path=None) -> Association:
    """Official TUM greedy one-to-one association (rgb-depth, then the matches to the poses)."""
    rgb_ts = np.asarray(rgb_ts, np.float64)
    ia, ib = greedy_pairs(rgb_ts, depth_ts, max_dt, offset)
    if len(ia) == 0:
        raise _no_match(names[0], names[1], max_dt, path, "tum20ms")
    reasons: dict[int, str] = {}
    matched = np.zeros(len(rgb_ts), bool)
    matched[ia] = True
    for i in np.flatnonzero(~matched):
        reasons[int(i)] = f"no unused {names[1]} within {max_dt:g} s"
    pose = None
    if pose_ts is not None:
        pa, pb = greedy_pairs(rgb_ts[ia], pose_ts, max_dt, 0.0)
        if len(pa) == 0:
            raise _no_match(names[0], names[2], max_dt, path, "tum20ms")
        has = np.zeros(len(ia), bool)
        has[pa] = True
        for i in ia[~has]:
            reasons[int(i)] = f"no unused {names[2]} within {max_dt:g} s"
        ia, ib, pose = ia[pa], ib[pa], pb
    return Association(rgb=ia, depth=ib, pose=pose, dropped=tuple(sorted(reasons.items())),
                       method="tum20ms", max_dt=float(max_dt))


def associate(method: str, rgb_ts, depth_ts, pose_ts=None, max_dt: float | None = None,
              frame_rate: float = DEFAULT_FRAME_RATE, offset: float = 0.0,
              names=("rgb", "depth", "pose"), path=None) -> Association:
    """Dispatch on ``method`` ('slam80ms' | 'tum20ms'); ``max_dt`` None = the method's default."""
    if method not in METHODS:
        raise SyncError(f"unknown association '{method}', expected one of {', '.join(METHODS)}"
                        f"{where(path, param='assoc')}")
    dt = DEFAULT_MAX_DT[method] if max_dt is None else float(max_dt)
    if method == "slam80ms":
        out = associate_slam80ms(rgb_ts, depth_ts, pose_ts, dt, frame_rate, names, path)
    else:
        out = associate_tum20ms(rgb_ts, depth_ts, pose_ts, dt, offset, names, path)
    log.info("associated %d/%d %s frames (%s, max_dt=%g s)", len(out), len(rgb_ts), names[0], method, dt)
    return out
