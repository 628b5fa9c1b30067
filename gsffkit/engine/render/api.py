"""The renderer's one public function and its typed records. Every backend implements the
same math, spelled out here so that they agree to float tolerance.

Projection (per Gaussian i; world_to_cam W = se3_exp(pose_delta) @ camera.world_to_cam):
    p = W[:3,:3] @ mean + W[:3,3];  x, y, z = p
    culled if z < near or z > far
    u = fx * x / z + cx,  v = fy * y / z + cy            (pixel centres at integer + 0.5)
    s = exp(log_scale)                                      (isotropic, world units)
    J = [[fx/z, 0, -fx*tx/z], [0, fy/z, -fy*ty/z]] with tx = clamp(x/z, -lim_xn, lim_xp),
        ty likewise; lim_xp = (W_img - cx)/fx + 0.3*(0.5*W_img/fx),
        lim_xn = cx/fx + 0.3*(0.5*W_img/fx)  (same for y with H_img, cy, fy; gsplat's clamp)
    cov2d = s^2 * J @ J^T + eps2d * I                       (eps2d = 0.3, gsplat's low-pass)
    conic = inverse(cov2d) = [[a, b], [b, c]]
    radius = ceil(sigma_extent * sqrt(lambda_max(cov2d)))  (pixels; culled if the square
             [u-radius, u+radius] x [v-radius, v+radius] misses the image)
Compositing (per pixel centre q = (px + 0.5, py + 0.5), Gaussians sorted by z ascending,
ties by index; tiles of tile_size^2 pixels are only an acceleration structure, the result
does not depend on them):
    d = q - (u, v);  m = a*dx^2 + 2*b*dx*dy + c*dy^2
    skip if m > sigma_extent^2                             (3-sigma ellipse cut-off)
    alpha = min(alpha_max, sigmoid(opacity_logit) * exp(-0.5 * m));  skip if alpha < alpha_min
    if T * (1 - alpha) < t_min: stop this pixel (this Gaussian not blended)
    C += colour * alpha * T;  D += z * alpha * T;  F += f * alpha * T;  T *= (1 - alpha)
    rgb = C + T * background; depth = D (not normalised, MonoGS); alpha = 1 - T
Per-Gaussian outputs:
    visible[i]: blended at >= 1 pixel with transmittance T (before it) > 0.5 (GSFF's rule)
    touched[i]: number of pixels where it was blended
    radii[i]:   the radius above (0 if culled)
Features: blended with the same weights but with geometry (means, scales, opacities, pose)
detached, so their gradient reaches only ``features``. With ``render_features=False`` no
feature work is done at all.
"""

from __future__ import annotations

import torch

from gsffkit.engine.render import backends
from gsffkit.engine.render.backends import select_backend
from gsffkit.engine.render.types import Backend, Camera, RenderOutput, RenderSettings, surface_depth


def render(
    means: torch.Tensor,
    log_scales: torch.Tensor,
    opacity_logits: torch.Tensor,
    colors: torch.Tensor,
    camera: Camera,
    *,
    features: torch.Tensor | None = None,
    pose_delta: torch.Tensor | None = None,
    render_features: bool = False,
    per_gaussian: bool = True,
    settings: RenderSettings = RenderSettings(),
) -> RenderOutput:
    """Render isotropic Gaussians.

    Args:
        means: [N, 3] world positions.
        log_scales: [N] (or [N, 1]) log standard deviation in world units.
        opacity_logits: [N] (or [N, 1]) pre-sigmoid opacity.
        colors: [N, 3] RGB (already activated; the map stores RGB directly).
        camera: intrinsics, size and world_to_cam.
        features: [N, F] semantic features, required when ``render_features``.
        pose_delta: [6] twist [rho, theta] applied on the left of world_to_cam in torch,
            so the pose gets gradients on every backend.
        render_features: produce ``features`` output (and its backward).
        per_gaussian: produce ``visible``, ``touched`` and ``radii`` (False: they are None).
            The cpu and torch backends get them from compositing for free; the gsplat backend
            needs an extra no-grad pass for them, which False skips (mapping's and the
            feature pass's renders never read them).
        settings: rasterization constants and the backend.
    """
    return backends.dispatch(means, log_scales, opacity_logits, colors, camera, features=features,
                    pose_delta=pose_delta, render_features=render_features,
                    per_gaussian=per_gaussian, settings=settings)


def per_gaussian_is_free(settings: RenderSettings, device: torch.device | str) -> bool:
    """Whether ``render(..., per_gaussian=True)`` costs nothing extra with these settings on
    ``device`` (cpu and torch backends: compositing yields visible/touched/radii anyway;
    gsplat: they need an extra pass). Loops that need them only from their last render ask
    for them there when they are not free."""
    return backends.per_gaussian_is_free(settings, device)


__all__ = ["Backend", "Camera", "RenderOutput", "RenderSettings", "per_gaussian_is_free", "render", "select_backend",
           "surface_depth"]
