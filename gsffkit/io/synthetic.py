"""The built-in synthetic scene: a procedural furnished room, raycast with Open3D.

``gsffkit ingest synthetic/<name>`` (or :func:`open_synthetic`) yields an RGB-D sequence with
exact ground truth (poses, depth, per-pixel class ids). It is the default scene of the demo,
the tests and the benchmarks, so it is built to be easy to track and map: view-consistent
texture with gradients at several scales, realistic hand-held motion (~1.5 cm and ~0.7 deg
per frame at 30 Hz, like TUM fr1_desk), a closed loop that revisits its start, and every
surface at least ``clearance`` (0.5 m) from the camera path.

World frame: metres, z up, the room is the box [0, L] x [0, W] x [0, H] (``room_size``,
default 4 x 3 x 2.6 m). The camera stays near the back wall (x ~ 0.85 m) and looks along +x
into the furnished half of the room; camera axes are OpenCV (x right, y down, z forward).

Scene (nominal placement; each object group slides by a seeded offset, see ``_layout``):

=====  ==========  ===============================================  ===================
 id    class       geometry                                         where
=====  ==========  ===============================================  ===================
 0     void        (rays that miss; never inside the closed room)   -
 1     wall        4 inward-facing walls                            room box
 2     floor       floor plane                                      z = 0
 3     ceiling     ceiling plane                                    z = H
 4     table       desk top + 4 legs (boxes)                        far wall, centre
 5     chair       seat, back, 4 legs (boxes)                       in front of the desk
 6     monitor     panel + neck + foot (boxes)                      on the desk
 7     bed         frame, mattress, pillow, headboard (boxes)       right wall (y = 0)
 8     cabinet     body box + top slab                              far-left corner
 9     shelf       2 sides + 3 boards (boxes), wall-mounted         left wall, above sofa
 10    sofa        seat, back, 2 arms (boxes)                       left wall (y = W)
 11    lamp        base, pole (cylinders), shade (cylinder)         on the desk
 12    trash_bin   cylinder                                         between bed and desk
 13    ball        2 spheres                                        on the floor / bed
 14    picture     2 thin boxes on walls                            far wall, right wall
 15    rug         thin box (8 mm)                                  floor, centre
=====  ==========  ===============================================  ===================

Texture (view-independent: a function of the world hit point, the class and the surface
normal only): class base colour (seeded jitter) x brightness from 3-octave value noise at
0.6 m / 0.15 m / 0.04 m plus class-specific sharp features (wallpaper stripes and a dado
rail, floor planks with gaps, ceiling tiles, wood grain, quilt checker, drawer gaps, beach-
ball octants, rug diamonds, ...), edges ramped over ~6 mm, times Lambertian shading from a
fixed light direction, clipped to [0.05, 0.95]. RGB is quantised to 1/255, depth (z along the
optical axis) to 1/5000 m, so a TUM-style store (uint16, depth_scale 5000) holds it exactly.

Determinism: everything derives from ``numpy.random.default_rng([crc32(name), seed])``; the
texture uses only IEEE-exact arithmetic (+, *, floor, no transcendental functions) and depth
is recomputed in float64 from the hit triangle's plane, so frames are bit-identical across
runs. Across machines only the triangle hit at an exact edge could differ (Embree's kernels
are ISA-dependent); poses use ``math.sin``/``math.cos`` (libm, last-ulp differences possible).
Bump ``SCENE_VERSION`` whenever the generated images change.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from gsffkit.errors import ConfigError, DatasetError, where
from gsffkit.structures import Frame, Intrinsics, SequenceInfo

log = logging.getLogger(__name__)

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

LOOP_FRAMES = 100
"""Frames per trajectory loop at ``speed`` 1.0 (the default sequence is one closed loop)."""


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


@dataclass(frozen=True)
class SceneObject:
    """One placed object (a group of primitives with one class)."""

    name: str
    class_id: int
    aabb_min: tuple[float, float, float]
    aabb_max: tuple[float, float, float]
    num_triangles: int


@dataclass(frozen=True)
class SceneMesh:
    """The scene as one triangle mesh (float64 vertices [V, 3], int32 triangles [T, 3],
    int32 class id per triangle [T], int32 object index per triangle [T])."""

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_class: np.ndarray
    triangle_object: np.ndarray


@dataclass(frozen=True)
class SyntheticView:
    """A rendered view: rgb float32 HxWx3 in [0, 1] (quantised to 1/255), depth float32 HxW
    metres (quantised to 1/5000, 0 where a ray missed), labels int32 HxW (0 = void)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


# --------------------------------------------------------------------------------------------
# Geometry: primitives -> triangles (float64), with per-triangle class / object / normal kind.

_FLAT, _SPHERE, _CYLINDER = 0, 1, 2  # how the shading normal is computed


@dataclass
class _Part:
    vertices: np.ndarray  # [V, 3] float64
    triangles: np.ndarray  # [T, 3] int64
    smooth: int  # _FLAT | _SPHERE | _CYLINDER (side triangles only for cylinders)
    centre: tuple[float, float, float]  # sphere centre or a point on the cylinder axis
    cap_mask: np.ndarray | None = None  # cylinders: True for cap triangles (flat)


def _box(lo, hi) -> _Part:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    t = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int64)
    c = tuple(0.5 * (np.asarray(lo) + np.asarray(hi)))
    return _Part(v, t, _FLAT, c)


