"""The tracking tests' scenes, shared with mapping's tests and benchmarks/tracking.py.

:func:`corner_scene` is the inside of a room corner (back wall, left wall, floor) covered by
~8k isotropic Gaussians with a smooth procedural texture, seen from :func:`true_pose` through
``K`` (64x48). Positions are jittered in 3D (exactly coplanar, grid-aligned splats tie in depth
and a tiny rotation flips their sort order) and the texture period (0.3-1 m) is long against
the 4 cm spacing, so that a render is a smooth function of the pose.
:func:`backprojected_map` and :func:`fit_depth` build a map of one synthetic-room frame.
"""

from __future__ import annotations

import math

import torch

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.lie import invert_se3, se3_exp, so3_log
from gsffkit.engine.render.api import RenderSettings
from gsffkit.structures import Intrinsics

K = Intrinsics(fx=48.0, fy=48.0, cx=32.0, cy=24.0, width=64, height=48)
SETTINGS = RenderSettings()  # auto: the compiled cpu backend when it builds, else torch


def corner_scene(spacing: float = 0.04, jitter: float = 0.004) -> GaussianMap:
    g = torch.Generator().manual_seed(1)

    def plane(axis: int, value: float, a_rng, b_rng):
        a = torch.arange(a_rng[0], a_rng[1] + 1e-9, spacing, dtype=torch.float64)
        b = torch.arange(b_rng[0], b_rng[1] + 1e-9, spacing, dtype=torch.float64)
        A, B = torch.meshgrid(a, b, indexing="ij")
        cols = [A.reshape(-1), B.reshape(-1)]
        cols.insert(axis, torch.full_like(cols[0], value))
        P = torch.stack(cols, -1)
        amp = torch.full((3,), 0.3 * spacing, dtype=torch.float64)
        amp[axis] = jitter
        return P + (torch.rand(P.shape, generator=g, dtype=torch.float64) - 0.5) * 2 * amp

    pts = torch.cat([
        plane(2, 2.0, (-1.0, 1.5), (-1.2, 0.8)),  # back wall z = 2 (x, y)
        plane(0, -1.0, (-1.2, 0.8), (0.3, 2.0)),  # left wall x = -1 (y, z)
        plane(1, 0.8, (-1.0, 1.5), (0.3, 2.0)),  # floor y = 0.8 (x, z), y is down
    ])
    X, Y, Z = pts.unbind(-1)

    def tex(f1, f2, ph):
        return 0.5 + 0.25 * torch.sin(2 * math.pi * f1 + ph) + 0.2 * torch.sin(2 * math.pi * f2 + 2 * ph)

    colors = torch.stack([tex((X + 0.3 * Y) / 0.7, (Y - Z) / 0.45, 0.0),
                          tex((Y + 0.5 * Z) / 0.6, (X + Z) / 1.0, 1.3),
                          tex((Z - 0.4 * X) / 0.8, (X - Y) / 0.55, 2.1)], -1).clamp(0.02, 0.98)
    n = pts.shape[0]
    return GaussianMap(means=pts.float(), log_scales=torch.full((n,), math.log(0.6 * spacing)),
                       opacity_logits=torch.full((n,), 2.0), colors=colors.float(),
                       features=torch.zeros(n, 0), created_at=torch.zeros(n, dtype=torch.int64))


def true_pose() -> torch.Tensor:
    T = torch.eye(4)
    T[2, 3] = 0.5  # camera 0.5 m behind the world origin, looking along +z into the corner
    return T


def perturb(T: torch.Tensor, trans: float = 0.02, rot_deg: float = 1.0, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(3, generator=g, dtype=torch.float64)
    b = torch.randn(3, generator=g, dtype=torch.float64)
    xi = torch.cat([a / a.norm() * trans, b / b.norm() * math.radians(rot_deg)])
    return (se3_exp(xi) @ T.double()).float()


def pose_error(T_est: torch.Tensor, T_gt: torch.Tensor) -> tuple[float, float]:
    """(camera-centre distance in m, rotation angle in degrees)."""
    E = T_est.double() @ invert_se3(T_gt.double())
    c = invert_se3(T_est.double())[:3, 3] - invert_se3(T_gt.double())[:3, 3]
    return float(c.norm()), math.degrees(float(so3_log(E[:3, :3]).norm()))


def backprojected_map(frame) -> GaussianMap:
    """One Gaussian per valid pixel of ``frame``: pixel-footprint scale, opacity 0.98, its colour."""
    Kf = frame.intrinsics
    z = torch.from_numpy(frame.depth).double()
    v, u = torch.meshgrid(torch.arange(Kf.height, dtype=torch.float64) + 0.5,
                          torch.arange(Kf.width, dtype=torch.float64) + 0.5, indexing="ij")
    ok = z > 0
    pc = torch.stack([(u - Kf.cx) / Kf.fx * z, (v - Kf.cy) / Kf.fy * z, z], -1)[ok]
    c2w = torch.from_numpy(frame.cam_to_world)
    n = pc.shape[0]
    return GaussianMap(means=(pc @ c2w[:3, :3].T + c2w[:3, 3]).float(), log_scales=torch.log(z[ok] / Kf.fx).float(),
                       opacity_logits=torch.full((n,), 4.0), colors=torch.from_numpy(frame.rgb)[ok].float(),
                       features=torch.zeros(n, 0), created_at=torch.zeros(n, dtype=torch.int64))


def fit_depth(gmap: GaussianMap, frame, passes: int = 2) -> GaussianMap:
    """Stand-in for mapping's depth term: move each splat along its ray so that the render at
    the frame's pose reproduces the frame's depth. A raw back-projected map renders slanted
    surfaces ~1-2 % too near (sorted compositing blends in the nearer neighbours), which biases
    any depth-based tracker by centimetres; mapping removes that, so tracking is tested on a map
    that reproduces its own frame."""
    from gsffkit.engine.render.api import Camera, render

    c2w = torch.from_numpy(frame.cam_to_world).float()
    w2c = torch.linalg.inv(torch.from_numpy(frame.cam_to_world)).float()
    d = torch.from_numpy(frame.depth)
    ok = d > 0
    pc = (gmap.means - c2w[:3, 3]) @ c2w[:3, :3]
    for _ in range(passes):
        out = render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors,
                     Camera.from_intrinsics(frame.intrinsics, w2c), settings=SETTINGS)
        pc = pc * (d[ok] / out.depth[ok].clamp_min(1e-3)).clamp(0.8, 1.25)[:, None]
        gmap = GaussianMap(pc @ c2w[:3, :3].T + c2w[:3, 3], gmap.log_scales, gmap.opacity_logits, gmap.colors,
                           gmap.features, gmap.created_at)
    return gmap
