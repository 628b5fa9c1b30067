"""Texture of the synthetic scene.

Texture (view-independent: a function of the world hit point, the class and the surface
normal only): class base colour (seeded jitter) x brightness from 3-octave value noise at
0.6 m / 0.15 m / 0.04 m plus class-specific sharp features (wallpaper stripes and a dado
rail, floor planks with gaps, ceiling tiles, wood grain, quilt checker, drawer gaps, beach-
ball octants, rug diamonds, ...), edges ramped over ~6 mm, times Lambertian shading from a
fixed light direction, clipped to [0.05, 0.95]. SyntheticConfig.texture "low" keeps
LOW_TEXTURE of the brightness and tint variation on every class and desaturates the base
colours to LOW_SATURATION; "mixed" does so on walls, floor and ceiling only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsffkit.io.synthetic.config import _C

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
    strength: np.ndarray | None = None  # [K] share of the brightness / tint variation kept per class (None: all)


LOW_TEXTURE = 0.12
"""Share of the texture variation kept by SyntheticConfig.texture "low" (and "mixed" on walls,
floor and ceiling)."""
LOW_SATURATION = 0.35
"""Share of the base colours' saturation kept where the texture is low."""


def _texture_strength(kind: str) -> np.ndarray | None:
    """Per-class texture strength [K] for a SyntheticConfig.texture kind (None for "rich")."""
    if kind == "rich":
        return None
    s = np.full(len(_PALETTE), LOW_TEXTURE, dtype=np.float32)
    if kind == "mixed":
        s[:] = 1.0
        s[[_C["wall"], _C["floor"], _C["ceiling"]]] = LOW_TEXTURE
    return s


def _weaken_palette(palette: np.ndarray, strength: np.ndarray | None) -> np.ndarray:
    """Desaturate the base colours of the low-texture classes towards their grey."""
    if strength is None:
        return palette
    out = palette.copy()
    low = strength < 1.0
    grey = out[low].mean(1, keepdims=True)
    out[low] = grey + LOW_SATURATION * (out[low] - grey)
    return out.astype(palette.dtype)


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
    if tex.strength is not None:
        s = tex.strength[cls]
        b = 1.0 + s * (b - 1.0)
        tint = tint * s[:, None]
    base = tex.palette[cls]
    L = tex.light
    lam = 0.60 + 0.40 * np.maximum(n_shade[:, 0] * L[0] + n_shade[:, 1] * L[1] + n_shade[:, 2] * L[2], 0.0)
    rgb = (base * b[:, None] + tint) * lam[:, None]
    return np.clip(rgb, 0.05, 0.95)