def _cylinder(cx, cy, z0, z1, r0, r1=None, segments=40) -> _Part:
    """Vertical (truncated-cone when r1 != r0) cylinder with caps."""
    r1 = r0 if r1 is None else r1
    ang = 2.0 * np.pi * np.arange(segments) / segments
    ca, sa = np.cos(ang), np.sin(ang)
    bottom = np.stack([cx + r0 * ca, cy + r0 * sa, np.full(segments, z0)], 1)
    top = np.stack([cx + r1 * ca, cy + r1 * sa, np.full(segments, z1)], 1)
    v = np.concatenate([bottom, top, [[cx, cy, z0], [cx, cy, z1]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, j, segments + j], 1), np.stack([i, segments + j, segments + i], 1)])
    cb, ct = 2 * segments, 2 * segments + 1
    caps = np.concatenate([np.stack([np.full(segments, cb), j, i], 1),
                           np.stack([np.full(segments, ct), segments + i, segments + j], 1)])
    tris = np.concatenate([side, caps]).astype(np.int64)
    cap = np.zeros(len(tris), dtype=bool)
    cap[len(side):] = True
    return _Part(v, tris, _CYLINDER, (cx, cy, 0.5 * (z0 + z1)), cap)


def _sphere(c, r, rings=20, segments=40) -> _Part:
    th = np.pi * np.arange(1, rings) / rings  # polar angles without the poles
    ph = 2.0 * np.pi * np.arange(segments) / segments
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    ring = np.stack([c[0] + r * st * np.cos(ph), c[1] + r * st * np.sin(ph),
                     np.broadcast_to(c[2] + r * ct, (rings - 1, segments))], -1).reshape(-1, 3)
    v = np.concatenate([ring, [[c[0], c[1], c[2] + r], [c[0], c[1], c[2] - r]]])
    north, south = len(ring), len(ring) + 1
    tris = []
    for k in range(segments):
        k2 = (k + 1) % segments
        tris.append([north, k, k2])
        for a in range(rings - 2):
            p, q = a * segments, (a + 1) * segments
            tris.append([p + k, q + k, q + k2])
            tris.append([p + k, q + k2, p + k2])
        last = (rings - 2) * segments
        tris.append([south, last + k2, last + k])
    return _Part(v, np.asarray(tris, dtype=np.int64), _SPHERE, tuple(c))


def _room(L, W, H):
    """Walls, floor and ceiling as separate parts (the shading orients normals to the ray)."""
    quad = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)

    def rect(pts):
        return _Part(np.asarray(pts, dtype=np.float64), quad.copy(), _FLAT, tuple(np.mean(pts, 0)))

    floor = rect([[0, 0, 0], [L, 0, 0], [L, W, 0], [0, W, 0]])
    ceiling = rect([[0, 0, H], [0, W, H], [L, W, H], [L, 0, H]])
    walls = [rect([[0, 0, 0], [0, 0, H], [L, 0, H], [L, 0, 0]]),  # y = 0 (right)
             rect([[0, W, 0], [L, W, 0], [L, W, H], [0, W, H]]),  # y = W (left)
             rect([[0, 0, 0], [0, W, 0], [0, W, H], [0, 0, H]]),  # x = 0 (behind)
             rect([[L, 0, 0], [L, 0, H], [L, W, H], [L, W, 0]])]  # x = L (far)
    return walls, floor, ceiling


@dataclass
class _Group:
    name: str
    class_id: int
    parts: list[_Part]
    movable: bool = True  # takes the seeded offset
    # (dx, dy) half-ranges of the seeded offset in metres
    jitter: tuple[float, float] = (0.0, 0.0)
    check_overlap: bool = True


def _shift(part: _Part, d) -> _Part:
    d = np.asarray(d, dtype=np.float64)
    return dataclasses.replace(part, vertices=part.vertices + d, centre=tuple(np.asarray(part.centre) + d))


