"""Projection of isotropic Gaussians to the image plane, in torch (any device, any float dtype).

This is the first half of the math in :mod:`gsffkit.engine.render.api`: camera-space means,
pixel centres (u, v), the EWA 2D covariance with gsplat's Jacobian clamp and eps2d low-pass,
its inverse (the conic), the 3-sigma screen radius and near/far/off-screen culling. It is
differentiable in the means, log-scales and the pose (``camera.world_to_cam``); the radius and
the culling mask carry no gradient. Shared by the torch backend; other backends may use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from gsffkit.engine.render.types import Camera, RenderSettings

# Radii are reported as int32; a Gaussian a few pixels in front of the camera can have an
# astronomically large radius, so it is clamped here (larger than any image we render).
RADIUS_CAP = 1 << 24


@dataclass
class Projection:
    """Per-Gaussian screen-space quantities ([N] each unless stated)."""

    z: torch.Tensor  # camera-space depth, differentiable
    uv: torch.Tensor  # [N, 2] pixel coordinates of the mean (pixel centres at integer + 0.5)
    conic: torch.Tensor  # [N, 3] (a, b, c) of the inverse 2D covariance [[a, b], [b, c]]
    radius: torch.Tensor  # int64 screen radius in pixels, 0 where culled (no grad)
    keep: torch.Tensor  # bool, not culled (in front, within far, square hits the image)


def project(means: torch.Tensor, log_scales: torch.Tensor, camera: Camera,
            settings: RenderSettings) -> Projection:
    """Project ``means`` [N, 3] with isotropic ``log_scales`` [N] through ``camera``.

    ``camera.world_to_cam`` is the effective pose (any pose delta already applied) and must
    have the dtype and device of ``means``.
    """
    W = camera.world_to_cam
    p = means @ W[:3, :3].transpose(0, 1) + W[:3, 3]
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    w_img, h_img = float(camera.width), float(camera.height)

    # Pass 1, no grad: which Gaussians survive culling, and their radius.
    with torch.no_grad():
        x, y, z = p.unbind(-1)
        a, b, c = _cov2d(x, y, z, log_scales, fx, fy, cx, cy, w_img, h_img, settings.eps2d)
        half_diff = 0.5 * (a - c)
        lam_max = 0.5 * (a + c) + torch.sqrt(half_diff * half_diff + b * b)
        r = torch.ceil(settings.sigma_extent * torch.sqrt(lam_max))
        u = fx * x / z + cx
        v = fy * y / z + cy
        det = a * c - b * b
        finite = (torch.isfinite(det) & (det > 0) & torch.isfinite(r)
                  & torch.isfinite(u) & torch.isfinite(v))
        in_depth = (z >= settings.near) & (z <= settings.far)
        r = torch.where(finite, r, torch.zeros_like(r)).clamp(max=RADIUS_CAP)
        on_screen = (u + r > 0) & (u - r < w_img) & (v + r > 0) & (v - r < h_img)
        keep = in_depth & finite & on_screen
        radius = torch.where(keep, r, torch.zeros_like(r)).to(torch.int64)

    # Pass 2, differentiable: culled Gaussians get harmless stand-in values through `where`,
    # so that nothing overflows or divides by zero and their gradients are exactly zero.
    x, y, z = p.unbind(-1)
    xs = torch.where(keep, x, torch.zeros_like(x))
    ys = torch.where(keep, y, torch.zeros_like(y))
    zs = torch.where(keep, z, torch.ones_like(z))
    ls = torch.where(keep, log_scales, torch.zeros_like(log_scales))
    a, b, c = _cov2d(xs, ys, zs, ls, fx, fy, cx, cy, w_img, h_img, settings.eps2d)
    det = a * c - b * b
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)
    u = fx * xs / zs + cx
    v = fy * ys / zs + cy
    return Projection(z=z, uv=torch.stack([u, v], dim=-1), conic=conic, radius=radius, keep=keep)


def _cov2d(x, y, z, log_scales, fx, fy, cx, cy, w_img, h_img, eps2d):
    """Entries (a, b, c) of cov2d = s^2 J J^T + eps2d I, J with gsplat's clamp."""
    lim_xp = (w_img - cx) / fx + 0.3 * (0.5 * w_img / fx)
    lim_xn = cx / fx + 0.3 * (0.5 * w_img / fx)
    lim_yp = (h_img - cy) / fy + 0.3 * (0.5 * h_img / fy)
    lim_yn = cy / fy + 0.3 * (0.5 * h_img / fy)
    inv_z = 1.0 / z
    tx = (x * inv_z).clamp(-lim_xn, lim_xp)
    ty = (y * inv_z).clamp(-lim_yn, lim_yp)
    k = torch.exp(2.0 * log_scales) * inv_z * inv_z
    a = k * (fx * fx) * (1.0 + tx * tx) + eps2d
    b = k * (fx * fy) * (tx * ty)
    c = k * (fy * fy) * (1.0 + ty * ty) + eps2d
    return a, b, c
