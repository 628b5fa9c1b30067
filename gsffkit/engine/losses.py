"""Shared loss pieces of tracking and mapping (paper eq. 6 and 8; MonoGS-lineage masks).

Stable public names (the mapping code imports them):

- :func:`masked_l1` -- ``mean(mask * |pred - target|)`` over **all** pixels (MonoGS's
  normalisation: masked-out pixels count as zeros in the mean, so the weight of a term does
  not jump when the mask grows or shrinks).
- :func:`image_gradient` -- Scharr gradients of a grey image, normalised by 1/32, with
  reflect padding and gradients zeroed next to near-black pixels (MonoGS
  ``image_gradient`` / ``image_gradient_mask``, ``utils/slam_utils.py``).
- :func:`edge_mask` -- MonoGS's ``grad_mask``: pixels whose gradient magnitude exceeds
  ``edge_threshold`` x the median magnitude, either over the whole image ("global", the TUM
  rule and our default) or per block of a ``block_grid`` x ``block_grid`` grid ("block", the
  Replica rule; MonoGS uses a 32 x 32 grid of blocks, i.e. 20 x 15 pixel blocks at 640 x 480).
- :func:`tracking_masks` / :func:`tracking_loss` -- eq. 6,
  ``L = lambda_t * m_v * m_e * |I_hat - I| + (1 - lambda_t) * m_v * |D_hat - D|``.

Images are channels-last ([H, W, 3] rgb, [H, W] depth/alpha), as the renderer returns them.
Device and dtype follow the inputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from gsffkit.errors import EngineError, where

EdgeMode = Literal["global", "block"]

# Scharr kernel (cross-correlation form) for d/dx; its transpose is d/dy. Normalised by the
# sum of absolute weights (32), as MonoGS does, so a unit step gives a gradient of 0.5.
_SCHARR_X = ((-3.0, 0.0, 3.0), (-10.0, 0.0, 10.0), (-3.0, 0.0, 3.0))
_DARK_EPS = 0.01  # MonoGS image_gradient_mask eps: neighbourhoods touching |grey| <= eps get 0.


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``mean(mask * |pred - target|)`` over all elements (MonoGS's normalisation).

    Args:
        pred: [H, W] or [H, W, C].
        target: same shape as ``pred``.
        mask: [H, W] bool or float weights (broadcast over channels), or None (all ones).

    Returns:
        A scalar tensor; differentiable in ``pred`` (and ``target``). The mean runs over
        H * W * C elements, masked-out ones counting as zero.
    """
    if pred.shape != target.shape:
        raise EngineError(f"masked_l1: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ"
                          + where(param="target"))
    diff = (pred - target).abs()
    if mask is None:
        return diff.mean()
    m = mask.to(diff.dtype)
    if diff.dim() == m.dim() + 1:
        m = m[..., None]
    if m.shape[: 2] != diff.shape[: 2]:
        raise EngineError(f"masked_l1: mask {tuple(mask.shape)} does not match image {tuple(pred.shape)}"
                          + where(param="mask"))
    return (diff * m).mean()


def grey(rgb: torch.Tensor) -> torch.Tensor:
    """[H, W, 3] -> [H, W] channel mean (MonoGS's grey for the edge mask)."""
    return rgb.mean(dim=-1)


