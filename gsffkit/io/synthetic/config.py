"""Options of the synthetic scene (:class:`SyntheticConfig`) with their ranges, the class names
and the generator-wide constants."""

from __future__ import annotations

from dataclasses import dataclass

from gsffkit.config import FieldError, bounded, check_fields
from gsffkit.errors import ConfigError, DatasetError, where

SCENE_VERSION = 1
"""Version of the generator; bump when the same (name, seed, config) would render differently."""

DEPTH_SCALE = 5000.0
"""Depth units per metre of the quantised depth (TUM's 5000: uint16 covers 13.1 m)."""

CLASS_NAMES: tuple[str, ...] = (
    "void", "wall", "floor", "ceiling", "table", "chair", "monitor", "bed", "cabinet",
    "shelf", "sofa", "lamp", "trash_bin", "ball", "picture", "rug",
)
"""Class names by id; index 0 is void (no label)."""

_C = {name: i for i, name in enumerate(CLASS_NAMES)}


class SyntheticFrameIndexError(DatasetError, IndexError):
    """Frame index out of range (both a DatasetError and an IndexError, so iteration works)."""


@dataclass(frozen=True)
class SyntheticConfig:
    """Options of the synthetic scene; every field can be set as ``open_synthetic(name, key=v)``
    or ``gsffkit ingest synthetic/<name> -o key=value``."""

    name: str = "room"
    """Scene name (default "room"); the layout, colours and trajectory jitter derive from
    crc32(name) (stable across runs and machines, unlike Python's hash())."""
    seed: int = 0
    """Extra seed (default 0) mixed with crc32(name): same (name, seed) -> identical frames."""
    width: int = bounded(320, ge=8, le=8192)
    """Image width in pixels (default 320: a quarter of TUM's 640x480 area, fast on CPU); 8..8192
    (our bounds)."""
    height: int = bounded(240, ge=8, le=8192)
    """Image height in pixels (default 240); 8..8192 (our bounds)."""
    num_frames: int = bounded(100, ge=1)
    """Number of frames (default 100 = one closed loop of ~1.5 m and ~70 deg at speed 1;
    our measurement: long enough for a loop revisit, short enough for a CPU run in minutes)."""
    hfov_deg: float = bounded(65.0, ge=10, le=150)
    """Horizontal field of view in degrees (default 65, between TUM's ~63 and Replica's ~90);
    used when ``fx`` is None; 10..150 (our bounds)."""
    fx: float | None = bounded(None, gt=0)
    """Focal length in pixels (default None: (width/2) / tan(hfov_deg/2) = 251.2 at 320 px)."""
    fy: float | None = bounded(None, gt=0)
    """Vertical focal length (default None: equal to fx, square pixels)."""
    cx: float | None = bounded(None, ge=0)
    """Principal point x (default None: width/2, the image centre under gsffkit's
    pixel-centre-at-u+0.5 convention)."""
    cy: float | None = bounded(None, ge=0)
    """Principal point y (default None: height/2)."""
    fps: float = bounded(30.0, gt=0)
    """Frame rate for timestamps index/fps (default 30 Hz, like TUM and Kinect)."""
    speed: float = bounded(1.0, gt=0, le=10)
    """Trajectory speed multiplier (default 1.0: mean 1.5 cm and 0.7 deg per frame, max 2.1 cm
    and 1.0 deg, our measurement; TUM fr1_desk at 30 Hz: ~1.4 cm and ~0.8 deg); 2.0 halves
    the frames per loop; at most 10 (our bound)."""
    room_size: tuple[float, float, float] = (4.0, 3.0, 2.6)
    """Room length (x, viewing direction), width (y) and height (z) in metres (default
    4 x 3 x 2.6, a small bedroom/office); within [3.6..10] x [2.8..10] x [2.3..5] (our bounds)."""
    depth_noise_std: float = bounded(0.0, ge=0)
    """Std of additive Gaussian depth noise in metres before quantisation (default 0: exact
    depth; ~0.002-0.01 mimics a structured-light sensor at 1-3 m)."""
    clearance: float = bounded(0.5, ge=0, le=0.8)
    """Minimum distance from the camera path to any surface in metres (default 0.5; the
    layout is re-drawn until it holds); at most 0.8 (our bound)."""
    antialias: bool = True
    """Average 2x2 sub-pixel colour samples where a pixel's neighbourhood changes surface
    (default True: ~15% of pixels; camera-like edges that a splatting map can reproduce;
    depth and labels are always the pixel-centre sample)."""
    cache_frames: int = bounded(16, ge=0)
    """Rendered frames kept in an LRU cache (default 16, ~1.5 MB each at 320x240)."""

    def __post_init__(self) -> None:
        where_ = "synthetic/" + self.name
        if not self.name or "/" in self.name:
            raise ConfigError(f"synthetic scene: name must be a non-empty word without '/', got {self.name!r}"
                              + where(path=where_, param="name"))
        try:
            check_fields(self)
        except FieldError as exc:
            raise exc.within(path=where_) from None
        if len(self.room_size) != 3:
            raise ConfigError(f"synthetic scene: room_size needs 3 values (L, W, H), got {self.room_size!r}"
                              + where(path=where_, param="room_size"))
        L, W, H = self.room_size
        if not (3.6 <= L <= 10 and 2.8 <= W <= 10 and 2.3 <= H <= 5):
            raise ConfigError(f"synthetic scene: room_size must be within [3.6..10] x [2.8..10] x [2.3..5] m, got "
                              f"{self.room_size!r}" + where(path=where_, param="room_size"))
