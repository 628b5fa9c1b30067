"""Pure-PyTorch renderer backend: vectorised, autograd backward, any device and float dtype.

The reference implementation of :mod:`gsffkit.engine.render.api` and the fallback that always
works. Steps:

1. :func:`~gsffkit.engine.render.projection.project` (u, v, conic, radius, culling).
2. Bin Gaussian-tile pairs with tensor ops, in this backend's own ``COMPOSITE_TILE`` (4 px)
   tiles: a Gaussian goes to every tile of its [u - r, u + r] x [v - r, v + r] square whose
   nearest pixel centre lies within r. Pairs are sorted by (tile, depth, index).
3. Composite tiles in chunks: a padded [tiles, tile^2 pixels, K Gaussians] block per chunk
   (tiles sorted by pair count, so padding stays small). The exponent log(opacity) - m/2 is
   one batched matmul; transmittance is a cumprod. A Gaussian is blended at a pixel iff it
   passes the 3-sigma cut-off and the alpha_min skip and the transmittance after it stays
   >= t_min; skipped Gaussians multiply T by 1, and because T only decreases, "after the first
   termination nothing blends" is the same mask.

The result does not depend on the tile size (tested). Memory: ``CHUNK_ELEMENTS`` padded slots
are worked on at once; autograd keeps a few tensors per padded slot of every chunk for the
backward unless the render exceeds ``RECOMPUTE_ABOVE`` slots, when chunks are checkpointed.
``stats``: backend, pairs (Gaussian-pixel pairs evaluated: real slots x in-image pixels),
tile_pairs (Gaussian-tile pairs after binning), seconds_forward.
"""

from __future__ import annotations

import math
import time

import torch

from gsffkit.engine.render.projection import project
from gsffkit.engine.render.types import Camera, RenderOutput, RenderSettings

COMPOSITE_TILE: int | None = 4
"""Tile edge this backend bins and composites with, whatever ``settings.tile_size`` says (the
result does not depend on it; None: use settings.tile_size). Our measurement, 320x240 with 30k
SLAM-sized Gaussians on one CPU thread (benchmarks/render_torch.py): 4 px takes 0.65x the CPU
time of 16 px and beats 2 and 8 px (a 16x16 tile makes every pair evaluate 256 pixels; at
2 px the pair sort dominates). Small tiles also keep the tile-centred expansion of the
exponent accurate: float32 rounding ~1e-6 at <= 8 px, ~1e-5 at 16-32 px."""

RECOMPUTE_ABOVE = 1 << 26
"""Padded (tile, pixel, Gaussian) slots per render (64M) above which chunks are checkpointed
(recomputed in the backward, ~1.7x the time) so that memory stays bounded by one chunk. Our
measurement, float32 on CPU: ~37 bytes of process memory per padded slot without it (640x480,
100k Gaussians: 35M slots, 1.3 GB), so 64M slots is ~2.4 GB."""

CHUNK_ELEMENTS = 1 << 22
"""Padded (tile, pixel, Gaussian) slots composited at once (4M: ~16 MB per float32 temporary;
big enough that per-op overhead is negligible at 320x240, our choice)."""


def available(device: torch.device) -> tuple[bool, str]:
    """The torch backend runs wherever torch does."""
    return True, ""