def image_gradient(gray: torch.Tensor, dark_eps: float = _DARK_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """Scharr gradients (gx, gy) of a [H, W] image, each [H, W].

    Normalised by 1/32 (so d/dx of a ramp with slope s per pixel is s), reflect-padded at the
    border; both are zeroed at pixels whose 3 x 3 neighbourhood contains a value with
    ``|v| <= dark_eps`` (MonoGS ``image_gradient_mask``, eps 0.01), which silences the
    black borders of undistorted/cropped images.
    """
    if gray.dim() != 2:
        raise EngineError(f"image_gradient expects [H, W], got {tuple(gray.shape)}" + where(param="gray"))
    kx = torch.tensor(_SCHARR_X, dtype=gray.dtype, device=gray.device) / 32.0
    k = torch.stack([kx, kx.t()])[:, None]  # [2, 1, 3, 3]
    padded = F.pad(gray[None, None], (1, 1, 1, 1), mode="reflect")
    g = F.conv2d(padded, k)[0]  # [2, H, W]
    if dark_eps > 0:
        bright = (padded.abs() > dark_eps).to(gray.dtype)
        ok = F.conv2d(bright, torch.ones(1, 1, 3, 3, dtype=gray.dtype, device=gray.device))[0, 0] > 8.5
        g = g * ok
    return g[0], g[1]


def edge_mask(rgb: torch.Tensor, edge_threshold: float = 1.1, mode: EdgeMode = "global",
              block_grid: int = 32) -> torch.Tensor:
    """MonoGS's edge (gradient) mask m_e of an observed image.

    Args:
        rgb: [H, W, 3] in [0, 1] (or [H, W] grey).
        edge_threshold: keep pixels with gradient magnitude > edge_threshold x median
            (MonoGS: 1.1 with the global median on TUM, 4 with block medians on Replica).
        mode: "global" (median over the image; default, the TUM rule) or "block" (median per
            block of a ``block_grid`` x ``block_grid`` grid of blocks, the Replica rule).
        block_grid: number of blocks per side in "block" mode (MonoGS: 32). Block edges are
            ``round(i * H / block_grid)``, so every pixel belongs to a block (MonoGS leaves the
            remainder rows/columns unthresholded when H or W is not a multiple of 32).

    Returns:
        [H, W] bool tensor on the input's device. ``torch.median`` picks the lower of the two
        middle values for an even count, as MonoGS's ``Tensor.median`` does.
    """
    if rgb.dim() == 3:
        g = grey(rgb)
    elif rgb.dim() == 2:
        g = rgb
    else:
        raise EngineError(f"edge_mask expects [H, W, 3] or [H, W], got {tuple(rgb.shape)}" + where(param="rgb"))
    gx, gy = image_gradient(g)
    mag = torch.sqrt(gx * gx + gy * gy)
    if mode == "global":
        return mag > edge_threshold * mag.median()
    if mode != "block":
        raise EngineError(f"edge_mask: unknown mode {mode!r} (global | block)" + where(param="mode"))
    if block_grid < 1:
        raise EngineError(f"edge_mask: block_grid must be >= 1, got {block_grid}" + where(param="block_grid"))
    H, W = mag.shape
    out = torch.zeros_like(mag, dtype=torch.bool)
    rows = [round(i * H / block_grid) for i in range(block_grid + 1)]
    cols = [round(j * W / block_grid) for j in range(block_grid + 1)]
    for r0, r1 in zip(rows[:-1], rows[1:]):
        for c0, c1 in zip(cols[:-1], cols[1:]):
            if r1 <= r0 or c1 <= c0:
                continue
            block = mag[r0:r1, c0:c1]
            out[r0:r1, c0:c1] = block > edge_threshold * block.median()
    return out


@dataclass
class TrackingMasks:
    """Masks of eq. 6 for one render/observation pair (all [H, W] bool, no grad).

    visibility: m_v = rendered alpha > alpha_mask and observed depth > 0.
    color: m_v * m_e * (observed rgb sum > rgb_boundary_threshold) -- the colour term's mask.
    depth: m_v -- the depth term's mask.
    """

    visibility: torch.Tensor
    color: torch.Tensor
    depth: torch.Tensor


@dataclass
class TrackingLoss:
    """Value of eq. 6 and its parts (``total`` is differentiable; counts are ints)."""

    total: torch.Tensor
    color: torch.Tensor  # mean(m_color * |I_hat - I|), before lambda_t
    depth: torch.Tensor  # mean(m_depth * |D_hat - D|), before (1 - lambda_t)
    n_color: int
    n_depth: int


def tracking_masks(alpha: torch.Tensor, obs_rgb: torch.Tensor, obs_depth: torch.Tensor,
                   edge: torch.Tensor | None, *, alpha_mask: float = 0.95,
                   rgb_boundary_threshold: float = 0.01) -> TrackingMasks:
    """Build the masks of eq. 6 (see :class:`TrackingMasks`). ``edge`` None means all ones."""
    with torch.no_grad():
        vis = (alpha.detach() > alpha_mask) & (obs_depth > 0)
        col = vis & (obs_rgb.sum(dim=-1) > rgb_boundary_threshold)
        if edge is not None:
            col = col & edge
    return TrackingMasks(visibility=vis, color=col, depth=vis)


def tracking_loss(rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, obs_rgb: torch.Tensor,
                  obs_depth: torch.Tensor, edge: torch.Tensor | None, *, lambda_t: float = 0.9,
                  alpha_mask: float = 0.95, rgb_boundary_threshold: float = 0.01,
                  frame: int | None = None) -> TrackingLoss:
    """Paper eq. 6 on one rendered view: ``lambda_t * masked_l1(rgb) + (1-lambda_t) * masked_l1(depth)``.

    Args:
        rgb, depth, alpha: rendered [H, W, 3], [H, W] (un-normalised, MonoGS), [H, W].
        obs_rgb, obs_depth: the observed frame ([H, W, 3] in [0, 1], [H, W] metres, 0 invalid).
        edge: m_e from :func:`edge_mask` of ``obs_rgb`` (None = no edge masking).
        lambda_t: colour weight (MonoGS alpha: 0.9 TUM, 0.95 Replica; the paper is silent).
        alpha_mask: visibility threshold on the rendered alpha (MonoGS opacity > 0.95).
        rgb_boundary_threshold: observed pixels with rgb sum <= this are ignored (MonoGS 0.01).
        frame: frame index for error messages.

    Raises:
        EngineError: no pixel passes the visibility mask (the map does not cover this view),
            instead of returning a NaN or a silent zero.
    """
    m = tracking_masks(alpha, obs_rgb, obs_depth, edge, alpha_mask=alpha_mask,
                       rgb_boundary_threshold=rgb_boundary_threshold)
    n_vis = int(m.visibility.sum())
    if n_vis == 0:
        cover = float((alpha.detach() > alpha_mask).float().mean())
        valid = float((obs_depth > 0).float().mean())
        raise EngineError(
            f"tracking loss has no valid pixel: rendered alpha > {alpha_mask} on {cover:.1%} and observed "
            f"depth > 0 on {valid:.1%} of the image, never together" + where(frame=frame, param="alpha_mask"))
    lc = masked_l1(rgb, obs_rgb, m.color)
    ld = masked_l1(depth, obs_depth, m.depth)
    total = lambda_t * lc + (1.0 - lambda_t) * ld
    return TrackingLoss(total=total, color=lc, depth=ld, n_color=int(m.color.sum()), n_depth=n_vis)