def _layout(L: float, W: float, H: float, rng: np.random.Generator) -> list[_Group]:
    """Furniture in the far half of the room (x >= ~1.9 m), which the camera looks into."""
    g: list[_Group] = []
    # desk against the far wall, centred in y
    dy0 = W / 2.0 - 1.65
    desk_y = (1.10 + dy0 + 0.0, 2.20 + dy0)
    desk_x = (L - 0.62, L - 0.04)
    top_z = (0.72, 0.76)
    legs = [_box((x, y, 0.0), (x + 0.05, y + 0.05, top_z[0]))
            for x in (desk_x[0] + 0.03, desk_x[1] - 0.08) for y in (desk_y[0] + 0.03, desk_y[1] - 0.08)]
    desk = [_box((desk_x[0], desk_y[0], top_z[0]), (desk_x[1], desk_y[1], top_z[1]))] + legs
    # on the desk: monitor and lamp move with it
    my = 0.5 * (desk_y[0] + desk_y[1]) - 0.1
    monitor = [_box((L - 0.30, my - 0.28, top_z[1] + 0.12), (L - 0.26, my + 0.28, top_z[1] + 0.45)),
               _box((L - 0.24, my - 0.03, top_z[1]), (L - 0.22, my + 0.03, top_z[1] + 0.14)),
               _box((L - 0.32, my - 0.11, top_z[1]), (L - 0.14, my + 0.11, top_z[1] + 0.015))]
    ly, lx = desk_y[1] - 0.17, L - 0.22
    lamp = [_cylinder(lx, ly, top_z[1], top_z[1] + 0.02, 0.08),
            _cylinder(lx, ly, top_z[1] + 0.02, top_z[1] + 0.40, 0.012, segments=16),
            _cylinder(lx, ly, top_z[1] + 0.36, top_z[1] + 0.52, 0.13, 0.08)]
    off = (rng.uniform(-0.03, 0.03), rng.uniform(-0.12, 0.12), 0.0)
    g.append(_Group("desk", _C["table"], [_shift(p, off) for p in desk], False))
    g.append(_Group("monitor", _C["monitor"], [_shift(p, off) for p in monitor], False, check_overlap=False))
    g.append(_Group("desk_lamp", _C["lamp"], [_shift(p, off) for p in lamp], False, check_overlap=False))
    # chair in front of the desk
    cx0, cy0 = desk_x[0] - 0.50, my - 0.22 + off[1]
    s = 0.44
    chair = [_box((cx0, cy0, 0.43), (cx0 + s, cy0 + s, 0.48)),
             _box((cx0 - 0.01, cy0, 0.48), (cx0 + 0.04, cy0 + s, 0.95))]
    chair += [_box((x, y, 0.0), (x + 0.04, y + 0.04, 0.43)) for x in (cx0, cx0 + s - 0.04) for y in (cy0, cy0 + s - 0.04)]
    g.append(_Group("chair", _C["chair"], chair, True, (0.06, 0.06)))
    # bed along the right wall (y = 0), headboard at the far wall
    bed = [_box((L - 2.00, 0.05, 0.0), (L - 0.06, 0.98, 0.30)),
           _box((L - 1.97, 0.08, 0.30), (L - 0.09, 0.95, 0.48)),
           _box((L - 0.55, 0.20, 0.48), (L - 0.15, 0.83, 0.60)),
           _box((L - 0.06, 0.05, 0.0), (L - 0.02, 0.98, 0.95))]
    g.append(_Group("bed", _C["bed"], bed, True, (0.0, 0.0)))
    # cabinet in the far-left corner
    cab = [_box((L - 0.52, W - 0.58, 0.0), (L - 0.04, W - 0.04, 0.88)),
           _box((L - 0.54, W - 0.60, 0.88), (L - 0.03, W - 0.03, 0.92))]
    g.append(_Group("cabinet", _C["cabinet"], cab, True, (0.0, 0.04)))
    # sofa along the left wall (y = W)
    sx0, sx1 = L - 2.05, L - 0.85
    sofa = [_box((sx0, W - 0.80, 0.0), (sx1, W - 0.05, 0.42)),
            _box((sx0, W - 0.25, 0.42), (sx1, W - 0.05, 0.88)),
            _box((sx0 - 0.16, W - 0.80, 0.0), (sx0, W - 0.05, 0.62)),
            _box((sx1, W - 0.80, 0.0), (sx1 + 0.16, W - 0.05, 0.62))]
    g.append(_Group("sofa", _C["sofa"], sofa, True, (0.10, 0.0)))
    # wall shelf above the sofa
    hx0, hx1 = L - 1.85, L - 1.05
    shelf = [_box((hx0, W - 0.27, 1.15), (hx0 + 0.02, W - 0.005, 1.85)),
             _box((hx1 - 0.02, W - 0.27, 1.15), (hx1, W - 0.005, 1.85))]
    shelf += [_box((hx0, W - 0.27, z), (hx1, W - 0.005, z + 0.025)) for z in (1.15, 1.48, 1.82)]
    g.append(_Group("shelf", _C["shelf"], shelf, True, (0.10, 0.0)))
    # trash bin between bed and desk
    g.append(_Group("trash_bin", _C["trash_bin"], [_cylinder(L - 0.80, 1.18, 0.0, 0.36, 0.13, 0.15)], True, (0.05, 0.04)))
    # balls: one on the floor in the middle, one on the bed
    bx, by = L - 1.95, W / 2.0 - 0.30
    g.append(_Group("ball_floor", _C["ball"], [_sphere((bx, by, 0.14), 0.14)], True, (0.12, 0.20)))
    g.append(_Group("ball_bed", _C["ball"], [_sphere((L - 1.30, 0.50, 0.48 + 0.10), 0.10)], True, (0.25, 0.10),
                    check_overlap=False))
    # pictures on the far wall (above the desk) and the right wall (above the bed)
    g.append(_Group("picture_far", _C["picture"], [_box((L - 0.02, my - 0.55, 1.30), (L - 0.004, my + 0.35, 1.85))],
                    True, (0.0, 0.10), check_overlap=False))
    g.append(_Group("picture_right", _C["picture"], [_box((L - 1.75, 0.004, 1.15), (L - 0.95, 0.02, 1.65))],
                    True, (0.15, 0.0), check_overlap=False))
    # rug in the middle of the floor
    g.append(_Group("rug", _C["rug"], [_box((L - 2.60, W / 2.0 - 0.70, 0.0), (L - 1.30, W / 2.0 + 0.45, 0.008))],
                    True, (0.08, 0.08), check_overlap=False))
    for grp in g:
        if grp.movable and grp.jitter != (0.0, 0.0):
            d = (rng.uniform(-grp.jitter[0], grp.jitter[0]), rng.uniform(-grp.jitter[1], grp.jitter[1]), 0.0)
            grp.parts = [_shift(p, d) for p in grp.parts]
    return g


# --------------------------------------------------------------------------------------------
# Texture: value noise and class patterns, IEEE-exact arithmetic only.

