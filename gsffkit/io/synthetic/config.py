"""Options of the synthetic scene (:class:`SyntheticConfig`) with their ranges, the class names
and the generator-wide constants."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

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

    # -- harder variants (issue 14). Every default reproduces SCENE_VERSION 1's frames bit for bit.
    motion: Literal["smooth", "handheld"] = "smooth"
    """Camera motion kind (default "smooth": the sum-of-sinusoids loop above). "handheld" adds,
    seeded: a speed profile along the loop (0.55x..1.45x of the nominal speed: random
    accelerations), positional shake (cubic B-spline through random knots, std 4 mm every 5
    frames), rotational tremor (std 0.4 deg every 2 frames) and fast flicks (look 6-12 deg
    away and back within ~0.3 s, one per ~2 s). Measured at speed 1 (seeds 0-3, 300 frames,
    our measurement): 0.8-1.0 deg per frame mean, 1.3-1.9 p95, peaks 51-79 deg/s; 1.4-1.6 cm
    per frame mean, max 2.9 cm. Real hand-held Kinect motion for comparison: TUM fr1/desk
    23 deg/s mean (the TUM benchmark's table); fr1/rpy 2.9 deg per frame mean, 75 deg/s (the
    73 frames gsffkit's TUM reader associates from the 100 in ../shared/data, 25.7 Hz; our
    measurement); ``rotation_speed`` reaches rpy's range. Per-preset figures:
    benchmarks/results/synthetic_variants.md."""
    rotation_speed: float = bounded(1.0, gt=0, le=10)
    """Multiplier on the angular velocity only (default 1.0); the rotation of the camera is
    evaluated at ``rotation_speed`` times the loop phase of the translation, so angular rates
    scale by ``speed * rotation_speed`` and translational rates by ``speed``. speed 0.4 with
    rotation_speed 9 and motion "handheld" gives 0.6 cm and 2.6 deg per frame mean (p95 4.7,
    max 6.4 deg), close to TUM fr1/rpy through gsffkit's reader: 0.4 cm and 2.9 deg (p95 5.5,
    max 7.4; our measurement); at most 10 (our bound)."""
    exposure: Literal["fixed", "auto"] = "fixed"
    """Colour exposure (default "fixed": the rendered colour as is). "auto" mimics an auto-
    exposure camera (TUM's Kinect and 7-Scenes' both run auto exposure): per-frame affine
    colour c' = clip(a c + b, 0, 1) with a gain a in [0.6, 1.4] drifting (AR(1) on log a) and
    a bias b in [-0.08, 0.08], plus occasional steps (p = 0.02 per frame, 0.15-0.35 in log a);
    seeded, the same
    model as MonoGS's per-frame affine exposure (a, b). The ground truth (a, b) of every frame
    is ``SyntheticSource.exposure`` [N, 2] and ``info.extra["exposure"]`` (the store's
    manifest); frames themselves have no extras field. Novel views (``render``) stay at
    (1, 0)."""
    texture: Literal["rich", "low", "mixed"] = "rich"
    """Surface texture (default "rich": noise at three scales plus class patterns). "low":
    every surface keeps 12% of that variation and colours are desaturated to 35%: walls
    nearly uniform, few edges (like painted walls or the white-board parts of real rooms,
    where photometric tracking has little to hold on to). "mixed": walls, floor and ceiling
    low, furniture rich (the common case in offices)."""
    layout: Literal["room", "office", "corridor", "cluttered"] = "room"
    """Scene kind (default "room": the furnished bedroom/office of the geometry table).
    "office": a box 1.5 x 1.5 x 1 times ``room_size`` (6 x 4.5 x 2.6 m by default) with two
    rows of desks (monitors, chairs, lamps), shelves and cabinets along the side walls;
    "corridor": 2.5 x 0.7 x 1 times ``room_size`` (10 x 2.1 x 2.6 m), cabinets, shelves,
    bins and pictures along both walls, the camera walking 0.8 m along it and back while
    looking down its length; "cluttered": the room plus 10-16 extra small objects (balls,
    bins, boxes, chairs, lamps; each placed where it fits, 9-13 in practice) on the free floor.
    The same classes and names everywhere; the box is ``SyntheticSource.room_box``."""
    depth_noise: Literal["gaussian", "kinect"] = "gaussian"
    """Depth noise model (default "gaussian": additive N(0, depth_noise_std), 0 = exact).
    "kinect": a structured-light sensor as Khoshelham & Elberink 2012 model it: noise in
    disparity (std 0.061 px for f b = 580 px x 7.5 cm) so depth std grows as z^2 (1.4 mm at
    1 m), then disparity quantised to 1/8 px (depth steps 2.9 mm at 1 m, 4.6 cm at 4 m; their
    paper: ~7 cm at 5 m); total std z^2 / (f b) * sqrt(0.061^2 + 0.125^2 / 12) = 1.6 mm at 1 m,
    2.6 cm at 4 m. Requires depth_noise_std = 0."""
    depth_holes: float = bounded(0.0, ge=0, lt=0.9)
    """Fraction of valid depth pixels dropped (set to 0) in blobs (default 0). The blobs are
    anchored on surfaces (value noise at 0.25 m on the hit point, with a little per-frame
    jitter), like the dark or shiny patches a Kinect cannot see. TUM fr1/rpy's depth has 20-30%
    invalid pixels (24% mean: holes, edges and range together; our count over the 100 frames
    in ../shared/data), so 0.05-0.15 with edge_dropout and max_depth is in that range; below 0.9 (our
    bound)."""
    edge_dropout: bool = False
    """Invalidate depth at depth discontinuities (default False): where the inverse-depth step
    between 4-neighbours departs by more than 4% of the inverse depth from the steps beside it
    (so slanted planes never count), the farther pixel, dilated by one pixel: ~3-pixel invalid
    bands along object silhouettes like a Kinect's (projector-camera occlusion); ~5% of the
    pixels at 320x240 (our measurement)."""
    max_depth: float | None = bounded(None, gt=0)
    """Depth cut-off in metres (default None: no cut-off); larger measured depths become 0,
    like a sensor's range limit (Kinect v1: ~4-4.5 m, Microsoft's specification)."""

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
        for key, kinds in (("motion", ("smooth", "handheld")), ("exposure", ("fixed", "auto")),
                           ("texture", ("rich", "low", "mixed")),
                           ("layout", ("room", "office", "corridor", "cluttered")),
                           ("depth_noise", ("gaussian", "kinect"))):
            if getattr(self, key) not in kinds:
                raise ConfigError(f"synthetic scene: {key} must be one of {', '.join(kinds)}, got "
                                  f"{getattr(self, key)!r}" + where(path=where_, param=key))
        if self.depth_noise == "kinect" and self.depth_noise_std > 0:
            raise ConfigError("synthetic scene: depth_noise=kinect has its own noise model; leave depth_noise_std at 0"
                              + where(path=where_, param="depth_noise_std"))
        L, W, H = self.room_size
        if not (3.6 <= L <= 10 and 2.8 <= W <= 10 and 2.3 <= H <= 5):
            raise ConfigError(f"synthetic scene: room_size must be within [3.6..10] x [2.8..10] x [2.3..5] m, got "
                              f"{self.room_size!r}" + where(path=where_, param="room_size"))
