"""Brute-force float64 reference renderer: the test oracle for every render backend.

Written directly from the docstring of :mod:`gsffkit.engine.render.api`, sharing no code with
the backends: NumPy float64, no tiles, no culling shortcuts. Every Gaussian is tested against
every pixel; the loop runs over Gaussians in (depth, index) order and is vectorised over
pixels only, which is exactly the per-pixel sequential compositing of the api (each pixel
keeps its own transmittance and its own "stopped" flag). The pose delta goes through a
matrix exponential of the 4x4 twist matrix (scaling and squaring of a Taylor series), not
through gsffkit.engine.lie.

Usage (inputs may be torch tensors or arrays; outputs are NumPy arrays)::

    ref = reference_render(means, log_scales, opacity_logits, colors, camera,
                           features=None, pose_delta=None, settings=RenderSettings())
    ref.rgb [H, W, 3], ref.depth [H, W], ref.alpha [H, W], ref.features [H, W, F] or None,
    ref.visible [N] bool, ref.touched [N] int, ref.radii [N] int,
    ref.margins: per discontinuity of the math (3-sigma cut-off, alpha skip/clamp, t_min stop
    (relative), Jacobian clamp, near/far) the smallest distance of any evaluated quantity to
    it; ref.min_margin is their minimum. Exact comparisons of discrete outputs and gradient
    checks pick scenes where these are comfortably positive. ref.stopped_pixels counts the
    pixels where compositing stopped at t_min.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from gsffkit.engine.render.api import RenderSettings


@dataclass
class ReferenceOutput:
    rgb: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray
    features: np.ndarray | None
    visible: np.ndarray
    touched: np.ndarray
    radii: np.ndarray
    min_margin: float
    margins: dict  # per discontinuity: depth, clamp, cutoff, alpha_min, alpha_max, t_min
    stopped_pixels: int  # pixels where compositing stopped at t_min


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def twist_matrix_exp(xi) -> np.ndarray:
    """exp of the se(3) hat matrix [[skew(theta), rho], [0, 0]] for xi = [rho, theta]."""
    xi = _np(xi).reshape(6)
    rho, th = xi[:3], xi[3:]
    hat = np.zeros((4, 4))
    hat[:3, :3] = [[0.0, -th[2], th[1]], [th[2], 0.0, -th[0]], [-th[1], th[0], 0.0]]
    hat[:3, 3] = rho
    norm = np.abs(hat).sum()
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    a = hat / (2.0 ** squarings)
    result = np.eye(4)
    term = np.eye(4)
    for k in range(1, 30):
        term = term @ a / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def reference_render(means, log_scales, opacity_logits, colors, camera, features=None,
                     pose_delta=None, settings: RenderSettings = RenderSettings()) -> ReferenceOutput:
    means = _np(means).reshape(-1, 3)
    n = means.shape[0]
    log_scales = _np(log_scales).reshape(n)
    opacity_logits = _np(opacity_logits).reshape(n)
    colors = _np(colors).reshape(n, 3)
    feats = None if features is None else _np(features).reshape(n, -1)
    W = _np(camera.world_to_cam)
    if pose_delta is not None:
        W = twist_matrix_exp(pose_delta) @ W
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    width, height = int(camera.width), int(camera.height)
    s = settings
    margins = {k: [math.inf] for k in ("depth", "clamp", "cutoff", "alpha_min", "alpha_max", "t_min")}

    # ---- projection, one Gaussian at a time ----------------------------------------------------
    lim_xp = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_xn = cx / fx + 0.3 * (0.5 * width / fx)
    lim_yp = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_yn = cy / fy + 0.3 * (0.5 * height / fy)
    radii = np.zeros(n, dtype=np.int64)
    live = []  # (z, index, u, v, conic a, b, c)
    for i in range(n):
        x, y, z = W[:3, :3] @ means[i] + W[:3, 3]
        margins["depth"].append(min(abs(z - s.near), abs(z - s.far)))
        if z < s.near or z > s.far:
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        xn, yn = x / z, y / z
        margins["clamp"].extend([abs(xn - lim_xp), abs(xn + lim_xn), abs(yn - lim_yp), abs(yn + lim_yn)])
        tx = min(max(xn, -lim_xn), lim_xp)
        ty = min(max(yn, -lim_yn), lim_yp)
        J = np.array([[fx / z, 0.0, -fx * tx / z], [0.0, fy / z, -fy * ty / z]])
        scale = math.exp(log_scales[i])
        cov = scale * scale * (J @ J.T) + s.eps2d * np.eye(2)
        lam_max = float(np.linalg.eigvalsh(cov).max())
        r = math.ceil(s.sigma_extent * math.sqrt(lam_max))
        if u + r <= 0 or u - r >= width or v + r <= 0 or v - r >= height:
            continue
        radii[i] = r
        conic = np.linalg.inv(cov)
        live.append((z, i, u, v, conic[0, 0], conic[0, 1], conic[1, 1]))
    live.sort(key=lambda t: (t[0], t[1]))

    # ---- compositing: every Gaussian against every pixel, in depth order -------------------------
    qx, qy = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    T = np.ones((height, width))
    stopped = np.zeros((height, width), dtype=bool)
    C = np.zeros((height, width, 3))
    D = np.zeros((height, width))
    F = None if feats is None else np.zeros((height, width, feats.shape[1]))
    visible = np.zeros(n, dtype=bool)
    touched = np.zeros(n, dtype=np.int64)
    for z, i, u, v, a, b, c in live:
        dx, dy = qx - u, qy - v
        m = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
        raw = 0.5 * (1.0 + math.tanh(0.5 * opacity_logits[i])) * np.exp(-0.5 * m)
        alpha = np.minimum(s.alpha_max, raw)
        inside = m <= s.sigma_extent ** 2
        strong = alpha >= s.alpha_min
        live_px = ~stopped
        cand = live_px & inside & strong
        stop_now = cand & (T * (1.0 - alpha) < s.t_min)
        blend = cand & ~stop_now
        # Margins to each discontinuity, over the pixels where it matters.
        # (t_min: relative to t_min, the others absolute in their own units.)
        if live_px.any():
            margins["cutoff"].append(float(np.abs(m[live_px] - s.sigma_extent ** 2).min()))
            near = live_px & inside
            margins["alpha_min"].append(float(np.abs(raw[near] - s.alpha_min).min(initial=math.inf)))
            margins["alpha_max"].append(float(np.abs(raw[near] - s.alpha_max).min(initial=math.inf)))
            margins["t_min"].append(float((np.abs(T * (1.0 - alpha) - s.t_min) / s.t_min)[cand]
                                          .min(initial=math.inf)))
        stopped |= stop_now
        w = np.where(blend, alpha * T, 0.0)
        C += w[..., None] * colors[i]
        D += w * z
        if F is not None:
            F += w[..., None] * feats[i]
        touched[i] = int(blend.sum())
        visible[i] = bool((blend & (T > 0.5)).any())
        T = np.where(blend, T * (1.0 - alpha), T)
    rgb = C + T[..., None] * np.asarray(s.background, dtype=np.float64)
    per_kind = {k: float(min(v)) for k, v in margins.items()}
    return ReferenceOutput(rgb=rgb, depth=D, alpha=1.0 - T, features=F, visible=visible,
                           touched=touched, radii=radii, min_margin=min(per_kind.values()),
                           margins=per_kind, stopped_pixels=int(stopped.sum()))


@dataclass
class Scene:
    """Tensors for one test scene (torch; dtype as asked), shared with other backends' tests."""

    means: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    colors: torch.Tensor
    features: torch.Tensor
    camera: object  # gsffkit.engine.render.api.Camera