def render(means: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
           colors: torch.Tensor, camera: Camera, features: torch.Tensor | None,
           render_features: bool, settings: RenderSettings) -> RenderOutput:
    """Render with validated, normalised inputs (see :func:`gsffkit.engine.render.api.render`).

    ``camera.world_to_cam`` is the effective pose; means [N, 3], log_scales [N],
    opacity_logits [N], colors [N, 3], features [N, F] or None.
    """
    t0 = time.perf_counter()
    device, dtype = means.device, means.dtype
    n = means.shape[0]
    height, width = int(camera.height), int(camera.width)
    ts = int(settings.tile_size if COMPOSITE_TILE is None else COMPOSITE_TILE)
    n_tx, n_ty = -(-width // ts), -(-height // ts)
    n_tiles = n_tx * n_ty
    n_pix = ts * ts
    use_features = render_features and features is not None
    n_feat = features.shape[1] if use_features else 0

    proj = project(means, log_scales, camera, settings)

    # ---- binning (no grad) -------------------------------------------------------------------
    with torch.no_grad():
        idx = torch.nonzero(proj.keep, as_tuple=False).squeeze(1)
        uv_k = proj.uv[idx].detach()
        r_k = proj.radius[idx].to(uv_k.dtype)
        tx0 = torch.floor((uv_k[:, 0] - r_k) / ts).clamp(0, n_tx - 1).to(torch.int64)
        tx1 = torch.floor((uv_k[:, 0] + r_k) / ts).clamp(0, n_tx - 1).to(torch.int64)
        ty0 = torch.floor((uv_k[:, 1] - r_k) / ts).clamp(0, n_ty - 1).to(torch.int64)
        ty1 = torch.floor((uv_k[:, 1] + r_k) / ts).clamp(0, n_ty - 1).to(torch.int64)
        span_x = tx1 - tx0 + 1
        per_g = span_x * (ty1 - ty0 + 1)
        total = int(per_g.sum().item()) if idx.numel() else 0
        owner = torch.repeat_interleave(torch.arange(idx.numel(), device=device), per_g)
        first = torch.cumsum(per_g, 0) - per_g
        local = torch.arange(total, device=device) - first[owner]  # index inside the square
        sx = span_x[owner]
        pair_tx = tx0[owner] + local % sx
        pair_ty = ty0[owner] + local // sx
        # Drop the square's corner tiles: a pixel centre q with m <= sigma_extent^2 has
        # |q - (u, v)| <= sigma_extent * sqrt(lambda_max) <= radius, so a tile whose nearest
        # pixel centre is farther than the radius cannot blend (exact, not a heuristic).
        gap_x = torch.clamp(torch.maximum(pair_tx * ts + 0.5 - uv_k[owner, 0],
                                          uv_k[owner, 0] - (pair_tx * ts + ts - 0.5)), min=0.0)
        gap_y = torch.clamp(torch.maximum(pair_ty * ts + 0.5 - uv_k[owner, 1],
                                          uv_k[owner, 1] - (pair_ty * ts + ts - 0.5)), min=0.0)
        near = gap_x * gap_x + gap_y * gap_y <= r_k[owner] * r_k[owner]
        pair_g = idx[owner[near]]
        pair_tile = (pair_ty * n_tx + pair_tx)[near]
        # Depth order with ties by index: a stable sort of z gives every Gaussian a rank.
        order = torch.sort(proj.z.detach(), stable=True).indices
        rank = torch.empty_like(order)
        rank[order] = torch.arange(n, device=device)
        key = pair_tile * max(n, 1) + rank[pair_g]
        perm = torch.sort(key).indices
        pair_g = pair_g[perm]
        pair_tile = pair_tile[perm]
        counts = torch.bincount(pair_tile, minlength=n_tiles)
        starts = torch.cumsum(counts, 0) - counts
        tile_order = torch.sort(counts, stable=True).indices
        counts_sorted = counts[tile_order].tolist()

        # Pixel grid of a tile: integer offsets, and the monomials of the pixel centres in
        # tile-centred coordinates; each tile's centre in image coordinates.
        lp = torch.arange(n_pix, device=device)
        pix_x, pix_y = lp % ts, lp // ts
        qx = pix_x.to(dtype) + 0.5 - 0.5 * ts
        qy = pix_y.to(dtype) + 0.5 - 0.5 * ts
        phi = torch.stack([qx * qx, qx * qy, qy * qy, qx, qy, torch.ones_like(qx)], dim=1)
        tile_ids = torch.arange(n_tiles, device=device)
        origin_x, origin_y = (tile_ids % n_tx) * ts, (tile_ids // n_tx) * ts

    uv, conic, z = proj.uv, proj.conic, proj.z
    log_opac = torch.nn.functional.logsigmoid(opacity_logits)
    # Colour and depth are blended with one batched matmul: [N, 4] = (r, g, b, z).
    values = torch.cat([colors, z[:, None]], dim=1)

    out_cd, out_t, out_f = [], [], []
    touched = torch.zeros(n, dtype=torch.int64, device=device)
    visible = torch.zeros(n, dtype=torch.int64, device=device)  # count of pixels with T > 0.5
    pairs_evaluated = 0

    # Autograd would keep ~10 [Tc, P, K] tensors of every chunk until the backward; above
    # RECOMPUTE_ABOVE padded slots in all, chunks are checkpointed instead.
    padded = sum(counts_sorted) * n_pix
    recompute = padded > RECOMPUTE_ABOVE
    pos = 0
    while pos < n_tiles:
        k_max = counts_sorted[pos]
        if k_max == 0:
            # Tiles with no Gaussians: everything stays at the background.
            end = pos + 1
            while end < n_tiles and counts_sorted[end] == 0:
                end += 1
            m_t = end - pos
            out_cd.append(torch.zeros(m_t, n_pix, 4, dtype=dtype, device=device))
            out_t.append(torch.ones(m_t, n_pix, dtype=dtype, device=device))
            if use_features:
                out_f.append(torch.zeros(m_t, n_pix, n_feat, dtype=features.dtype, device=device))
            pos = end
            continue
        # Grow the chunk while the padded block stays within budget (tiles ascend in count).
        end = pos + 1
        while end < n_tiles and (end + 1 - pos) * n_pix * counts_sorted[end] <= CHUNK_ELEMENTS:
            end += 1
        k_max = counts_sorted[end - 1]
        tiles = tile_order[pos:end]
        cd, t_final, f_out, n_pairs = _composite_chunk(
            tiles, k_max, counts, starts, pair_g, origin_x, origin_y, phi, pix_x, pix_y,
            width, height, uv, conic, log_opac, values, features if use_features else None,
            touched, visible, settings, recompute)
        out_cd.append(cd)
        out_t.append(t_final)
        if use_features:
            out_f.append(f_out)
        pairs_evaluated += n_pairs
        pos = end

    inverse = torch.empty_like(tile_order)
    inverse[tile_order] = torch.arange(n_tiles, device=device)
    cd = _tiles_to_image(torch.cat(out_cd, 0)[inverse], n_ty, n_tx, ts, height, width)
    t_img = _tiles_to_image(torch.cat(out_t, 0)[inverse][..., None], n_ty, n_tx, ts,
                            height, width)[..., 0]
    # Keep the outputs attached to the inputs even when nothing was blended (empty map, all
    # culled), so that loss.backward() works and yields zero gradients: a sum over an empty
    # slice is an exact 0 with a grad_fn (no 0 * x, which would turn inf into NaN).
    anchor = values[:0].sum() + log_opac[:0].sum() + conic[:0].sum() + uv[:0].sum()
    cd = cd + anchor
    t_img = t_img + anchor
    bg = torch.tensor(settings.background, dtype=dtype, device=device)
    rgb = cd[..., :3] + t_img[..., None] * bg
    feat_img = None
    if use_features:
        feat_img = _tiles_to_image(torch.cat(out_f, 0)[inverse], n_ty, n_tx, ts, height, width)
        feat_img = feat_img + features[:0].sum()

    return RenderOutput(
        rgb=rgb, depth=cd[..., 3], alpha=1.0 - t_img, features=feat_img,
        visible=visible > 0, touched=touched.to(torch.int32), radii=proj.radius.to(torch.int32),
        stats={"backend": "torch", "pairs": pairs_evaluated, "tile_pairs": int(pair_g.numel()),
               "seconds_forward": time.perf_counter() - t0})


def _composite_chunk(tiles, k_max, counts, starts, pair_g, origin_x, origin_y, phi, pix_x,
                     pix_y, width, height, uv, conic, log_opac, values, features, touched,
                     visible, settings: RenderSettings, recompute: bool):
    """Composite the tiles ``tiles`` [Tc] whose pair lists have at most ``k_max`` entries.

    Returns colour+depth [Tc, P, 4], final transmittance [Tc, P], features [Tc, P, F] or None
    and the number of real (Gaussian, in-image pixel) pairs evaluated; updates ``touched``
    and ``visible`` in place. With ``recompute`` the blend is checkpointed: its [Tc, P, K]
    intermediates are recomputed in the backward instead of kept alive.
    """
    device, dtype = uv.device, uv.dtype
    with torch.no_grad():
        slot = torch.arange(k_max, device=device)
        cnt = counts[tiles]
        valid_slot = slot[None, :] < cnt[:, None]  # [Tc, K]
        gidx = pair_g[(starts[tiles][:, None] + slot[None, :]).clamp(max=max(pair_g.numel() - 1, 0))]
        gidx = torch.where(valid_slot, gidx, torch.zeros_like(gidx))
        in_image = (((origin_x[tiles][:, None] + pix_x[None, :]) < width)
                    & ((origin_y[tiles][:, None] + pix_y[None, :]) < height))  # [Tc, P]
        n_pairs = int((cnt * in_image.sum(1)).sum().item())
        half = 0.5 * pix_x.numel() ** 0.5
        centre = torch.stack([origin_x[tiles], origin_y[tiles]], 1).to(dtype) + half  # [Tc, 2]
        crop = None if bool(in_image.all()) else in_image

    args = (uv, conic, log_opac, values, features)
    if recompute and torch.is_grad_enabled():
        from torch.utils.checkpoint import checkpoint

        cd, t_final, f_out, n_blended, seen = checkpoint(
            _blend, gidx, valid_slot, crop, centre, phi, *args, settings, use_reentrant=False)
    else:
        cd, t_final, f_out, n_blended, seen = _blend(gidx, valid_slot, crop, centre, phi, *args,
                                                     settings)
    with torch.no_grad():
        # Per (tile, slot) counts, then one scatter per Gaussian (padding slots add 0 to 0).
        flat_g = gidx.reshape(-1)
        touched.index_add_(0, flat_g, n_blended.reshape(-1))
        visible.index_add_(0, flat_g, seen.reshape(-1).to(torch.int64))
    return cd, t_final, f_out, n_pairs


def _blend(gidx, valid_slot, crop, centre, phi, uv, conic, log_opac, values, features,
           settings: RenderSettings):
    """Differentiable core of one chunk; no side effects (it may run twice under checkpoint).

    The exponent e = log(opacity) - m/2 of every (tile, pixel, slot) is one batched matmul of
    the pixel monomials ``phi`` [P, 6] (tile-centred coordinates, so the expansion of the
    quadratic form stays well conditioned) with per-slot coefficients [Tc, 6, K]. The 3-sigma
    cut-off and the alpha_min skip are then one comparison with a per-slot threshold
    (m <= s^2 and sigmoid * exp(-m/2) >= alpha_min). Returns colour+depth [Tc, P, 4], final
    T [Tc, P], features [Tc, P, F] or None, blended-pixel counts [Tc, K] and whether the slot
    was blended with T > 0.5 somewhere [Tc, K].
    """
    u = uv[gidx, 0] - centre[:, :1]  # [Tc, K], tile-centred
    v = uv[gidx, 1] - centre[:, 1:]
    g_con = conic[gidx]
    ca, cb, cc = g_con[..., 0], g_con[..., 1], g_con[..., 2]
    lo = log_opac[gidx]
    au_bv = ca * u + cb * v
    bu_cv = cb * u + cc * v
    coef = torch.stack([-0.5 * ca, -cb, -0.5 * cc, au_bv, bu_cv,
                        lo - 0.5 * (u * au_bv + v * bu_cv)], dim=1)  # [Tc, 6, K]
    e = torch.matmul(phi, coef)  # [Tc, P, K] = log(opacity) - m / 2

    with torch.no_grad():
        thr = (lo - 0.5 * settings.sigma_extent ** 2).clamp(
            min=math.log(settings.alpha_min) if settings.alpha_min > 0 else -math.inf)
        thr = torch.where(valid_slot, thr, torch.full_like(thr, math.inf))
        blended = e >= thr[:, None, :]
        if crop is not None:
            blended &= crop[:, :, None]

    a_b = _MaskedAlpha.apply(e, blended, settings.alpha_max)
    t_incl = torch.cumprod(1.0 - a_b, dim=-1)
    with torch.no_grad():
        stopped = bool((t_incl[..., -1] < settings.t_min).any()) if t_incl.shape[-1] else False
        if stopped:
            # Some pixel hits t_min: the Gaussian that would take T below it and everything
            # after it are not blended (T is monotone, so this is a mask on T after each slot).
            blended = blended & (t_incl >= settings.t_min)
    if stopped:
        a_b = _MaskedAlpha.apply(e, blended, settings.alpha_max)
        t_incl = torch.cumprod(1.0 - a_b, dim=-1)
    t_before = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
    weight = a_b * t_before  # [Tc, P, K]
    cd = torch.bmm(weight, values[gidx])  # [Tc, P, 4]
    f_out = None
    if features is not None:
        f_out = torch.bmm(weight.detach().to(features.dtype), features[gidx])
    with torch.no_grad():
        n_blended = blended.sum(1, dtype=torch.int64)
        seen = (blended & (t_before > 0.5)).any(1)
    return cd, t_incl[..., -1], f_out, n_blended, seen


class _MaskedAlpha(torch.autograd.Function):
    """alpha = min(exp(e), alpha_max) where ``mask``, else 0; one fused backward (grad * alpha
    where blended and unclamped), instead of autograd's exp, clamp and where backwards."""

    @staticmethod
    def forward(ctx, e, mask, alpha_max):
        a = torch.exp(e)
        a.clamp_(max=alpha_max)
        a.mul_(mask)
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(a * (a < alpha_max))
        return a

    @staticmethod
    def backward(ctx, grad):
        (d_alpha_d_e,) = ctx.saved_tensors
        return grad * d_alpha_d_e, None, None


def _tiles_to_image(tiles: torch.Tensor, n_ty: int, n_tx: int, ts: int, height: int,
                    width: int) -> torch.Tensor:
    """[n_tiles, ts*ts, C] in row-major tile order -> [H, W, C]."""
    c = tiles.shape[-1]
    img = tiles.reshape(n_ty, n_tx, ts, ts, c).permute(0, 2, 1, 3, 4).reshape(n_ty * ts, n_tx * ts, c)
    return img[:height, :width]
