"""Options of the synthetic scene (:class:`SyntheticConfig`) and their validation, the class
names and the generator-wide constants."""

from __future__ import annotations

import math
from dataclasses import dataclass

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
    width: int = 320
    """Image width in pixels (default 320: a quarter of TUM's 640x480 area, fast on CPU)."""
    height: int = 240
    """Image height in pixels (default 240)."""
    num_frames: int = 100
    """Number of frames (default 100 = one closed loop of ~1.5 m and ~70 deg at speed 1;
    our measurement: long enough for a loop revisit, short enough for a CPU run in minutes)."""
    hfov_deg: float = 65.0
    """Horizontal field of view in degrees (default 65, between TUM's ~63 and Replica's ~90);
    used when ``fx`` is None."""
    fx: float | None = None
    """Focal length in pixels (default None: (width/2) / tan(hfov_deg/2) = 251.2 at 320 px)."""
    fy: float | None = None
    """Vertical focal length (default None: equal to fx, square pixels)."""
    cx: float | None = None
    """Principal point x (default None: width/2, the image centre under gsffkit's
    pixel-centre-at-u+0.5 convention)."""
    cy: float | None = None
    """Principal point y (default None: height/2)."""
    fps: float = 30.0
    """Frame rate for timestamps index/fps (default 30 Hz, like TUM and Kinect)."""
    speed: float = 1.0
    """Trajectory speed multiplier (default 1.0: mean 1.5 cm and 0.7 deg per frame, max 2.1 cm
    and 1.0 deg, our measurement; TUM fr1_desk at 30 Hz: ~1.4 cm and ~0.8 deg); 2.0 halves
    the frames per loop."""
    room_size: tuple[float, float, float] = (4.0, 3.0, 2.6)
    """Room length (x, viewing direction), width (y) and height (z) in metres (default
    4 x 3 x 2.6, a small bedroom/office)."""
    depth_noise_std: float = 0.0
    """Std of additive Gaussian depth noise in metres before quantisation (default 0: exact
    depth; ~0.002-0.01 mimics a structured-light sensor at 1-3 m)."""
    clearance: float = 0.5
    """Minimum distance from the camera path to any surface in metres (default 0.5; the
    layout is re-drawn until it holds)."""
    antialias: bool = True
    """Average 2x2 sub-pixel colour samples where a pixel's neighbourhood changes surface
    (default True: ~15% of pixels; camera-like edges that a splatting map can reproduce;
    depth and labels are always the pixel-centre sample)."""
    cache_frames: int = 16
    """Rendered frames kept in an LRU cache (default 16, ~1.5 MB each at 320x240)."""


def _validate(cfg: SyntheticConfig) -> None:
    def bad(param, msg):
        raise ConfigError(f"synthetic scene: {msg}{where(path='synthetic/' + cfg.name, param=param)}")

    if not cfg.name or "/" in cfg.name:
        bad("name", f"name must be a non-empty word without '/', got {cfg.name!r}")
    if not (8 <= cfg.width <= 8192) or not (8 <= cfg.height <= 8192):
        bad("width/height", f"image size must be 8..8192 px, got {cfg.width}x{cfg.height}")
    if cfg.num_frames < 1:
        bad("num_frames", f"num_frames must be >= 1, got {cfg.num_frames}")
    if not (10.0 <= cfg.hfov_deg <= 150.0):
        bad("hfov_deg", f"hfov_deg must be in [10, 150], got {cfg.hfov_deg}")
    for key in ("fx", "fy"):
        v = getattr(cfg, key)
        if v is not None and not (v > 0 and math.isfinite(v)):
            bad(key, f"{key} must be a positive number, got {v}")
    if not (cfg.fps > 0 and math.isfinite(cfg.fps)):
        bad("fps", f"fps must be positive, got {cfg.fps}")
    if not (0 < cfg.speed <= 10):
        bad("speed", f"speed must be in (0, 10], got {cfg.speed}")
    if len(cfg.room_size) != 3:
        bad("room_size", f"room_size needs 3 values (L, W, H), got {cfg.room_size!r}")
    L, W, H = cfg.room_size
    if not (3.6 <= L <= 10 and 2.8 <= W <= 10 and 2.3 <= H <= 5):
        bad("room_size", f"room_size must be within [3.6..10] x [2.8..10] x [2.3..5] m, got {cfg.room_size!r}")
    if not (cfg.depth_noise_std >= 0 and math.isfinite(cfg.depth_noise_std)):
        bad("depth_noise_std", f"depth_noise_std must be >= 0, got {cfg.depth_noise_std}")
    if not (0 <= cfg.clearance <= 0.8):
        bad("clearance", f"clearance must be in [0, 0.8] m, got {cfg.clearance}")
    if cfg.cache_frames < 0:
        bad("cache_frames", f"cache_frames must be >= 0, got {cfg.cache_frames}")
