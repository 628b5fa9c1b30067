"""The gn tracking solver: dense frame-to-model Gauss-Newton between a few renders
(see :mod:`gsffkit.engine.tracking` for the method)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from gsffkit.engine.lie import invert_se3, se3_exp, se3_log
from gsffkit.engine.losses import image_gradient
from gsffkit.engine.render.api import RenderOutput, per_gaussian_is_free
from gsffkit.engine.tracking.common import _detached, _loss, _render, _with_per_gaussian, model_depth
from gsffkit.engine.tracking.config import TrackingConfig, TrackingResult
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)


@dataclass
class _Level:
    """One pyramid level: observation and the rendered model (camera-k) at scale 2^-l."""

    fx: float
    fy: float
    cx: float
    cy: float
    obs_pts: torch.Tensor  # [P, 3] observed points (camera of the observed frame), valid depth only
    obs_grey: torch.Tensor  # [P] observed intensity at those pixels
    obs_color_ok: torch.Tensor  # [P] bool: edge mask and rgb boundary at those pixels
    obs_depth_inv_scale: torch.Tensor | None  # [P] 1 / depth-noise scale of each point; None: all 1
    vert: torch.Tensor  # [h, w, 3] model vertex map (camera k), 0 where invalid
    normal: torch.Tensor  # [h, w, 3] model normals (unit, facing the camera), 0 where invalid
    geo_ok: torch.Tensor  # [h, w] bool, vertex and normal valid
    grey_grad: torch.Tensor | None  # [1, 3, h, w] model intensity, d/du, d/dv (grid_sample); None: no colour term
    color_ok: torch.Tensor | None  # [1, 1, h, w] float: 1 where model intensity (and neighbours) valid


def _pool_masked(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """2x average pooling of [H, W, C] over valid pixels; a coarse pixel is valid only if all
    four fine pixels are (avoids averaging across depth edges and holes)."""
    H, W = valid.shape
    H2, W2 = H // 2, W // 2
    x = x[: 2 * H2, : 2 * W2]
    v = valid[: 2 * H2, : 2 * W2]
    xs = x.reshape(H2, 2, W2, 2, -1)
    vs = v.reshape(H2, 2, W2, 2)
    ok = vs.all(dim=3).all(dim=1)
    return xs.mean(dim=(1, 3)), ok


def _backproject(z: torch.Tensor, fx, fy, cx, cy) -> torch.Tensor:
    """[h, w] depth -> [h, w, 3] camera points at pixel centres (u + 0.5, v + 0.5)."""
    h, w = z.shape
    u = torch.arange(w, device=z.device, dtype=z.dtype) + 0.5
    v = torch.arange(h, device=z.device, dtype=z.dtype) + 0.5
    x = (u[None, :] - cx) / fx * z
    y = (v[:, None] - cy) / fy * z
    return torch.stack([x, y, z], dim=-1)


def _normals(vert: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normals of a vertex map from central differences, oriented towards the camera."""
    dx = torch.zeros_like(vert)
    dy = torch.zeros_like(vert)
    dx[:, 1:-1] = vert[:, 2:] - vert[:, :-2]
    dy[1:-1] = vert[2:] - vert[:-2]
    ok = torch.zeros_like(valid)
    ok[1:-1, 1:-1] = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    n = torch.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = ok & (norm[..., 0] > 0)
    n = n / norm.clamp_min(1e-12)
    flip = (n * vert).sum(-1, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    return n * ok[..., None], ok


def _blur(img: torch.Tensor, passes: int) -> torch.Tensor:
    """``passes`` x separable binomial [1, 2, 1] / 4 blur of an [h, w] image (reflect border)."""
    if passes <= 0:
        return img
    k = torch.tensor([0.25, 0.5, 0.25], dtype=img.dtype, device=img.device)
    x = img[None, None]
    for _ in range(passes):
        x = F.conv2d(F.pad(x, (1, 1, 0, 0), mode="reflect"), k.view(1, 1, 1, 3))
        x = F.conv2d(F.pad(x, (0, 0, 1, 1), mode="reflect"), k.view(1, 1, 3, 1))
    return x[0, 0]


def _smooth_depth(z: torch.Tensor, valid: torch.Tensor, rel_jump: float, dilate: int) -> torch.Tensor:
    """[h, w] bool: no 4-neighbour depth differs by more than ``rel_jump`` x depth, with the
    failing pixels dilated by ``dilate`` pixels. Splatting blends foreground and background
    over a band of ~1-2 pixels at depth edges (and the un-normalised depth there is a mix),
    so the model is only trusted away from them. ``rel_jump <= 0`` disables the test."""
    if rel_jump <= 0:
        return valid
    zz = torch.where(valid, z, torch.zeros_like(z))
    jump = torch.zeros_like(z)
    jump[:, 1:] = torch.maximum(jump[:, 1:], (zz[:, 1:] - zz[:, :-1]).abs())
    jump[:, :-1] = torch.maximum(jump[:, :-1], (zz[:, 1:] - zz[:, :-1]).abs())
    jump[1:] = torch.maximum(jump[1:], (zz[1:] - zz[:-1]).abs())
    jump[:-1] = torch.maximum(jump[:-1], (zz[1:] - zz[:-1]).abs())
    bad = (jump > rel_jump * zz.clamp_min(1e-6)) & valid
    if dilate > 0:
        k = 2 * dilate + 1
        bad = F.max_pool2d(bad.to(z.dtype)[None, None], k, stride=1, padding=dilate)[0, 0] > 0.5
    return valid & ~bad


@dataclass
class _ObsLevel:
    """The observation's part of a pyramid level (fixed for the frame, built once)."""

    fx: float
    fy: float
    cx: float
    cy: float
    pts: torch.Tensor  # [P, 3] observed points, valid depth only
    grey: torch.Tensor  # [P] observed intensity at those pixels
    color_ok: torch.Tensor  # [P] bool: edge mask and rgb boundary at those pixels
    depth_inv_scale: torch.Tensor | None = None  # [P] (cfg.gn_depth_noise_power > 0), else None


def _depth_inv_scale(pts: torch.Tensor, cfg: TrackingConfig) -> torch.Tensor | None:
    """1 / (z / gn_depth_ref)^gn_depth_noise_power per observed point (None when the power is 0)."""
    if cfg.gn_depth_noise_power <= 0:
        return None
    return (pts[:, 2].clamp_min(1e-3) / cfg.gn_depth_ref).pow(-cfg.gn_depth_noise_power)


def _uses_color(cfg: TrackingConfig) -> bool:
    return bool(cfg.gn_use_color and cfg.lambda_t > 0)


def _obs_levels(obs_rgb, obs_depth, edge, K: Intrinsics, cfg: TrackingConfig) -> list[_ObsLevel]:
    """Observation pyramid, fine to coarse (it does not depend on the render, so a frame
    builds it once for all its renders)."""
    obs_ok = obs_depth > 0
    col_ok = obs_rgb.sum(-1) > cfg.rgb_boundary_threshold
    if edge is not None:
        col_ok = col_ok & edge
    fx, fy, cx, cy = float(K.fx), float(K.fy), float(K.cx), float(K.cy)
    o_stack = torch.stack([obs_depth, obs_rgb.mean(-1), col_ok.to(obs_depth.dtype)], -1)
    o_valid = obs_ok
    levels = []
    for lvl in range(max(1, cfg.gn_levels)):
        if lvl > 0:
            if o_stack.shape[1] // 2 < cfg.gn_min_width:
                break
            o_stack, o_valid = _pool_masked(o_stack, o_valid)
            # The colour mask survives pooling if any fine pixel had it (edges are thin).
            o_stack[..., 2] = (o_stack[..., 2] > 0).to(o_stack.dtype)
            fx, fy, cx, cy = fx / 2, fy / 2, cx / 2, cy / 2
        pts = _backproject(o_stack[..., 0], fx, fy, cx, cy)[o_valid]
        grey = _blur(o_stack[..., 1], cfg.gn_blur)[o_valid] if _uses_color(cfg) else pts.new_zeros(0)
        levels.append(_ObsLevel(fx, fy, cx, cy, pts, grey, (o_stack[..., 2] > 0.5)[o_valid],
                                 _depth_inv_scale(pts, cfg)))
    return levels


def _extension(t: torch.Tensor, cfg: TrackingConfig):
    """The compiled module when ``cfg.gn_native`` and it can run on ``t`` (float32 CPU), else None."""
    if not cfg.gn_native or t.device.type != "cpu" or t.dtype != torch.float32:
        return None
    from gsffkit.engine import native

    ok, _ = native.available()
    return native.extension() if ok else None


def _model_geometry_torch(mz, m_valid, ol: _ObsLevel, cfg: TrackingConfig):
    """(vertex map, normals, normal ok, trusted) of one model level; the reference of
    :func:`_model_geometry_native`."""
    smooth = m_valid & _smooth_depth(mz, m_valid, cfg.gn_depth_edge, cfg.gn_edge_dilate)
    vert = _backproject(mz, ol.fx, ol.fy, ol.cx, ol.cy)
    normal, geo_ok = _normals(vert, smooth)
    return vert, normal, geo_ok, smooth


def _model_geometry_native(ext, mz, m_valid, ol: _ObsLevel, cfg: TrackingConfig):
    """:func:`_model_geometry_torch` in one compiled pass (float32 CPU)."""
    h, w = mz.shape
    z = mz.contiguous()
    valid = m_valid.to(torch.uint8).contiguous()
    vert = torch.empty(h, w, 3, dtype=torch.float32)
    normal = torch.empty(h, w, 3, dtype=torch.float32)
    geo_ok = torch.empty(h, w, dtype=torch.uint8)
    smooth = torch.empty(h, w, dtype=torch.uint8)
    ext.gn_model_level(w, h, ol.fx, ol.fy, ol.cx, ol.cy, z.data_ptr(), valid.data_ptr(), cfg.gn_depth_edge,
                       cfg.gn_edge_dilate, vert.data_ptr(), normal.data_ptr(), geo_ok.data_ptr(),
                       smooth.data_ptr())
    return vert, normal, geo_ok.bool(), smooth.bool()


@dataclass(frozen=True)
class Exposure:
    """Affine exposure of the observed grey image relative to the map: the model's intensity
    is predicted as ``gain * observed + bias`` (MonoGS's per-frame (a, b), here applied to the
    observation so the map stays fixed)."""

    gain: float = 1.0
    bias: float = 0.0


NO_EXPOSURE = Exposure()
_GAIN_RANGE = (0.5, 2.0)  # an auto-exposure step between frames stays well inside this (ours)


def estimate_exposure(obs_rgb: torch.Tensor, obs_depth: torch.Tensor, out: RenderOutput,
                      cfg: TrackingConfig) -> Exposure:
    """(gain, bias) that match the observed grey levels to the rendered ones over the pixels
    both see (rendered alpha above ``alpha_mask``, valid observed depth and colour), by
    matching medians and inter-quartile ranges: robust to the few-pixel misalignment of the
    current pose estimate (which blurs a least-squares fit's slope towards 0) and to new
    surfaces the map shows wrongly. Matched on the means of ``cfg.gn_exposure_block`` pixel
    blocks (single pixels where the image is under four blocks across), so that the render's
    smoothness does not shrink its spread. Fewer than 1 % of the pixels in common: no change."""
    ok = (out.alpha.detach() > cfg.alpha_mask) & (obs_depth > 0) & (obs_rgb.sum(-1) > cfg.rgb_boundary_threshold)
    if int(ok.sum()) < max(64, ok.numel() // 100):
        return NO_EXPOSURE
    o, m = obs_rgb.mean(-1).double(), out.rgb.detach().mean(-1).double()
    k = cfg.gn_exposure_block
    if k > 1 and min(ok.shape) >= 4 * k:
        # blocks at least 90 % in common; the few pixels outside barely move a block's mean
        w = torch.nn.functional.avg_pool2d(ok.double()[None, None], k, k)[0, 0]
        o = torch.nn.functional.avg_pool2d((o * ok)[None, None], k, k)[0, 0] / w.clamp_min(1e-12)
        m = torch.nn.functional.avg_pool2d((m * ok)[None, None], k, k)[0, 0] / w.clamp_min(1e-12)
        ok = w > 0.9
        if int(ok.sum()) < 16:
            return NO_EXPOSURE
    o, m = o[ok], m[ok]
    q = torch.tensor([0.25, 0.5, 0.75], dtype=o.dtype, device=o.device)
    qo, qm = torch.quantile(o, q), torch.quantile(m, q)
    spread = float(qo[2] - qo[0])
    if spread < 1e-3:  # a flat view: only the offset is observable
        return Exposure(1.0, float(qm[1] - qo[1]))
    gain = min(max(float(qm[2] - qm[0]) / spread, _GAIN_RANGE[0]), _GAIN_RANGE[1])
    return Exposure(gain, float(qm[1]) - gain * float(qo[1]))


def _build_levels(obs: list[_ObsLevel], out: RenderOutput, cfg: TrackingConfig,
                  exposure: Exposure = NO_EXPOSURE) -> list[_Level]:
    """The pyramid for one render: the model's vertex / normal maps (and, with the photometric
    term, its intensity and gradients) at each level of ``obs``; coarse to fine. ``exposure``
    maps the observed intensities onto the model's (pooling and blur are linear, so applying
    it per level equals applying it to the image)."""
    alpha = out.alpha.detach()
    model_ok = alpha > (cfg.normalised_alpha_mask if cfg.normalised_depth else cfg.alpha_mask)
    # The depth quantity mapping fits to the sensor depth (un-normalised as in eq. 6, or divided
    # by alpha with normalised_depth), so it is the model's prediction of the observation
    # (dividing by alpha under an un-normalised fit measured worse: redkitchen 300-599 4.80 ->
    # 7.59 cm).
    model_z = torch.where(model_ok, model_depth(out, cfg).detach(), torch.zeros_like(alpha))
    # third channel: the colour term's visibility (alpha_mask), which can be stricter than the
    # depth term's (normalised_alpha_mask); a pooled pixel keeps it only if all four had it
    m_stack = torch.stack([model_z, out.rgb.detach().mean(-1), (alpha > cfg.alpha_mask).to(alpha.dtype)], -1)
    m_valid = model_ok
    ext = _extension(model_z, cfg)
    levels = []
    for lvl, ol in enumerate(obs):
        if lvl > 0:
            m_stack, m_valid = _pool_masked(m_stack, m_valid)
        mz = torch.where(m_valid, m_stack[..., 0], torch.zeros_like(m_stack[..., 0]))
        if ext is not None:
            vert, normal, geo_ok, smooth = _model_geometry_native(ext, mz, m_valid, ol, cfg)
        else:
            vert, normal, geo_ok, smooth = _model_geometry_torch(mz, m_valid, ol, cfg)
        grey_grad = color_ok = None
        if _uses_color(cfg):
            g = _blur(m_stack[..., 1], cfg.gn_blur)
            gx, gy = image_gradient(g, dark_eps=0.0)
            # Photometric samples need the blur + gradient stencil inside valid model pixels.
            mv = (smooth & (m_stack[..., 2] > 0.999)).to(g.dtype)[None, None]
            r = 1 + 2 * max(0, cfg.gn_blur)
            color_ok = (F.max_pool2d(1.0 - mv, 2 * r + 1, stride=1, padding=r) < 0.5).to(g.dtype)
            grey_grad = torch.stack([g, gx, gy])[None]
        levels.append(_Level(
            fx=ol.fx, fy=ol.fy, cx=ol.cx, cy=ol.cy, obs_pts=ol.pts,
            obs_grey=ol.grey if exposure == NO_EXPOSURE else ol.grey * exposure.gain + exposure.bias,
            obs_color_ok=ol.color_ok, obs_depth_inv_scale=ol.depth_inv_scale, vert=vert, normal=normal, geo_ok=geo_ok,
            grey_grad=grey_grad, color_ok=color_ok))
    return levels[::-1]  # coarse to fine


def _huber_weight(r: torch.Tensor, k: float) -> torch.Tensor:
    a = r.abs()
    return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


def _term_weights(cfg: TrackingConfig) -> tuple[float, float]:
    """(point-to-plane, photometric) weights of the objective: (1 - lambda_t) / sigma_d^2 and
    lambda_t / sigma_c^2."""
    return (1.0 - cfg.lambda_t) / cfg.gn_depth_sigma ** 2, cfg.lambda_t / cfg.gn_color_sigma ** 2


def _normal_equations_torch(lv: _Level, M: torch.Tensor, cfg: TrackingConfig) -> tuple[torch.Tensor, int]:
    """A^T A (float64 [7, 7]: H = [:6, :6], g = [:6, 6]) of one Gauss-Newton iteration at the
    motion estimate ``M``, and the number of valid point-to-plane rows. The reference of the
    compiled :func:`_normal_equations_native` (any device and dtype)."""
    h, w = lv.geo_ok.shape
    X = lv.obs_pts
    dt = X.dtype
    wd, wc = _term_weights(cfg)
    R, t = M[:3, :3].to(dt), M[:3, 3].to(dt)
    p = X @ R.T + t
    z = p[:, 2]
    zs = z.clamp_min(1e-6)
    u = lv.fx * p[:, 0] / zs + lv.cx
    v = lv.fy * p[:, 1] / zs + lv.cy
    inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    # --- point-to-plane (nearest pixel association)
    flat = v.clamp(0, h - 1).long() * w + u.clamp(0, w - 1).long()
    ok_g = inside & lv.geo_ok.reshape(-1).index_select(0, flat)
    nrm = lv.normal.reshape(-1, 3).index_select(0, flat)
    vtx = lv.vert.reshape(-1, 3).index_select(0, flat)
    r_g = (nrm * (p - vtx)).sum(-1)
    ok_g = ok_g & (r_g.abs() < cfg.gn_max_depth_residual)
    Jg = torch.cat([nrm, torch.cross(p, nrm, dim=-1)], -1)
    if lv.obs_depth_inv_scale is not None:  # whiten each row by its depth-noise scale
        Jg = Jg * lv.obs_depth_inv_scale[:, None].to(dt)
        r_g = r_g * lv.obs_depth_inv_scale.to(dt)
    wg = _huber_weight(r_g / cfg.gn_depth_sigma, cfg.gn_huber) * ok_g * wd
    # Rows [J | r] scaled by sqrt(weight): one small product A^T A gives H and g together.
    rows = [torch.cat([Jg, r_g[:, None]], -1) * wg.sqrt()[:, None]]
    # --- photometric (bilinear)
    if _uses_color(cfg):
        grid = torch.stack([2 * u / w - 1, 2 * v / h - 1], -1)[None, None]
        smp = F.grid_sample(lv.grey_grad, grid, mode="bilinear", padding_mode="border", align_corners=False)[0, :, 0]
        cok = F.grid_sample(lv.color_ok, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, 0, 0]
        ok_c = inside & lv.obs_color_ok & (cok > 0.999)
        r_c = smp[0] - lv.obs_grey
        gu, gvv = smp[1], smp[2]
        a = torch.stack([gu * lv.fx / zs, gvv * lv.fy / zs,
                         -(gu * lv.fx * p[:, 0] + gvv * lv.fy * p[:, 1]) / (zs * zs)], -1)
        Jc = torch.cat([a, torch.cross(p, a, dim=-1)], -1)
        wcol = _huber_weight(r_c / cfg.gn_color_sigma, cfg.gn_huber) * ok_c * wc
        rows.append(torch.cat([Jc, r_c[:, None]], -1) * wcol.sqrt()[:, None])
    A = torch.cat(rows, 0).double()
    return A.T @ A, int(ok_g.sum())


class _NativeLevel:
    """A level's tensors in the layout of the compiled kernel (contiguous float32 / uint8),
    converted once per level, and the kernel's constant parameters."""

    def __init__(self, ext, lv: _Level, cfg: TrackingConfig):
        h, w = lv.geo_ok.shape
        f32, u8 = torch.float32, torch.uint8
        self.ext = ext
        self.pts = lv.obs_pts.to(f32).contiguous()
        self.grey = lv.obs_grey.to(f32).contiguous()
        self.cok_obs = lv.obs_color_ok.to(u8).contiguous()
        inv = lv.obs_depth_inv_scale
        self.depth_inv_scale = None if inv is None else inv.to(f32).contiguous()
        self.vert = lv.vert.to(f32).contiguous()
        self.normal = lv.normal.to(f32).contiguous()
        self.geo_ok = lv.geo_ok.to(u8).contiguous()
        color = _uses_color(cfg) and lv.grey_grad is not None and lv.color_ok is not None
        self.grey_grad = lv.grey_grad[0].to(f32).contiguous() if color else None
        self.color_ok = lv.color_ok[0, 0].to(f32).contiguous() if color else None
        q = ext.GnParams()
        q.width, q.height = w, h
        q.fx, q.fy, q.cx, q.cy = lv.fx, lv.fy, lv.cx, lv.cy
        q.w_depth, q.w_color = _term_weights(cfg)
        q.sigma_depth, q.sigma_color = cfg.gn_depth_sigma, cfg.gn_color_sigma
        q.huber, q.max_depth_residual = cfg.gn_huber, cfg.gn_max_depth_residual
        q.color = color
        q.threads = torch.get_num_threads()
        self.params = q


def _native_level(lv: _Level, cfg: TrackingConfig) -> _NativeLevel | None:
    """The compiled kernel's view of ``lv`` when it can run it (CPU tensors, extension built),
    else None (the torch code runs)."""
    ext = _extension(lv.obs_pts, cfg)
    return None if ext is None else _NativeLevel(ext, lv, cfg)


def _normal_equations_native(nl: _NativeLevel, M: torch.Tensor) -> tuple[torch.Tensor, int]:
    """:func:`_normal_equations_torch` in one compiled pass (float32 per point, float64 sums)."""
    Md = M.detach().to(device="cpu", dtype=torch.float64).contiguous()
    ata = torch.empty(7, 7, dtype=torch.float64)
    ptr = (lambda t: 0 if t is None else t.data_ptr())
    n_ok = nl.ext.gn_normal_equations(
        nl.params, nl.pts.shape[0], ptr(nl.pts), ptr(nl.grey), ptr(nl.cok_obs), ptr(nl.vert),
        ptr(nl.normal), ptr(nl.geo_ok), ptr(nl.grey_grad), ptr(nl.color_ok), ptr(nl.depth_inv_scale), ptr(Md),
        ptr(ata))
    return ata.to(M.device), int(n_ok)


def _gn_level(lv: _Level, M: torch.Tensor, cfg: TrackingConfig, rotation_only: bool = False) -> tuple[torch.Tensor, int]:
    """Gauss-Newton iterations on one level; returns the updated M (float64) and the count.
    ``rotation_only``: solve the rotation block alone (the camera turns about its centre)."""
    nl = _native_level(lv, cfg)
    n_it = 0
    for _ in range(max(1, cfg.gn_iters)):
        n_it += 1
        AtA, n_ok = _normal_equations_native(nl, M) if nl is not None else _normal_equations_torch(lv, M, cfg)
        Hm, gv = AtA[:6, :6], AtA[:6, 6]
        if n_ok < 6:
            break
        Hd = Hm + cfg.gn_damping * torch.diag(torch.diagonal(Hm)) + 1e-12 * torch.eye(6, dtype=Hm.dtype, device=Hm.device)
        try:
            if rotation_only:
                delta = torch.cat([torch.zeros_like(gv[:3]), -torch.linalg.solve(Hd[3:, 3:], gv[3:])])
            else:
                delta = -torch.linalg.solve(Hd, gv)
        except RuntimeError:  # singular: degenerate view (e.g. one plane, no texture)
            break
        if not bool(torch.isfinite(delta).all()):
            break
        M = se3_exp(delta) @ M
        if float(delta.norm()) < cfg.converge_eps:
            break
    return M, n_it


def _track_gn(obs_rgb, obs_depth, edge, K, gmap, T0, cfg: TrackingConfig, settings, frame) -> TrackingResult:
    T = T0.double()
    history: list[float] = []
    iters = 0
    converged = False
    out, render_T = None, T0
    obs = _obs_levels(obs_rgb, obs_depth, edge, K, cfg)
    per_gaussian = per_gaussian_is_free(settings, T0.device)  # else only for the returned render
    exposure = NO_EXPOSURE
    for _ in range(max(1, cfg.gn_renders)):
        render_T = T.to(T0.dtype)
        with torch.no_grad():
            out = _render(gmap, K, render_T, settings, per_gaussian=per_gaussian)
            if cfg.gn_exposure and _uses_color(cfg):
                exposure = estimate_exposure(obs_rgb, obs_depth, out, cfg)
            # eq. 6 with the observation in the map's exposure: an auto-exposure camera drifting
            # away from the map's exposure would otherwise read as a worsening fit
            matched = obs_rgb if exposure == NO_EXPOSURE else obs_rgb * exposure.gain + exposure.bias
            history.append(float(_loss(out, matched, obs_depth, edge, cfg, frame).total))
            levels = _build_levels(obs, out, cfg, exposure)
            M = torch.eye(4, dtype=torch.float64, device=T0.device)
            if cfg.gn_rotation_first and len(history) == 1:
                for lv in levels:  # turn first, then solve for everything
                    M, n = _gn_level(lv, M, cfg, rotation_only=True)
                    iters += n
            for lv in levels:
                M, n = _gn_level(lv, M, cfg)
                iters += n
            T = invert_se3(M) @ T
            step = float(se3_log(M).norm())
        log.debug("frame %s: gn render %d loss %.6f step %.3g", frame, len(history), history[-1], step)
        if step < cfg.converge_eps:
            converged = True
            break
    out, extra = _with_per_gaussian(_detached(out), gmap, K, render_T, settings)
    return TrackingResult(world_to_cam=T.to(T0.dtype), iterations=iters, renders=len(history) + extra,
                          converged=converged, final_loss=history[-1], seconds=0.0, loss_history=history,
                          render=out, render_world_to_cam=render_T.detach(),
                          exposure=(exposure.gain, exposure.bias))