def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Integer triple -> uniform [0, 1) float64 (a murmur3-style finaliser on uint64)."""
    m1, m2, m3 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9)
    f1, f2, s33 = np.uint64(0xFF51AFD7ED558CCD), np.uint64(0xC4CEB9FE1A85EC53), np.uint64(33)
    h = (ix.astype(np.uint64) * m1) ^ (iy.astype(np.uint64) * m2) ^ (iz.astype(np.uint64) * m3)
    h = h ^ np.uint64(salt & 0xFFFFFFFFFFFFFFFF)
    h = h ^ (h >> s33)
    h = h * f1
    h = h ^ (h >> s33)
    h = h * f2
    h = h ^ (h >> s33)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


@dataclass(frozen=True)
class _Lattice:
    """Seeded permutation (doubled to 512 entries) and lattice values for value noise; the
    pattern repeats every 256 cells (10 m at the finest 0.04 m cell)."""

    perm: np.ndarray  # [512] int32
    values: np.ndarray  # [256] float32 in [0, 1)

    @staticmethod
    def make(rng: np.random.Generator) -> "_Lattice":
        p = rng.permutation(256).astype(np.int32)
        return _Lattice(np.concatenate([p, p]), rng.random(256).astype(np.float32))


def _value_noise(p: np.ndarray, cell: float, lat: _Lattice) -> np.ndarray:
    """Smooth (C2, quintic fade) 3D value noise in [0, 1] with lattice spacing ``cell`` metres
    (Perlin's permutation hashing of the 8 cell corners). float32 in, float32 out."""
    q = p * np.float32(1.0 / cell) + np.float32(1024.0)
    i = np.floor(q)
    f = q - i
    u = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)
    i = i.astype(np.int32) & 255
    P, V = lat.perm, lat.values
    ix, iy, iz = i[:, 0], i[:, 1], i[:, 2]
    a = P[ix] + iy
    b = P[ix + 1] + iy
    aa, ab, ba, bb = P[a] + iz, P[a + 1] + iz, P[b] + iz, P[b + 1] + iz
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]

    def lerp(t, x0, x1):
        return x0 + t * (x1 - x0)

    z0 = lerp(uy, lerp(ux, V[P[aa]], V[P[ba]]), lerp(ux, V[P[ab]], V[P[bb]]))
    z1 = lerp(uy, lerp(ux, V[P[aa + 1]], V[P[ba + 1]]), lerp(ux, V[P[ab + 1]], V[P[bb + 1]]))
    return lerp(uz, z0, z1)


def _frac(x):
    return x - np.floor(x)


def _band(s: np.ndarray, period: float, width: float, edge: float = 0.012) -> np.ndarray:
    """Soft periodic band: 1 inside a ``width``-metre stripe every ``period`` metres, linear
    ramps of ``edge`` metres (the stripe sits mid-period so it never wraps)."""
    w = _frac(s / period) * period
    a = 0.5 * (period - width)
    b = a + width
    return np.clip((w - a) / edge + 0.5, 0.0, 1.0) * np.clip((b - w) / edge + 0.5, 0.0, 1.0)


def _bump(s: np.ndarray) -> np.ndarray:
    """Smooth periodic bump in [0, 1] with period 1 (16 w^2 (1-w)^2, C1)."""
    w = _frac(s)
    return 16.0 * w * w * (1.0 - w) * (1.0 - w)


_PALETTE = np.array([
    [0.00, 0.00, 0.00],  # void
    [0.80, 0.75, 0.64],  # wall: warm beige
    [0.66, 0.46, 0.30],  # floor: oak
    [0.90, 0.90, 0.87],  # ceiling: off-white
    [0.52, 0.34, 0.20],  # table: walnut
    [0.22, 0.32, 0.58],  # chair: blue
    [0.32, 0.34, 0.40],  # monitor: grey-blue
    [0.72, 0.24, 0.24],  # bed: red quilt
    [0.42, 0.56, 0.42],  # cabinet: sage green
    [0.78, 0.62, 0.42],  # shelf: pine
    [0.52, 0.44, 0.66],  # sofa: lavender
    [0.92, 0.80, 0.40],  # lamp: yellow
    [0.22, 0.58, 0.55],  # trash_bin: teal
    [0.95, 0.52, 0.14],  # ball: orange
    [0.60, 0.62, 0.74],  # picture
    [0.66, 0.28, 0.46],  # rug: magenta
], dtype=np.float64)


@dataclass(frozen=True)
class _Texture:
    palette: np.ndarray  # [K, 3]
    lattices: tuple[_Lattice, ...]  # big, mid, fine
    salt: int  # floor-plank hash
    light: np.ndarray  # [3] unit vector towards the light