def make_scene(seed: int, n: int = 120, width: int = 40, height: int = 30, n_features: int = 4,
               dtype=None, device="cpu") -> Scene:
    """A random scene mixing the hard cases: an overlapping cluster in front of the camera,
    Gaussians straddling the image border, some behind the camera or beyond ``far``, some
    outside the frustum, tiny (sub-pixel) and huge ones, and a non-trivial camera pose."""
    from gsffkit.engine.render.api import Camera

    dtype = dtype or torch.float64
    g = np.random.default_rng(seed)
    fx = fy = 0.9 * width
    cx, cy = 0.5 * width + 0.3, 0.5 * height - 0.2
    kinds = g.choice(6, size=n, p=[0.4, 0.2, 0.1, 0.1, 0.1, 0.1])
    pts_cam = np.zeros((n, 3))
    log_s = np.zeros(n)
    for i, kind in enumerate(kinds):
        z = g.uniform(1.0, 4.0)
        if kind == 0:  # cluster in view
            u, v = g.uniform(0.2, 0.8) * width, g.uniform(0.2, 0.8) * height
            ls = g.uniform(-3.5, -2.0)
        elif kind == 1:  # near the image border
            u = g.choice([g.uniform(-3, 3), width + g.uniform(-3, 3)])
            v = g.uniform(-3, height + 3)
            ls = g.uniform(-3.5, -2.0)
        elif kind == 2:  # behind the camera or beyond far
            u, v = g.uniform(0, width), g.uniform(0, height)
            z = g.choice([-g.uniform(0.1, 3.0), 0.0, 200.0])
            ls = g.uniform(-3.0, -1.0)
        elif kind == 3:  # outside the frustum: small ones are culled, big ones reach in
            u, v = g.choice([-0.5 * width, 1.5 * width]), g.uniform(-0.5 * height, 1.5 * height)
            ls = g.choice([-3.0, g.uniform(-1.5, -0.5)])
        elif kind == 4:  # tiny
            u, v = g.uniform(0, width), g.uniform(0, height)
            ls = g.uniform(-9.0, -6.0)
        else:  # huge
            u, v = g.uniform(0, width), g.uniform(0, height)
            ls = g.uniform(-0.5, 0.5)
        zz = z if z != 0.0 else 1.0
        pts_cam[i] = [(u - cx) / fx * zz, (v - cy) / fy * zz, z]
        log_s[i] = ls
    # Put the scene in a world frame and give the camera the matching pose.
    cam_to_world = twist_matrix_exp(g.normal(scale=[0.3, 0.3, 0.3, 0.2, 0.2, 0.2]))
    means_w = pts_cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    world_to_cam = np.linalg.inv(cam_to_world)
    t = lambda a: torch.tensor(a, dtype=dtype, device=device)  # noqa: E731
    camera = Camera(fx, fy, cx, cy, width, height, t(world_to_cam))
    return Scene(means=t(means_w), log_scales=t(log_s), opacity_logits=t(g.normal(scale=2.0, size=n)),
                 colors=t(g.uniform(size=(n, 3))), features=t(g.normal(size=(n, n_features))),
                 camera=camera)
