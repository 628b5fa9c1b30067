"""Compiled CPU renderer backend: C++ projection, binning, compositing and backward.

The kernels (``csrc/render_cpu.cpp``) implement the math of :mod:`gsffkit.engine.render.api`
in float32, parallel over 16x16 tiles with OpenMP and vectorised over 16-pixel tile rows (the
backward also over 8-pixel row halves) through the portable lane groups of ``csrc/simd.h``
(registers of the target's width, pairs of them for wider groups), with AVX-512 mask registers
where the CPU has them.
The pose delta is applied inside the kernel (``NATIVE_POSE_DELTA``),
and the ``Raster`` objects that hold the state between forward and backward are pooled, so a
render allocates nothing on the C++ side once warm.
The extension is built by :mod:`gsffkit.engine.native` (shared with the gn tracker).

Numerics: everything is computed in float32 (float64 inputs are cast, outputs cast back to
the input dtype; use the torch backend for float64 precision). ``settings.tile_size`` is not
used: the kernel's tile is 16x16 (tiles are only an acceleration structure, the result does
not depend on them). The feature pass reuses the per-pixel weights of the colour pass; its
backward reaches only ``features``. ``stats["pairs"]`` counts candidate (Gaussian, pixel)
pairs, i.e. pixels of each Gaussian's 3-sigma bounding rectangle inside each tile it touches.
"""

from __future__ import annotations

import logging
import sys
import time

import torch

from gsffkit.engine import native
from gsffkit.engine.render.types import Camera, RenderOutput, RenderSettings

log = logging.getLogger(__name__)

# Raster objects are reused once no autograd graph holds them any more: their buffers keep
# their capacity, so a render allocates (and page-faults) nothing on the C++ side. A pooled
# object is free when only the pool, the loop variable and getrefcount's argument refer to it.
_POOL: list = []
_POOL_SIZE = 2


def _free_refcount() -> int:
    """getrefcount of a pooled object nothing else holds, seen from the loop in _take_raster
    (3 on CPython 3.11: pool, loop variable, argument). Measured rather than assumed, since
    interpreters that borrow the loop variable's reference count one less; a Raster in use
    is also held by its autograd ctx and always counts more."""
    probe = [object()]
    for r in probe:
        return sys.getrefcount(r)
    return 0


_FREE_REFS = _free_refcount()


def _take_raster(ext):
    if _POOL and not isinstance(_POOL[0], ext.Raster):  # the extension was rebuilt (tests)
        _POOL.clear()
    for r in _POOL:
        if sys.getrefcount(r) == _FREE_REFS:
            return r
    r = ext.Raster()
    if len(_POOL) < _POOL_SIZE:
        _POOL.append(r)
    return r


def available(device: torch.device) -> tuple[bool, str]:
    """CPU tensors and a working build of the extension (compiled here on first call)."""
    device = torch.device(device)
    if device.type != "cpu":
        return False, f"the cpu backend renders CPU tensors only, got {device.type}"
    return native.available()


def _ptr(t: torch.Tensor | None) -> int:
    return 0 if t is None else t.data_ptr()


POOLED_MIN_BYTES = 16 << 20
"""Feature images from this size on come from the extension's pool of reused blocks: glibc
maps larger allocations fresh each time (above 32 MB at the latest), and their page faults
made 320x240 x 132 channels cost more per pixel than 160x120 (benchmarks/results/render.md)."""


def release_pooled_memory() -> int:
    """Free the pooled feature-image blocks no tensor uses (at most 1 GB waits for reuse);
    returns the bytes freed. Blocks still in use return to the pool when their tensor dies."""
    ext = native.loaded()
    return int(ext.release_pooled()) if ext is not None else 0


def _feature_image(ext, h: int, w: int, f: int) -> torch.Tensor:
    """An uninitialised [h, w, f] float32 tensor (the kernel writes every element)."""
    if h * w * f * 4 < POOLED_MIN_BYTES:
        return torch.empty(h, w, f, dtype=torch.float32)
    # The tensor keeps the block alive; when its storage is freed the block returns to the pool.
    return torch.frombuffer(ext.PooledBlock(h * w * f), dtype=torch.float32).view(h, w, f)