def _albedo_pattern(p: np.ndarray, n: np.ndarray, cls: np.ndarray, centre: np.ndarray, tex: _Texture):
    """Brightness factor [N] (around 1) and a tint [N, 3] for hit points ``p`` of class ``cls``."""
    big = _value_noise(p, 0.6, tex.lattices[0]) - 0.5
    mid = _value_noise(p, 0.15, tex.lattices[1]) - 0.5
    fine = _value_noise(p, 0.05, tex.lattices[2]) - 0.5
    tint_n = big - 0.5 * mid
    b = 1.0 + 0.40 * big + 0.26 * mid + 0.06 * fine
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    feat = np.zeros(len(p))

    def at(name):
        return cls == _C[name]

    m = at("wall")
    if m.any():
        along = x[m] + y[m]
        f = 0.20 * _band(along, 0.30, 0.11) - 0.30 * _band(z[m] - 0.92, 50.0, 0.05)
        feat[m] = f
    m = at("floor")
    if m.any():
        row = np.floor(y[m] / 0.14)
        xs = x[m] + 0.37 * row
        col = np.floor(xs / 0.8)
        plank = _hash01(row.astype(np.int64), col.astype(np.int64), np.zeros(len(row), np.int64), tex.salt) - 0.5
        gap = np.maximum(_band(y[m] - 0.07, 0.14, 0.005, 0.006), _band(xs - 0.4, 0.8, 0.005, 0.006))
        grain = _bump(xs * 6.0 + 4.0 * mid[m])
        feat[m] = 0.30 * plank + 0.10 * grain - 0.30 * gap
    m = at("ceiling")
    if m.any():
        grid = np.maximum(_band(x[m] - 0.3, 0.6, 0.012), _band(y[m] - 0.3, 0.6, 0.012))
        feat[m] = -0.18 * grid
    m = at("table") | at("shelf")
    if m.any():
        feat[m] = 0.22 * _bump(y[m] * 9.0 + x[m] * 3.0 + 5.0 * mid[m]) - 0.11
    m = at("bed")
    if m.any():
        sq = [2.0 * _band(c[m], 0.24, 0.12) - 1.0 for c in (x, y, z)]
        feat[m] = 0.11 * sq[0] * sq[1] * sq[2]  # soft 3D checker (quilt)
    m = at("cabinet")
    if m.any():
        feat[m] = -0.35 * np.maximum(_band(z[m] - 0.11, 0.22, 0.008), _band(y[m], 0.24, 0.008))
    m = at("sofa")
    if m.any():
        feat[m] = -0.18 * np.maximum(_band(x[m] - 0.2, 0.40, 0.01), _band(z[m] - 0.2, 0.40, 0.01))
    m = at("monitor") | at("picture")
    if m.any():
        feat[m] = 0.8 * mid[m] + 0.25 * fine[m]
    m = at("lamp") | at("trash_bin")
    if m.any():
        feat[m] = 0.20 * _band(z[m], 0.05, 0.02) - 0.10
    m = at("ball")
    if m.any():
        d = p[m] - centre[m]
        sx = np.clip(d[:, 0] / 0.012, -1.0, 1.0)
        sy = np.clip(d[:, 1] / 0.012, -1.0, 1.0)
        sz = np.clip(d[:, 2] / 0.012, -1.0, 1.0)
        feat[m] = 0.30 * sx * sy * sz
    m = at("rug")
    if m.any():
        dia = np.maximum(_band(x[m] + y[m], 0.16, 0.05), _band(x[m] - y[m], 0.16, 0.05))
        feat[m] = 0.35 * dia - 0.15
    b = b + feat
    tint = np.stack([tint_n, -0.5 * tint_n, -0.5 * tint_n], 1) * 0.15
    pic = at("picture")
    if pic.any():  # colourful "art": an independent tint per channel
        tint[pic] = np.stack([mid[pic], tint_n[pic], big[pic] - fine[pic]], 1) * 0.8
    return b, tint


def _shade(p, n_shade, cls, centre, tex: _Texture) -> np.ndarray:
    b, tint = _albedo_pattern(p, n_shade, cls, centre, tex)
    base = tex.palette[cls]
    L = tex.light
    lam = 0.60 + 0.40 * np.maximum(n_shade[:, 0] * L[0] + n_shade[:, 1] * L[1] + n_shade[:, 2] * L[2], 0.0)
    rgb = (base * b[:, None] + tint) * lam[:, None]
    return np.clip(rgb, 0.05, 0.95)


# --------------------------------------------------------------------------------------------
# Trajectory.


@dataclass(frozen=True)
class _TrajParams:
    phases: tuple[float, ...]
    amps: tuple[float, ...]


def _look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation (columns: OpenCV right, down, forward) for a camera looking at
    ``yaw`` (about +z, from +x) and ``pitch`` (up positive), rolled by ``roll`` about forward."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    cr, sr = math.cos(roll), math.sin(roll)
    r2 = cr * right + sr * down
    d2 = -sr * right + cr * down
    return np.stack([r2, d2, f], 1)


def _pose(t: float, L: float, W: float, H: float, tp: _TrajParams) -> np.ndarray:
    """cam_to_world at loop phase ``t`` (radians); a sum of sinusoids, so C-infinity smooth."""
    a = tp.phases
    A = tp.amps
    x = 0.85 + A[0] * math.sin(2.0 * t + a[0])
    y = W / 2.0 + A[1] * math.sin(t + a[1])
    z = 1.45 + A[2] * math.sin(t + a[2])
    # look roughly at a focus point in the furnished half (orbit-like parallax) plus a sweep
    fx, fy, fz = L * 0.70, W / 2.0, 1.10
    yaw = math.atan2(fy - y, fx - x) + A[3] * math.sin(t + a[3])
    pitch = math.atan2(fz - z, math.hypot(fx - x, fy - y)) + A[4] * math.sin(t + a[4])
    roll = A[5] * math.sin(2.0 * t + a[5])
    T = np.eye(4)
    T[:3, :3] = _look_rotation(yaw, pitch, roll)
    T[:3, 3] = (x, y, z)
    return T


# --------------------------------------------------------------------------------------------
# The source.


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


def scene_seed(name: str, seed: int = 0) -> list[int]:
    """The entropy for ``numpy.random.default_rng``: [crc32(name), seed] (stable everywhere)."""
    return [zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF, int(seed) & 0xFFFFFFFF]


