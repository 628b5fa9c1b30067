"""gsplat's own ``rasterization()`` on CPU tensors, for testing our gsplat adapter without a GPU.

gsplat has no CPU path: ``rasterization()`` (pure Python) calls four compiled CUDA primitives.
:func:`patch_gsplat_for_cpu` swaps those names in ``gsplat.rendering`` for CPU equivalents,
so that the rest (gsplat's argument handling, render modes, channel layout, its EWA
projection) is gsplat's own code:

- ``fully_fused_projection`` -> gsplat's pure-torch ``_fully_fused_projection`` (covariances
  from ``_quat_scale_to_covar_preci``). Its radii use a fixed 3.33 sigma where the CUDA kernel
  shrinks the extent by opacity; that changes which tiles are visited, never a pixel's value
  (the pixels it adds have alpha below the 1/255 skip).
- ``isect_tiles`` -> a vectorised copy of gsplat's pure-torch ``_isect_tiles`` (whose Python
  loops take seconds for a SLAM map; a test checks the two agree), ``isect_offset_encode`` ->
  gsplat's pure-torch ``_isect_offset_encode``.
- ``rasterize_to_pixels`` -> :func:`rasterize_to_pixels` below, written from gsplat 1.5.3's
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
    """gsplat's ``_isect_tiles`` (same tile ranges, ids and order), vectorised: the
    reference loops over Gaussians and tiles in Python, too slow for a SLAM run."""
    assert not packed and not segmented and sort
    n = means2d.shape[1]
    tmin = torch.floor(means2d / tile_size - radii / tile_size).int()
    tmax = torch.ceil(means2d / tile_size + radii / tile_size).int()
    lim = torch.tensor([tile_width, tile_height], dtype=torch.int32)
    tmin = torch.minimum(tmin.clamp(min=0), lim)
    tmax = torch.minimum(tmax.clamp(min=0), lim)
    span = tmax - tmin  # [I, N, 2]
    per_gauss = span.prod(-1) * (radii > 0).all(-1)  # [I, N]
    flat = per_gauss.flatten().long()
    index = torch.repeat_interleave(torch.arange(flat.numel()), flat)  # image * N + Gaussian
    # Position of every intersection within its Gaussian's rectangle, row-major (x fastest).
    first = torch.cumsum(flat, 0) - flat
    local = torch.arange(index.numel()) - first[index]
    sx = span.reshape(-1, 2)[index, 0].long()
    x = tmin.reshape(-1, 2)[index, 0].long() + local % sx
    y = tmin.reshape(-1, 2)[index, 1].long() + local // sx
    tile_id = y * tile_width + x
    image_id = index // n
    tile_n_bits = (tile_width * tile_height).bit_length()
    depth_bits = depths.reshape(-1).float().contiguous().view(torch.int32)[index].long() & 0xFFFFFFFF
    isect_ids = (((image_id << tile_n_bits) | tile_id) << 32) | depth_bits
    isect_ids, order = torch.sort(isect_ids, stable=True)
    return per_gauss.int(), isect_ids, index[order].int()


def isect_offset_encode(isect_ids, n_images, tile_width, tile_height):
    from gsplat.cuda import _torch_impl

    return _torch_impl._isect_offset_encode(isect_ids, n_images, tile_width, tile_height)


def rasterize_to_pixels(means2d, conics, colors, opacities, image_width, image_height,
                        tile_size, isect_offsets, flatten_ids, backgrounds=None, packed=False,
                        absgrad=False):
    """[C, H, W, D] colours and [C, H, W, 1] alphas, the CUDA kernel's rules (module doc),
    all tiles at once: each tile's list padded to the longest with alpha-0 slots."""
    assert not packed
    n_cams, n = means2d.shape[:2]
    d = colors.shape[-1]
    tiles_y, tiles_x = isect_offsets.shape[-2:]
    n_tiles = n_cams * tiles_y * tiles_x
    start = isect_offsets.reshape(-1).long()
    count = torch.diff(start, append=torch.tensor([flatten_ids.numel()])).clamp(min=0)
    slots = max(int(count.max()) if n_tiles else 0, 1)
    pos = start[:, None] + torch.arange(slots)[None, :]  # [tiles, slots]
    used = torch.arange(slots)[None, :] < count[:, None]
    padded = torch.cat([flatten_ids.long(), torch.zeros(1, dtype=torch.long)])  # unused slots: 0
    ids = padded[torch.where(used, pos, torch.full_like(pos, flatten_ids.numel()))]
    cam, g = ids // n, ids % n  # flattened (camera, Gaussian) index
    # Pixel centres of every tile, [tiles, P] with P = tile_size^2 (some outside the image).
    t = torch.arange(n_tiles)
    ty, tx = (t // tiles_x) % tiles_y, t % tiles_x
    py, px = torch.meshgrid(torch.arange(tile_size), torch.arange(tile_size), indexing="ij")
    ys = ty[:, None] * tile_size + py.reshape(1, -1)
    xs = tx[:, None] * tile_size + px.reshape(1, -1)
    dt = means2d.dtype
    dx = (xs.to(dt) + 0.5)[:, None, :] - means2d[cam, g, 0][..., None]  # [tiles, slots, P]
    dy = (ys.to(dt) + 0.5)[:, None, :] - means2d[cam, g, 1][..., None]
    con = conics[cam, g]  # [tiles, slots, 3]
    sigma = (0.5 * (con[..., 0:1] * dx * dx + con[..., 2:3] * dy * dy)
             + con[..., 1:2] * dx * dy)
    alpha = torch.clamp_max(opacities[cam, g][..., None] * torch.exp(-sigma), ALPHA_CLAMP)
    ok = used[..., None] & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
    a = torch.where(ok, alpha, torch.zeros_like(alpha))

    def t_front(a):  # transmittance in front of each slot
        return torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], 1), 1)

    # The first Gaussian that would leave T <= 1e-4 and all after it are not blended (T only
    # falls, so "after" is the same test).
    a = torch.where(ok & (t_front(a) * (1 - a) > T_DONE), a, torch.zeros_like(a))
    tf = t_front(a)
    w = a * tf  # [tiles, slots, P]
    c = torch.einsum("tsp,tsd->tpd", w, colors[cam, g])  # [tiles, P, D]
    acc = 1 - tf[:, -1] * (1 - a[:, -1])  # [tiles, P]
    # Back to images: pixel (cam, y, x) is slot (tile, y % ts * ts + x % ts).
    yy, xx = torch.meshgrid(torch.arange(image_height), torch.arange(image_width), indexing="ij")
    local = (yy % tile_size) * tile_size + xx % tile_size
    tile_of_px = (yy // tile_size) * tiles_x + xx // tile_size
    src = ((torch.arange(n_cams)[:, None, None] * tiles_y * tiles_x + tile_of_px) * tile_size ** 2
           + local)  # [C, H, W]
    img_c = c.reshape(-1, d)[src]
    img_a = acc.reshape(-1)[src][..., None]
    if backgrounds is not None:
        img_c = img_c + backgrounds[:, None, None, :] * (1 - img_a)
    return img_c, img_a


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