class _CpuRender(torch.autograd.Function):
    """Inputs float32 contiguous CPU tensors (the pose delta float64, or None); outputs rgb,
    depth, alpha, feat, vis, touched, radii. The pose is se3_exp(pose_delta) @ w2c, applied
    (with its Jacobian) in the kernel's double-precision prologue."""

    @staticmethod
    def forward(ctx, means, log_scales, opacity_logits, colors, features, w2c, pose_delta,
                params, info):
        ext = native.extension()
        n = means.shape[0]
        h, w = params.height, params.width
        f = features.shape[1] if features is not None else 0
        rgb = torch.empty(h, w, 3, dtype=torch.float32)
        depth = torch.empty(h, w, dtype=torch.float32)
        alpha = torch.empty(h, w, dtype=torch.float32)
        feat = _feature_image(ext, h, w, f) if f else rgb.new_empty(h, w, 0)
        # Written for every Gaussian by the kernel (bool is one byte, 0 or 1).
        visible = torch.empty(n, dtype=torch.bool)
        touched = torch.empty(n, dtype=torch.int32)
        radii = torch.empty(n, dtype=torch.int32)
        save_w = bool(features is not None and ctx.needs_input_grad[4])
        raster = _take_raster(ext)
        raster.forward(params, n, f, _ptr(means), _ptr(log_scales), _ptr(opacity_logits),
                       _ptr(colors), _ptr(features), _ptr(w2c), _ptr(pose_delta), _ptr(rgb),
                       _ptr(depth),
                       _ptr(alpha), _ptr(feat) if f else 0, _ptr(visible), _ptr(touched),
                       _ptr(radii), save_w)
        info["pairs"] = int(raster.pairs)
        info["lanes"] = int(raster.lanes)
        info["tile_pairs"] = int(raster.tile_pairs)
        info["saved_bytes"] = int(raster.saved_bytes)
        info["kernel_ms"] = dict(raster.timings_ms)
        ctx.raster = raster
        ctx.info = info
        ctx.n_feat = f
        ctx.has_pose = pose_delta is not None
        ctx.save_for_backward(means, log_scales)
        ctx.set_materialize_grads(False)
        ctx.mark_non_differentiable(visible, touched, radii)
        return rgb, depth, alpha, feat, visible, touched, radii

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_alpha, g_feat, _g_vis, _g_touched, _g_radii):
        means, log_scales = ctx.saved_tensors
        raster = ctx.raster
        n = means.shape[0]
        need = ctx.needs_input_grad
        out = [None] * 9
        geometry_wanted = any(need[i] for i in (0, 1, 2, 3, 5, 6))
        if geometry_wanted and any(g is not None for g in (g_rgb, g_depth, g_alpha)):
            g_rgb = None if g_rgb is None else g_rgb.to(torch.float32).contiguous()
            g_depth = None if g_depth is None else g_depth.to(torch.float32).contiguous()
            g_alpha = None if g_alpha is None else g_alpha.to(torch.float32).contiguous()
            gm = torch.empty(n, 3, dtype=torch.float32)
            gl = torch.empty(n, dtype=torch.float32)
            go = torch.empty(n, dtype=torch.float32)
            gc = torch.empty(n, 3, dtype=torch.float32)
            gw = torch.empty(4, 4, dtype=torch.float32)
            gx = torch.empty(6, dtype=torch.float32) if ctx.has_pose else None
            raster.backward_geometry(_ptr(means), _ptr(log_scales), _ptr(g_rgb),
                                     _ptr(g_depth), _ptr(g_alpha), _ptr(gm), _ptr(gl),
                                     _ptr(go), _ptr(gc), _ptr(gw), _ptr(gx))
            out[0], out[1], out[2], out[3], out[5], out[6] = gm, gl, go, gc, gw, gx
        if need[4] and ctx.n_feat:
            gf = torch.empty(n, ctx.n_feat, dtype=torch.float32)
            if g_feat is None:
                gf.zero_()
            else:
                g_feat = g_feat.to(torch.float32).contiguous()
                raster.backward_features(_ptr(g_feat), _ptr(gf))
            out[4] = gf
        ctx.info["kernel_ms"] = dict(raster.timings_ms)
        return tuple(out[i] if need[i] else None for i in range(9))


def _params(ext, camera: Camera, settings: RenderSettings):
    p = ext.Params()
    p.width, p.height = int(camera.width), int(camera.height)
    p.fx, p.fy, p.cx, p.cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    p.near_plane, p.far_plane = float(settings.near), float(settings.far)
    p.eps2d, p.sigma = float(settings.eps2d), float(settings.sigma_extent)
    p.alpha_min, p.alpha_max, p.t_min = (float(settings.alpha_min), float(settings.alpha_max),
                                         float(settings.t_min))
    p.set_background(*(float(b) for b in settings.background))
    p.threads = max(1, torch.get_num_threads())
    return p


NATIVE_POSE_DELTA = True
"""The dispatch passes ``pose_delta`` through instead of applying it in torch: the kernel
computes se3_exp(pose_delta) @ world_to_cam and its Jacobian itself (in double, the formula of
:func:`gsffkit.engine.lie.se3_exp`), which saves the ~40 small torch ops and their autograd
nodes of every tracking or mapping iteration."""


def render(means: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
           colors: torch.Tensor, camera: Camera, features: torch.Tensor | None,
           render_features: bool, settings: RenderSettings,
           pose_delta: torch.Tensor | None = None) -> RenderOutput:
    """Render validated, normalised CPU inputs (see :func:`gsffkit.engine.render.api.render`).

    The pose is ``se3_exp(pose_delta) @ camera.world_to_cam`` (``pose_delta`` [6] or None);
    gradients reach both through autograd.
    """
    t0 = time.perf_counter()
    ext = native.extension()
    dtype = means.dtype
    f32 = torch.float32

    def prep(t: torch.Tensor) -> torch.Tensor:
        return t.to(f32).contiguous()

    feats = prep(features) if (render_features and features is not None) else None
    info: dict = {}
    rgb, depth, alpha, feat, visible, touched, radii = _CpuRender.apply(
        prep(means), prep(log_scales.reshape(-1)), prep(opacity_logits.reshape(-1)),
        prep(colors), feats, prep(camera.world_to_cam),
        None if pose_delta is None else pose_delta.to(torch.float64).contiguous(),
        _params(ext, camera, settings), info)
    if dtype != f32:
        rgb, depth, alpha, feat = rgb.to(dtype), depth.to(dtype), alpha.to(dtype), feat.to(dtype)
    # The same dict object: the backward adds its kernel timings to it.
    stats = info
    stats.update(backend="cpu", seconds_forward=time.perf_counter() - t0)
    return RenderOutput(rgb=rgb, depth=depth, alpha=alpha,
                        features=feat if feats is not None else None, visible=visible,
                        touched=touched, radii=radii, stats=stats)
