"""gsplat's own ``rasterization()`` on CPU tensors, for testing our gsplat adapter without a GPU.

gsplat has no CPU path: ``rasterization()`` (pure Python) calls four compiled CUDA primitives.
:func:`patch_gsplat_for_cpu` swaps those names in ``gsplat.rendering`` for CPU equivalents,
so that everything else (gsplat's argument handling, render modes, channel layout, the EWA
projection and tile intersection) is gsplat's own code:

- ``fully_fused_projection`` -> gsplat's pure-torch ``_fully_fused_projection`` (covariances
  from ``_quat_scale_to_covar_preci``). Its radii use a fixed 3.33 sigma where the CUDA kernel
  shrinks the extent by opacity; that changes which tiles are visited, never a pixel's value
  (the pixels it adds have alpha below the 1/255 skip).
- ``isect_tiles`` / ``isect_offset_encode`` -> gsplat's pure-torch ``_isect_tiles`` /
  ``_isect_offset_encode`` (Python loops: small scenes only).
- ``rasterize_to_pixels`` -> :func:`rasterize_to_pixels` below, written from gsplat 1.5's
  ``RasterizeToPixels3DGSFwd.cu``: per tile, Gaussians in their sorted order; sigma =
  conic.x dx^2 / 2 + conic.y dx dy + conic.z dy^2 / 2 at the pixel centre, alpha =
  min(0.999, o exp(-sigma)), skipped when sigma < 0 or alpha < 1/255; a pixel is done
  (exclusively) at the first Gaussian that would leave T <= 1e-4; output colour sum w c,
  alpha 1 - T. Differentiable by autograd, where the CUDA op has its own backward.

So a test through this checks the adapter (argument mapping, depth channel, background,
the detached feature pass, the pose gradient through ``viewmats``) against gsplat's real
front end, not gsplat's CUDA kernels: those are for ``scripts/gpu_check.sh``.
"""

from __future__ import annotations

import torch

ALPHA_THRESHOLD = 1.0 / 255.0  # gsplat's Common.h
ALPHA_CLAMP = 0.999
T_DONE = 1e-4


def fully_fused_projection(means, covars, quats, scales, viewmats, Ks, width, height,
                           eps2d=0.3, packed=False, near_plane=0.01, far_plane=1e10,
                           radius_clip=0.0, sparse_grad=False, calc_compensations=False,
                           camera_model="pinhole", opacities=None):
    from gsplat.cuda import _torch_impl

    # Only what the adapter uses; anything else would mean the adapter changed.
    assert covars is None and not packed and not calc_compensations and radius_clip == 0.0
    covars, _ = _torch_impl._quat_scale_to_covar_preci(quats, scales, compute_covar=True,
                                                       compute_preci=False)
    return _torch_impl._fully_fused_projection(means, covars, viewmats, Ks, width, height,
                                               eps2d, near_plane, far_plane,
                                               calc_compensations, camera_model)


def isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height, sort=True,
                segmented=False, packed=False, n_images=None, image_ids=None,
                gaussian_ids=None):
    from gsplat.cuda import _torch_impl

    assert not packed and not segmented
    return _torch_impl._isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height,
                                    sort)


def isect_offset_encode(isect_ids, n_images, tile_width, tile_height):
    from gsplat.cuda import _torch_impl

    return _torch_impl._isect_offset_encode(isect_ids, n_images, tile_width, tile_height)


def rasterize_to_pixels(means2d, conics, colors, opacities, image_width, image_height,
                        tile_size, isect_offsets, flatten_ids, backgrounds=None, packed=False,
                        absgrad=False):
    """[C, H, W, D] colours and [C, H, W, 1] alphas, the CUDA kernel's rules (module doc)."""
    assert not packed
    n_cams, n = means2d.shape[:2]
    d = colors.shape[-1]
    tiles_y, tiles_x = isect_offsets.shape[-2:]
    bounds = isect_offsets.flatten().tolist() + [int(flatten_ids.numel())]
    imgs_c, imgs_a = [], []
    for cam in range(n_cams):
        img_c = means2d.new_zeros(image_height, image_width, d)
        img_a = means2d.new_zeros(image_height, image_width, 1)
        for ty in range(tiles_y):
            for tx in range(tiles_x):
                t = (cam * tiles_y + ty) * tiles_x + tx
                ids = flatten_ids[bounds[t]:bounds[t + 1]].long()
                y0, x0 = ty * tile_size, tx * tile_size
                y1, x1 = min(y0 + tile_size, image_height), min(x0 + tile_size, image_width)
                if ids.numel() == 0:
                    continue
                g = ids % n  # flattened (camera, Gaussian) index
                ys, xs = torch.meshgrid(torch.arange(y0, y1, dtype=means2d.dtype) + 0.5,
                                        torch.arange(x0, x1, dtype=means2d.dtype) + 0.5,
                                        indexing="ij")
                dx = xs.reshape(1, -1) - means2d[cam, g, 0:1]  # [L, P]
                dy = ys.reshape(1, -1) - means2d[cam, g, 1:2]
                con = conics[cam, g]
                sigma = (0.5 * (con[:, 0:1] * dx * dx + con[:, 2:3] * dy * dy)
                         + con[:, 1:2] * dx * dy)
                alpha = torch.clamp_max(opacities[cam, g][:, None] * torch.exp(-sigma),
                                        ALPHA_CLAMP)
                ok = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
                a = torch.where(ok, alpha, torch.zeros_like(alpha))
                # T in front of each Gaussian; the first one that would leave T <= 1e-4 and
                # all after it are not blended (T only falls, so "after" is the test itself).
                t_front = torch.cumprod(torch.cat([torch.ones_like(a[:1]), 1 - a[:-1]]), 0)
                a = torch.where(ok & (t_front * (1 - a) > T_DONE), a, torch.zeros_like(a))
                t_front = torch.cumprod(torch.cat([torch.ones_like(a[:1]), 1 - a[:-1]]), 0)
                w = a * t_front  # [L, P]
                c = w.t() @ colors[cam, g]  # [P, D]
                acc = 1 - t_front[-1] * (1 - a[-1])
                img_c = img_c.index_put((torch.arange(y0, y1)[:, None],
                                         torch.arange(x0, x1)[None, :]),
                                        c.reshape(y1 - y0, x1 - x0, d))
                img_a = img_a.index_put((torch.arange(y0, y1)[:, None],
                                         torch.arange(x0, x1)[None, :]),
                                        acc.reshape(y1 - y0, x1 - x0, 1))
        if backgrounds is not None:
            img_c = img_c + backgrounds[cam] * (1 - img_a)
        imgs_c.append(img_c)
        imgs_a.append(img_a)
    return torch.stack(imgs_c), torch.stack(imgs_a)


def patch_gsplat_for_cpu(monkeypatch) -> None:
    """Point ``gsplat.rendering``'s CUDA primitives at the CPU versions above and let the
    adapter accept CPU tensors (``available`` otherwise refuses anything but CUDA)."""
    import gsplat.rendering

    from gsffkit.engine.render import backends, gsplat_backend

    for fn in (fully_fused_projection, isect_tiles, isect_offset_encode, rasterize_to_pixels):
        monkeypatch.setattr(gsplat.rendering, fn.__name__, fn)
    monkeypatch.setattr(gsplat_backend, "available", lambda device: (True, ""))
    # A fresh availability cache for the test; the real one comes back with the patch undone.
    monkeypatch.setattr(backends, "_AVAILABILITY", {})
