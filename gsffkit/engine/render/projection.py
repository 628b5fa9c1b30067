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

from gsffkit.engine.render.api import Camera, RenderSettings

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
    x, y, z = p.unbind(-1)
    in_depth = (z >= settings.near) & (z <= settings.far)
    # Gaussians outside [near, far] are culled; give them a harmless depth so that nothing
    # below divides by zero or produces NaN that could leak into gradients through `where`.
    z_safe = torch.where(in_depth, z, torch.ones_like(z))
    inv_z = 1.0 / z_safe
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    xn, yn = x * inv_z, y * inv_z
    u = fx * xn + cx
    v = fy * yn + cy

    # gsplat's clamp of the normalised coordinates used in the Jacobian (not in u, v).
    w_img, h_img = float(camera.width), float(camera.height)
    lim_xp = (w_img - cx) / fx + 0.3 * (0.5 * w_img / fx)
    lim_xn = cx / fx + 0.3 * (0.5 * w_img / fx)
    lim_yp = (h_img - cy) / fy + 0.3 * (0.5 * h_img / fy)
    lim_yn = cy / fy + 0.3 * (0.5 * h_img / fy)
    tx = xn.clamp(-lim_xn, lim_xp)
    ty = yn.clamp(-lim_yn, lim_yp)

    # cov2d = s^2 J J^T + eps2d I with J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]].
    s2 = torch.exp(2.0 * log_scales)
    k = s2 * inv_z * inv_z
    cov_a = k * (fx * fx) * (1.0 + tx * tx) + settings.eps2d
    cov_b = k * (fx * fy) * (tx * ty)
    cov_c = k * (fy * fy) * (1.0 + ty * ty) + settings.eps2d
    det = cov_a * cov_c - cov_b * cov_b
    finite = torch.isfinite(det) & (det > 0)
    det_safe = torch.where(finite, det, torch.ones_like(det))
    conic = torch.stack([cov_c / det_safe, -cov_b / det_safe, cov_a / det_safe], dim=-1)

    with torch.no_grad():
        half_diff = 0.5 * (cov_a - cov_c)
        lam_max = 0.5 * (cov_a + cov_c) + torch.sqrt(half_diff * half_diff + cov_b * cov_b)
        r = torch.ceil(settings.sigma_extent * torch.sqrt(lam_max))
        finite = finite & torch.isfinite(r) & torch.isfinite(u) & torch.isfinite(v)
        r = torch.where(finite, r, torch.zeros_like(r)).clamp(max=RADIUS_CAP)
        on_screen = ((u + r > 0) & (u - r < w_img) & (v + r > 0) & (v - r < h_img))
        keep = in_depth & finite & on_screen
        radius = torch.where(keep, r, torch.zeros_like(r)).to(torch.int64)

    return Projection(z=z, uv=torch.stack([u, v], dim=-1), conic=conic, radius=radius, keep=keep)