class SyntheticSource:
    """FrameSource of the procedural room (see the module docstring for the scene).

    ``SyntheticSource(SyntheticConfig(...))``, ``SyntheticSource("synthetic/room", width=160)``
    or :func:`open_synthetic`. Frames are raycast on demand (~100 ms of CPU each at 320x240,
    our measurement) and kept in a small LRU cache; the same index always gives identical
    arrays, and each call returns fresh copies.
    """

    def __init__(self, config: SyntheticConfig | str | os.PathLike | None = None, **options: Any):
        from gsffkit.config import from_dict, to_dict

        if isinstance(config, SyntheticConfig):
            cfg = from_dict(SyntheticConfig, {**to_dict(config), **options}) if options else config
        else:
            data = dict(options)
            if config is not None:
                spec = str(config)
                name = spec[len("synthetic/"):] if spec.startswith("synthetic/") else spec
                data.setdefault("name", name.strip("/") or "room")
            cfg = from_dict(SyntheticConfig, data)
        _validate(cfg)
        self.config = cfg
        t0 = time.perf_counter()
        L, W, H = (float(v) for v in cfg.room_size)
        rng = np.random.default_rng(scene_seed(cfg.name, cfg.seed))
        fx = cfg.fx if cfg.fx is not None else (cfg.width / 2.0) / math.tan(math.radians(cfg.hfov_deg) / 2.0)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else cfg.width / 2.0
        cy = cfg.cy if cfg.cy is not None else cfg.height / 2.0
        self.intrinsics = Intrinsics(float(fx), float(fy), float(cx), float(cy), cfg.width, cfg.height)

        palette = (_PALETTE * rng.uniform(0.92, 1.08, size=_PALETTE.shape)).astype(np.float32)
        palette[0] = 0.0
        lattices = tuple(_Lattice.make(rng) for _ in range(3))
        salt = int(rng.integers(0, 2**62))
        light = np.array([-0.45, 0.30, 0.84])
        self._tex = _Texture(palette, lattices, salt, (light / np.linalg.norm(light)).astype(np.float32))
        self._traj = _TrajParams(
            phases=tuple(float(v) for v in rng.uniform(0.0, 2.0 * np.pi, size=6)),
            # x (m), y (m), z (m), yaw sweep, pitch sweep, roll (rad)
            amps=tuple(float(v) for v in np.array([0.10, 0.28, 0.07, math.radians(11.0), math.radians(11.0),
                                                   math.radians(2.0)]) * rng.uniform(0.9, 1.1, size=6)),
        )
        self._poses = np.stack([self._pose_at(i) for i in range(cfg.num_frames)])
        self._build_scene(L, W, H, rng)
        self._cache: OrderedDict[int, SyntheticView] = OrderedDict()
        self.info = SequenceInfo(
            dataset="synthetic", name=cfg.name, num_frames=cfg.num_frames, intrinsics=self.intrinsics,
            has_pose=True, has_labels=True, depth_scale=DEPTH_SCALE, source_path=f"synthetic/{cfg.name}",
            num_classes=len(CLASS_NAMES), class_names=CLASS_NAMES, label_mapping="raw", extra=to_dict(cfg),
        )
        log.debug("synthetic/%s: %d triangles, %d objects, %d frames, built in %.2f s", cfg.name,
                  len(self._tri_class), len(self.objects), cfg.num_frames, time.perf_counter() - t0)

    # -- construction -----------------------------------------------------------------------

    def _pose_at(self, index: float) -> np.ndarray:
        t = 2.0 * math.pi * self.config.speed * index / LOOP_FRAMES
        L, W, H = (float(v) for v in self.config.room_size)
        return _pose(t, L, W, H, self._traj)

    def _build_scene(self, L, W, H, rng) -> None:
        import open3d as o3d

        cfg = self.config
        # dense samples of the camera path (4 per frame over one loop or the sequence)
        n_loop = int(math.ceil(LOOP_FRAMES / cfg.speed))
        samples = np.stack([self._pose_at(k / 4.0)[:3, 3] for k in range(4 * max(cfg.num_frames, n_loop) + 1)])
        walls, floor, ceiling = _room(L, W, H)
        room = ([_Group(f"wall_{i}", _C["wall"], [w], False, check_overlap=False) for i, w in enumerate(walls)]
                + [_Group("floor", _C["floor"], [floor], False, check_overlap=False),
                   _Group("ceiling", _C["ceiling"], [ceiling], False, check_overlap=False)])
        for attempt in range(50):
            groups = room + _layout(L, W, H, rng)
            problem = self._layout_problem(groups, samples, L, W, H)
            if problem is None:
                break
            log.debug("synthetic/%s: layout attempt %d rejected: %s", cfg.name, attempt, problem)
        else:
            raise DatasetError(f"synthetic scene: no valid layout after 50 draws ({problem})"
                               f"{where(path='synthetic/' + cfg.name, param='room_size/clearance')}")
        self._set_mesh(groups)
        sc = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self._vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self._triangles.astype(np.int32))
        sc.add_triangles(mesh)
        self._scene = sc
        dist = sc.compute_distance(o3d.core.Tensor(samples.astype(np.float32))).numpy()
        if float(dist.min()) < cfg.clearance:  # guaranteed by the AABB test; kept as a check
            raise DatasetError(f"synthetic scene: camera path comes {dist.min():.3f} m from a surface"
                               f"{where(path='synthetic/' + cfg.name, param='clearance')}")
        self.min_clearance = float(dist.min())

    def _layout_problem(self, groups: list[_Group], samples: np.ndarray, L, W, H) -> str | None:
        boxes = []
        for g in groups:
            v = np.concatenate([p.vertices for p in g.parts])
            lo, hi = v.min(0), v.max(0)
            if g.check_overlap:
                if (lo < -1e-9).any() or (hi > np.array([L, W, H]) + 1e-9).any():
                    return f"{g.name} leaves the room"
                boxes.append((g.name, lo, hi))
            # distance from the path samples to this group's AABB bounds the true distance
            d = np.linalg.norm(np.maximum(np.maximum(lo - samples, samples - hi), 0.0), axis=1)
            if g.class_id not in (_C["wall"], _C["floor"], _C["ceiling"]) and d.min() < self.config.clearance:
                return f"{g.name} is {d.min():.2f} m from the camera path"
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (na, la, ha), (nb, lb, hb) = boxes[i], boxes[j]
                if (la < hb - 1e-6).all() and (lb < ha - 1e-6).all():
                    return f"{na} overlaps {nb}"
        # walls / floor / ceiling: planes of the room box
        lo_room = np.min(np.stack([samples.min(0), np.array([L, W, H]) - samples.max(0)]), 0).min()
        if lo_room < self.config.clearance:
            return f"camera path is {lo_room:.2f} m from the room box"
        return None

    def _set_mesh(self, groups: list[_Group]) -> None:
        verts, tris, tcls, tobj, tsmooth, tcentre = [], [], [], [], [], []
        objects = []
        base = 0
        for oi, g in enumerate(groups):
            nt = 0
            for p in g.parts:
                verts.append(p.vertices)
                tris.append(p.triangles + base)
                base += len(p.vertices)
                k = len(p.triangles)
                nt += k
                sm = np.full(k, p.smooth, dtype=np.int8)
                if p.cap_mask is not None:
                    sm[p.cap_mask] = _FLAT
                tsmooth.append(sm)
                tcentre.append(np.broadcast_to(np.asarray(p.centre, dtype=np.float64), (k, 3)))
                tcls.append(np.full(k, g.class_id, dtype=np.int32))
                tobj.append(np.full(k, oi, dtype=np.int32))
            v = np.concatenate([p.vertices for p in g.parts])
            objects.append(SceneObject(g.name, g.class_id, tuple(map(float, v.min(0))), tuple(map(float, v.max(0))), nt))
        self._vertices = np.concatenate(verts)
        self._triangles = np.concatenate(tris)
        self._tri_class = np.concatenate(tcls)
        self._tri_object = np.concatenate(tobj)
        self._tri_smooth = np.concatenate(tsmooth)
        self._tri_centre = np.ascontiguousarray(np.concatenate(tcentre))
        v0 = self._vertices[self._triangles[:, 0]]
        n = np.cross(self._vertices[self._triangles[:, 1]] - v0, self._vertices[self._triangles[:, 2]] - v0)
        self._tri_normal = n / np.linalg.norm(n, axis=1, keepdims=True)
        self._tri_table = np.ascontiguousarray(np.concatenate(
            [self._tri_normal, v0, self._tri_centre, self._tri_smooth[:, None], self._tri_class[:, None],
             self._tri_object[:, None]], 1))
        self.objects: tuple[SceneObject, ...] = tuple(objects)

    # -- FrameSource ------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.config.num_frames

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise SyntheticFrameIndexError(
                f"frame index {index} out of range for {n} frames{where(path=self.info.source_path, frame=int(index))}")
        view = self._cache.get(i)
        if view is None:
            view = self._render_frame(i)
            if self.config.cache_frames > 0:
                self._cache[i] = view
                while len(self._cache) > self.config.cache_frames:
                    self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(i)
        return Frame(
            index=i, timestamp=i / self.config.fps, rgb=view.rgb.copy(), depth=view.depth.copy(),
            intrinsics=self.intrinsics, cam_to_world=self._poses[i].copy(), labels=view.labels.copy(),
            pose_valid=True, source_name=f"{self.config.name}:{i:06d}",
        )

    # -- extras -----------------------------------------------------------------------------

    @property
    def poses(self) -> np.ndarray:
        """Ground-truth cam_to_world of every frame [N, 4, 4] float64 (a copy)."""
        return self._poses.copy()

    def trajectory(self):
        """The ground-truth :class:`gsffkit.trajectory.Trajectory` (timestamps index/fps)."""
        from gsffkit.trajectory import Trajectory

        return Trajectory(np.arange(len(self)) / self.config.fps, self._poses.copy())

    def mesh(self) -> SceneMesh:
        """The whole scene as one triangle mesh with per-triangle class ids (e.g. for eval)."""
        return SceneMesh(self._vertices.copy(), self._triangles.astype(np.int32),
                         self._tri_class.copy(), self._tri_object.copy())

    def render(self, cam_to_world: np.ndarray, intrinsics: Intrinsics | None = None) -> SyntheticView:
        """Render any view (novel-view ground truth); same texture and quantisation as frames."""
        T = np.asarray(cam_to_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise DatasetError(f"render needs a finite 4x4 cam_to_world, got shape {T.shape}"
                               f"{where(path=self.info.source_path, param='cam_to_world')}")
        return self._render(T, intrinsics or self.intrinsics, None)

    # -- rendering --------------------------------------------------------------------------

    def _render_frame(self, i: int) -> SyntheticView:
        rng = None
        if self.config.depth_noise_std > 0:
            rng = np.random.default_rng(scene_seed(self.config.name, self.config.seed) + [i, 1])
        return self._render(self._poses[i], self.intrinsics, rng)

    def _trace(self, o: np.ndarray, d: np.ndarray):
        """Cast rays from ``o`` along ``d`` [N, 3] (camera z of d = 1). Returns (idx of rays
        that hit, depth t [M] float64, colour [M, 3] float32 unquantised, class [M],
        object [M], shading normal [M, 3])."""
        import open3d as o3d

        rays = np.empty((len(d), 6), dtype=np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        prim = hit["primitive_ids"].numpy()
        idx = np.nonzero(prim != o3d.t.geometry.RaycastingScene.INVALID_ID)[0]
        tri = prim[idx].astype(np.int64)
        tab = np.take(self._tri_table, tri, axis=0)  # one gather: normal, v0, centre, smooth, class, object
        n, v0, c = tab[:, 0:3], tab[:, 3:6], tab[:, 6:9]
        sm = tab[:, 9]
        cls = tab[:, 10].astype(np.int64)
        obj = tab[:, 11].astype(np.int64)
        dd = d[idx]
        nd = np.einsum("ij,ij->i", n, dd)
        t_embree = hit["t_hit"].numpy()[idx].astype(np.float64)
        # depth in float64 from the hit triangle's plane (exact, ISA-independent), z = t
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", n, v0 - o) / nd
        grazing = ~np.isfinite(t) | (np.abs(nd) < 1e-9) | (np.abs(t - t_embree) > 1e-3)
        t[grazing] = t_embree[grazing]
        p = o + t[:, None] * dd
        # shading normal: flat, sphere or cylinder, always facing the camera ray
        ns = n.copy()
        sph = sm == _SPHERE
        if sph.any():
            ns[sph] = p[sph] - c[sph]
        cyl = sm == _CYLINDER
        if cyl.any():
            r = p[cyl] - c[cyl]
            r[:, 2] = 0.0
            ns[cyl] = r
        ns /= np.maximum(np.sqrt(np.einsum("ij,ij->i", ns, ns)), 1e-12)[:, None]
        flip = np.einsum("ij,ij->i", ns, dd) > 0
        ns[flip] = -ns[flip]
        # texture in float32 (IEEE-exact ops only, so still deterministic; 1.7x faster)
        col = _shade(p.astype(np.float32), ns.astype(np.float32), cls, c.astype(np.float32), self._tex)
        return idx, t, col, cls, obj, n

    def _render(self, T: np.ndarray, K: Intrinsics, noise_rng) -> SyntheticView:
        W_img, H_img = K.width, K.height
        R, o = T[:3, :3], T[:3, 3]

        def directions(du: float, dv: float, rows=None, cols=None):
            # world direction through pixel (u + du, v + dv), scaled so its camera z is 1
            # (t = depth); broadcasting, not a BLAS matmul (which thrashes threads when busy)
            if rows is None:
                u = (np.arange(W_img, dtype=np.float64) + du - K.cx) / K.fx
                v = (np.arange(H_img, dtype=np.float64) + dv - K.cy) / K.fy
                return (R[:, 0] * u[None, :, None] + R[:, 1] * v[:, None, None] + R[:, 2]).reshape(-1, 3)
            u = (cols + du - K.cx) / K.fx
            v = (rows + dv - K.cy) / K.fy
            return R[:, 0] * u[:, None] + R[:, 1] * v[:, None] + R[:, 2]

        npx = W_img * H_img
        idx, t, col, cls, obj, n = self._trace(o, directions(0.5, 0.5))
        colour = np.zeros((npx, 3), dtype=np.float32)
        colour[idx] = col
        if self.config.antialias and len(idx):
            # 2x2 supersampling of the colour where the centre samples change surface (object or
            # face) within the 3x3 neighbourhood: a camera integrates over the pixel, and a
            # splatting map renders such edges as mixtures. Depth and labels stay centre samples.
            key = np.full(npx, -1, dtype=np.int64)
            key[idx] = obj
            nrm = np.zeros((npx, 3))
            nrm[idx] = n
            key2, nrm2 = key.reshape(H_img, W_img), nrm.reshape(H_img, W_img, 3)
            edge = np.zeros((H_img, W_img), dtype=bool)
            for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
                a = (slice(0, H_img - dy), slice(max(0, -dx), W_img - max(0, dx)))
                b = (slice(dy, H_img), slice(max(0, dx), W_img - max(0, -dx)))
                diff = (key2[a] != key2[b]) | (np.einsum("ijk,ijk->ij", nrm2[a], nrm2[b]) < 0.999)
                edge[a] |= diff
                edge[b] |= diff
            rows, cols = np.nonzero(edge)
            if len(rows):
                flat = rows * W_img + cols
                acc = np.zeros((len(rows), 3), dtype=np.float32)
                for du, dv in ((0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)):
                    sidx, _, scol, *_ = self._trace(o, directions(du, dv, rows.astype(np.float64), cols.astype(np.float64)))
                    acc[sidx] += scol  # a sub-ray that misses adds black (void)
                colour[flat] = acc * np.float32(0.25)
        rgb = np.round(colour * 255.0) / np.float32(255.0)
        z = t
        if noise_rng is not None:
            z = z + noise_rng.normal(0.0, self.config.depth_noise_std, size=len(z))
        q = np.clip(np.round(z * DEPTH_SCALE), 0, 65535)
        depth = np.zeros(npx, dtype=np.float32)
        depth[idx] = (q / DEPTH_SCALE).astype(np.float32)
        labels = np.zeros(npx, dtype=np.int32)
        labels[idx] = cls
        return SyntheticView(rgb.astype(np.float32).reshape(H_img, W_img, 3), depth.reshape(H_img, W_img),
                             labels.reshape(H_img, W_img))

    def __repr__(self) -> str:
        c = self.config
        return f"SyntheticSource(name={c.name!r}, seed={c.seed}, {c.width}x{c.height}, {c.num_frames} frames)"


def open_synthetic(name: str = "room", **options: Any) -> SyntheticSource:
    """Open the synthetic scene ``name`` (``synthetic/<name>``); ``options`` are
    :class:`SyntheticConfig` fields (width, height, num_frames, seed, depth_noise_std, ...).
    Unknown options raise :class:`ConfigError` with a did-you-mean hint."""
    from gsffkit.config import from_dict

    if name.startswith("synthetic/"):
        name = name[len("synthetic/"):]
    if "name" in options:
        raise ConfigError(f"pass the scene name once, not also as an option{where(param='name')}")
    cfg = from_dict(SyntheticConfig, {"name": name.strip("/") or "room", **options})
    return SyntheticSource(cfg)


def detect_synthetic(path) -> bool:
    """True for specs like ``synthetic/room`` that are not an existing file or folder (used by
    the format registry)."""
    from pathlib import Path

    s = str(path).replace("\\", "/")
    return s.startswith("synthetic/") and len(s) > len("synthetic/") and not Path(path).exists()


def _register() -> None:
    try:
        from gsffkit.io.sources import register_format
    except ImportError:  # the readers' registry is optional for this module
        return
    try:
        register_format("synthetic", SyntheticSource, detect_synthetic,
                        looks_for="synthetic/<name> (the built-in procedural room)")
    except TypeError as exc:  # pragma: no cover - registry signature drift
        log.warning("could not register the synthetic format: %s", exc)


_register()
