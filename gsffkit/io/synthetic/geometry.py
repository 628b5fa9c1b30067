"""Scene geometry: primitives -> triangles (float64), the seeded furniture layout.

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

Other layouts (SyntheticConfig.layout) use the same classes: "office" (box 1.5 x 1.5 x 1
times room_size) has two rows of two desks (top + legs, monitor, chair, a lamp on ~60%, a bin
beside ~70%), a bookcase on the right wall, a wall shelf on the left, two cabinets and a
picture on the far wall, a picture on the left wall and a ball; "corridor" (2.5 x 0.7 x 1)
lines both walls beyond x = 2.3 m with cabinets, bookcases, bins and gaps (pictures above
half of them), a runner rug and a door-sized picture on the far wall; "cluttered" is the
room plus small objects on the free floor (:func:`_clutter`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from gsffkit.io.synthetic.config import _C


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
# Other scene kinds (SyntheticConfig.layout): the same classes, other arrangements.

LAYOUT_BOX = {"room": (1.0, 1.0, 1.0), "office": (1.5, 1.5, 1.0), "corridor": (2.5, 0.7, 1.0),
              "cluttered": (1.0, 1.0, 1.0)}
"""Room box of each layout as a factor on ``room_size`` (office 6 x 4.5 x 2.6 m, corridor
10 x 2.1 x 2.6 m at the default room_size)."""


def _desk(x0: float, y0: float, y1: float, lamp: bool) -> list[_Group]:
    """An office desk facing -x (towards the camera) with its monitor, chair and maybe a lamp."""
    x1 = x0 + 0.70
    tz = (0.72, 0.75)
    legs = [_box((x, y, 0.0), (x + 0.05, y + 0.05, tz[0])) for x in (x0 + 0.03, x1 - 0.08) for y in (y0 + 0.03, y1 - 0.08)]
    my = 0.5 * (y0 + y1)
    out = [_Group("desk", _C["table"], [_box((x0, y0, tz[0]), (x1, y1, tz[1]))] + legs, False),
           _Group("monitor", _C["monitor"], [_box((x1 - 0.22, my - 0.26, tz[1] + 0.12), (x1 - 0.18, my + 0.26, tz[1] + 0.44)),
                                            _box((x1 - 0.16, my - 0.03, tz[1]), (x1 - 0.14, my + 0.03, tz[1] + 0.14)),
                                            _box((x1 - 0.25, my - 0.10, tz[1]), (x1 - 0.07, my + 0.10, tz[1] + 0.015))],
                  False, check_overlap=False)]
    if lamp:
        lx, ly = x1 - 0.15, y1 - 0.15
        out.append(_Group("desk_lamp", _C["lamp"], [_cylinder(lx, ly, tz[1], tz[1] + 0.02, 0.07),
                                                  _cylinder(lx, ly, tz[1] + 0.02, tz[1] + 0.36, 0.012, segments=16),
                                                  _cylinder(lx, ly, tz[1] + 0.32, tz[1] + 0.46, 0.11, 0.07)],
                          False, check_overlap=False))
    cx0, cy0, s = x0 - 0.50, my - 0.22, 0.44
    chair = [_box((cx0, cy0, 0.43), (cx0 + s, cy0 + s, 0.48)), _box((cx0 - 0.01, cy0, 0.48), (cx0 + 0.04, cy0 + s, 0.95))]
    chair += [_box((x, y, 0.0), (x + 0.04, y + 0.04, 0.43)) for x in (cx0, cx0 + s - 0.04) for y in (cy0, cy0 + s - 0.04)]
    out.append(_Group("chair", _C["chair"], chair, True, (0.05, 0.08)))
    return out


def _bookcase(x0: float, x1: float, y0: float, y1: float, top: float, boards: int) -> list[_Part]:
    parts = [_box((x0, y0, 0.0), (x0 + 0.02, y1, top)), _box((x1 - 0.02, y0, 0.0), (x1, y1, top))]
    parts += [_box((x0, y0, z), (x1, y1, z + 0.025)) for z in np.linspace(0.05, top - 0.025, boards)]
    return parts


def _layout_office(L: float, W: float, H: float, rng: np.random.Generator) -> list[_Group]:
    """Two rows of desks (2 per row) in the far two thirds, a bookcase on the right wall, a
    shelf on the left wall, cabinets along the far wall, bins, pictures, a ball."""
    g: list[_Group] = []
    rows = (0.42 * L, 0.69 * L)
    cols = ((W / 2 - 1.50, W / 2 - 0.25), (W / 2 + 0.25, W / 2 + 1.50))
    for r, x0 in enumerate(rows):
        for c, (y0, y1) in enumerate(cols):
            d = (rng.uniform(-0.06, 0.06), rng.uniform(-0.08, 0.08), 0.0)
            for grp in _desk(x0, y0, y1, lamp=bool(rng.random() < 0.6)):
                grp.parts = [_shift(p, d) for p in grp.parts]
                grp.name = f"{grp.name}_{r}{c}"
                g.append(grp)
            if rng.random() < 0.7:  # a bin beside the desk, on the aisle side
                by = y0 - 0.18 if c == 0 else y1 + 0.18
                g.append(_Group(f"trash_bin_{r}{c}", _C["trash_bin"],
                                [_cylinder(x0 + 0.35 + d[0], by + d[1], 0.0, 0.32, 0.11, 0.13)], True, (0.04, 0.03)))
    bx = rng.uniform(0.30, 0.36) * L
    g.append(_Group("bookcase", _C["shelf"], _bookcase(bx, bx + 0.9, 0.04, 0.36, 1.80, 5), False))
    sx = 0.55 * L
    g.append(_Group("shelf", _C["shelf"], [_box((sx, W - 0.28, z), (sx + 1.0, W - 0.005, z + 0.025)) for z in (1.20, 1.50, 1.80)],
                    True, (0.15, 0.0), check_overlap=False))  # wall-mounted boards
    for k, yc in enumerate((W / 2 - 1.0, W / 2 + 0.6)):
        w = rng.uniform(0.6, 0.9)
        g.append(_Group(f"cabinet_{k}", _C["cabinet"], [_box((L - 0.50, yc - w / 2, 0.0), (L - 0.04, yc + w / 2, 1.05)),
                                                        _box((L - 0.52, yc - w / 2 - 0.01, 1.05), (L - 0.03, yc + w / 2 + 0.01, 1.09))],
                        True, (0.0, 0.10)))
    g.append(_Group("picture_far", _C["picture"], [_box((L - 0.02, W / 2 - 0.6, 1.40), (L - 0.004, W / 2 + 0.4, 2.00))],
                    True, (0.0, 0.15), check_overlap=False))
    g.append(_Group("picture_left", _C["picture"], [_box((0.40 * L, W - 0.02, 1.35), (0.40 * L + 0.8, W - 0.004, 1.85))],
                    True, (0.20, 0.0), check_overlap=False))
    g.append(_Group("ball", _C["ball"], [_sphere((0.56 * L, W / 2, 0.12), 0.12)], True, (0.15, 0.15)))
    for grp in g:
        if grp.movable and grp.jitter != (0.0, 0.0):
            d = (rng.uniform(-grp.jitter[0], grp.jitter[0]), rng.uniform(-grp.jitter[1], grp.jitter[1]), 0.0)
            grp.parts = [_shift(p, d) for p in grp.parts]
    return g


def _layout_corridor(L: float, W: float, H: float, rng: np.random.Generator) -> list[_Group]:
    """Cabinets, bookcases and bins along both walls beyond x = 2.3 m, pictures between them,
    a runner rug down the middle and a picture (a door, say) on the far wall."""
    g: list[_Group] = []
    for side in (0, 1):
        x = 2.3 + rng.uniform(0.0, 0.6)
        k = 0
        while x < L - 0.4:
            kind = rng.choice(["cabinet", "shelf", "trash_bin", "gap"], p=[0.35, 0.30, 0.15, 0.20])
            length = float(rng.uniform(0.5, 1.1)) if kind in ("cabinet", "shelf") else 0.35
            length = min(length, L - 0.1 - x)
            depth = 0.42 if kind == "cabinet" else 0.30
            y0, y1 = (0.04, 0.04 + depth) if side == 0 else (W - 0.04 - depth, W - 0.04)
            name = f"{kind}_{side}_{k}"
            if kind == "cabinet":
                top = float(rng.uniform(0.75, 1.1))
                g.append(_Group(name, _C["cabinet"], [_box((x, y0, 0.0), (x + length, y1, top))], False))
            elif kind == "shelf":
                g.append(_Group(name, _C["shelf"], _bookcase(x, x + length, y0, y1, float(rng.uniform(1.4, 1.9)), 4), False))
            elif kind == "trash_bin":
                g.append(_Group(name, _C["trash_bin"], [_cylinder(x + 0.17, 0.5 * (y0 + y1), 0.0, 0.34, 0.12, 0.14)], False))
            if kind != "gap" and rng.random() < 0.5:  # a picture on the wall above or beside it
                px = x + rng.uniform(0.0, 0.3)
                pz = float(rng.uniform(1.95, 2.15)) if kind == "shelf" else float(rng.uniform(1.3, 1.6))
                wy = (0.004, 0.02) if side == 0 else (W - 0.02, W - 0.004)
                g.append(_Group(f"picture_{side}_{k}", _C["picture"], [_box((px, wy[0], pz), (px + 0.6, wy[1], pz + 0.4))],
                                False, check_overlap=False))
            x += length + float(rng.uniform(0.15, 0.9))
            k += 1
    g.append(_Group("picture_far", _C["picture"], [_box((L - 0.02, W / 2 - 0.45, 0.0), (L - 0.004, W / 2 + 0.45, 2.05))],
                    False, check_overlap=False))
    g.append(_Group("rug", _C["rug"], [_box((1.9, W / 2 - 0.4, 0.0), (L - 0.6, W / 2 + 0.4, 0.008))], False,
                    check_overlap=False))
    return g


def _clutter(groups: list[_Group], samples: np.ndarray, L: float, W: float, H: float, clearance: float,
             rng: np.random.Generator) -> list[_Group]:
    """10-16 extra small objects on the free floor of the far part of the room (each tried at
    up to 40 random places, kept where it overlaps nothing and keeps ``clearance`` from the
    camera path)."""
    boxes = []
    for g in groups:
        if g.check_overlap:
            v = np.concatenate([p.vertices for p in g.parts])
            boxes.append((v.min(0), v.max(0)))
    out: list[_Group] = []
    for k in range(int(rng.integers(10, 17))):
        kind = rng.choice(["ball", "trash_bin", "box", "chair", "lamp"], p=[0.3, 0.2, 0.3, 0.1, 0.1])
        for _ in range(40):
            x, y = rng.uniform(1.4, L - 0.15), rng.uniform(0.15, W - 0.15)
            if kind == "ball":
                r = float(rng.uniform(0.06, 0.16))
                parts, cls = [_sphere((x, y, r), r)], _C["ball"]
            elif kind == "trash_bin":
                parts, cls = [_cylinder(x, y, 0.0, float(rng.uniform(0.25, 0.45)), 0.11, 0.13)], _C["trash_bin"]
            elif kind == "box":
                sx, sy, sz = rng.uniform(0.2, 0.5, size=3)
                parts, cls = [_box((x - sx / 2, y - sy / 2, 0.0), (x + sx / 2, y + sy / 2, sz))], _C["cabinet"]
            elif kind == "chair":
                s = 0.40
                parts = [_box((x, y, 0.40), (x + s, y + s, 0.44)), _box((x + s - 0.04, y, 0.44), (x + s, y + s, 0.85))]
                parts += [_box((a, b, 0.0), (a + 0.04, b + 0.04, 0.40)) for a in (x, x + s - 0.04) for b in (y, y + s - 0.04)]
                cls = _C["chair"]
            else:
                parts = [_cylinder(x, y, 0.0, 0.03, 0.14), _cylinder(x, y, 0.03, 1.40, 0.015, segments=16),
                         _cylinder(x, y, 1.30, 1.55, 0.20, 0.12)]
                cls = _C["lamp"]
            v = np.concatenate([p.vertices for p in parts])
            lo, hi = v.min(0), v.max(0)
            if (lo[:2] < 0.02).any() or (hi[:2] > np.array([L, W]) - 0.02).any():
                continue
            if any((lo < bh + 0.02).all() and (bl < hi + 0.02).all() for bl, bh in boxes):
                continue
            d = np.linalg.norm(np.maximum(np.maximum(lo - samples, samples - hi), 0.0), axis=1)
            if d.min() < clearance:
                continue
            boxes.append((lo, hi))
            out.append(_Group(f"clutter_{kind}_{k}", cls, parts, False))
            break
    return out
