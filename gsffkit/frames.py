"""Views of a frame source as a run sees it: frame selection and resizing, used alike by the run
stage (which feeds the engine) and by evaluation (which must compare against the same pixels).

- ``parse_frames("A:B[:stride]", n)``: store positions, Python slice semantics (a bound past the
  store is an error).
- ``target_size(intrinsics, resolution, downscale)``: the (width, height) to resize to.
- ``resize_frame``: rgb with INTER_AREA, depth and labels with INTER_NEAREST (no blending across
  depth edges or label borders), intrinsics with :meth:`Intrinsics.resized` (SplaTAM's rule).
- :class:`ResizedSource` and :class:`ObservationSequence`: lazy views that apply the above.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from gsffkit.errors import ConfigError
from gsffkit.structures import Frame, FrameSource, Intrinsics, Observation


def parse_frames(spec: str | None, n: int) -> list[int]:
    """``A:B[:stride]`` (slice semantics, empty parts allowed) -> store positions. A bound past
    the store (``0:50`` of 12 frames) is an error, not cut to fit; open ends (``5:``) run to the
    last frame."""
    if spec is None or spec.strip() in ("", ":"):
        return list(range(n))
    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ConfigError(f"--frames {spec!r} must look like A:B or A:B:stride (param=frames)")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ConfigError(f"--frames {spec!r}: parts must be integers (param=frames)") from None
    if len(vals) == 3 and vals[2] is not None and vals[2] <= 0:
        raise ConfigError(f"--frames {spec!r}: stride must be positive (param=frames)")
    start, stop = vals[0], vals[1]
    # a slice would cut these silently; an open end ("5:") is how to ask for "to the last"
    if stop is not None and stop > n:
        asked = len(range(stop)[slice(*vals)])
        open_end = ":".join([parts[0].strip(), "", *parts[2:]])
        raise ConfigError(f"--frames {spec!r} reaches past the store: it asks for {asked} frames up to position "
                          f"{stop - 1}, but the store has {n} (positions 0..{n - 1}); leave the end open "
                          f"('{open_end}') for every frame to the last (param=frames)")
    if start is not None and start < -n:
        raise ConfigError(f"--frames {spec!r} reaches past the store: it asks for the last {-start} frames, but "
                          f"the store has {n} (param=frames)")
    out = list(range(n))[slice(*vals)]
    if not out:
        raise ConfigError(f"--frames {spec!r} selects no frame of {n} (param=frames)")
    return out


def parse_resolution(text: str) -> tuple[int, int]:
    """``"320x240"`` -> (320, 240)."""
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise ConfigError(f"--resolution {text!r} must look like WxH, e.g. 320x240 (param=resolution)") from None


def target_size(intr: Intrinsics, resolution: tuple[int, int] | None,
                downscale: float | None) -> tuple[int, int] | None:
    """(width, height) to resize to, or None to keep the stored size."""
    if resolution and downscale is not None:
        raise ConfigError("give --resolution or --downscale, not both (param=resolution)")
    if resolution:
        w, h = int(resolution[0]), int(resolution[1])
        if not (8 <= w <= 8192 and 8 <= h <= 8192):
            raise ConfigError(f"--resolution {w}x{h}: width and height must be in [8, 8192] (param=resolution)")
        return None if (w, h) == (intr.width, intr.height) else (w, h)
    if downscale is not None:
        if not downscale >= 1:  # NaN too
            raise ConfigError(f"--downscale {downscale} must be >= 1 (param=downscale)")
        w, h = int(round(intr.width / downscale)), int(round(intr.height / downscale))
        return None if (w, h) == (intr.width, intr.height) else (w, h)
    return None


def resize_frame(frame: Frame, size: tuple[int, int]) -> Frame:
    """``frame`` at ``size`` = (width, height); the frame itself when it already has that size."""
    w, h = size
    if (frame.intrinsics.width, frame.intrinsics.height) == (w, h):
        return frame
    import cv2

    rgb = cv2.resize(np.asarray(frame.rgb, np.float32), (w, h), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(np.asarray(frame.depth, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    labels = frame.labels
    if labels is not None:
        dt = np.asarray(labels).dtype
        labels = cv2.resize(np.asarray(labels).astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(dt)
    return dataclasses.replace(frame, rgb=rgb, depth=depth, labels=labels, intrinsics=frame.intrinsics.resized(w, h))


class ResizedSource:
    """A FrameSource view of ``source`` with every frame resized to ``size`` (None: as is)."""

    def __init__(self, source: FrameSource, size: tuple[int, int] | None):
        self.source = source
        self._size = size
        info = source.info
        self.info = info if size is None else dataclasses.replace(info, intrinsics=info.intrinsics.resized(*size))

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> Frame:
        f = self.source[i]
        return f if self._size is None else resize_frame(f, self._size)

    def __iter__(self):
        for f in self.source:
            yield f if self._size is None else resize_frame(f, self._size)


class ObservationSequence(Sequence[Observation]):
    """Lazy ``Sequence[Observation]`` over the selected positions of a source; the most
    recent frames are cached (tracking reads each frame once, mapping re-reads keyframes)."""

    def __init__(self, source: FrameSource, positions: Sequence[int], cache: int = 4):
        self._source = source
        self.positions = list(positions)
        self._cache: dict[int, Observation] = {}
        self._cache_size = cache
        self._timestamps: dict[int, float] = {}

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if i in self._cache:
            return self._cache[i]
        obs = self._source[self.positions[i]].observation()
        self._timestamps[i] = float(obs.timestamp)
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[i] = obs
        return obs

    def timestamp(self, i: int) -> float:
        """Timestamp of position ``i`` (read without resizing when not seen yet, e.g. after a resume)."""
        if i not in self._timestamps:
            raw = getattr(self._source, "source", self._source)
            self._timestamps[i] = float(raw[self.positions[i]].timestamp)
        return self._timestamps[i]
