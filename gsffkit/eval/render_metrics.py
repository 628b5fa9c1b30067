"""Rendering metrics on one frame: PSNR, SSIM, depth L1 (LPIPS: gsffkit.eval.lpips).

Images are torch tensors [H, W, 3] in [0, 1] (channels last, as the renderer returns them);
depth [H, W] metres with 0 = invalid. Device and dtype follow the inputs.

- PSNR: ``-10 log10(MSE)`` with the MSE over the pixels whose GT depth > 0 (all three
  channels), the masking MonoGS uses (``image[mask]``). Without a mask, over every pixel.
  SplaTAM instead multiplies both images by the mask and averages over all pixels, which gives
  a higher number; that is not what this computes.
- SSIM: the Gaussian-window SSIM of 3DGS / MonoGS (11 x 11 window, sigma 1.5, K1 0.01,
  K2 0.03, data range 1) via ``pytorch_msssim.ssim`` on the full, unmasked image; it uses valid
  (unpadded) convolution and averages the SSIM map. Not MS-SSIM (SplaTAM / Gaussian-SLAM).
- Depth L1: SplaTAM's ``sum |D_hat - D| over GT > 0 / count(GT > 0)``, in centimetres.
- LPIPS needs backbone weights the user supplies (``--lpips-weights``); without them the
  report says it was not computed and why (gsffkit.eval.lpips), never an estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from gsffkit.engine.render.types import surface_depth
from gsffkit.errors import EvalError, require

SSIM_DESCRIPTION = ("SSIM: Gaussian window 11x11 sigma 1.5 (3DGS/MonoGS), pytorch-msssim ssim, "
                    "data_range 1, full image, valid convolution")
PSNR_DESCRIPTION = "PSNR: -10 log10(MSE) over pixels with GT depth > 0 (MonoGS masking), rgb in [0, 1]"
DEPTH_L1_DESCRIPTION = "depth L1: mean |D_hat - D| over GT depth > 0 (SplaTAM), centimetres"
NORMALISED_DEPTH_NOTE = ("; D_hat is the rendered depth divided by alpha where alpha >= 0.5, else 0, as the run's"
                         " mapping fitted it (mapping.normalised_depth)")


@dataclass(frozen=True)
class Unavailable:
    """A metric that was not computed, with the reason (so reports never show a fake value)."""

    name: str
    reason: str

    def to_dict(self) -> dict:
        return {"name": self.name, "available": False, "reason": self.reason}


def _check_image(x: torch.Tensor, name: str) -> None:
    if x.ndim != 3 or x.shape[-1] != 3:
        raise EvalError(f"{name} must be [H, W, 3], got {tuple(x.shape)} (param={name})")


def psnr(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB over the pixels where ``mask`` (bool [H, W]) is True; inf when identical."""
    _check_image(pred, "pred")
    _check_image(gt, "gt")
    if pred.shape != gt.shape:
        raise EvalError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ in size (param=rgb)")
    diff = (pred.to(torch.float64) - gt.to(torch.float64)) ** 2
    if mask is not None:
        if mask.shape != pred.shape[:2]:
            raise EvalError(f"mask {tuple(mask.shape)} does not match image {tuple(pred.shape[:2])} (param=mask)")
        diff = diff[mask.bool()]
        if diff.numel() == 0:
            raise EvalError("PSNR mask selects no pixel (param=mask)")
    mse = float(diff.mean())
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


def ssim(pred: torch.Tensor, gt: torch.Tensor) -> float:
    """Gaussian-window SSIM (see module docstring); needs the ``eval`` extra (pytorch-msssim)."""
    _check_image(pred, "pred")
    _check_image(gt, "gt")
    if pred.shape != gt.shape:
        raise EvalError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ in size (param=rgb)")
    if min(pred.shape[:2]) < 11:
        raise EvalError(f"SSIM's 11x11 window needs images of at least 11x11, got {tuple(pred.shape[:2])}"
                        " (param=resolution)")
    pm = require("pytorch_msssim", "eval", "SSIM")
    x = pred.permute(2, 0, 1)[None].float()
    y = gt.permute(2, 0, 1)[None].to(x)
    return float(pm.ssim(x, y, data_range=1.0, size_average=True, win_size=11, win_sigma=1.5,
                         K=(0.01, 0.03)))


def rendered_depth(out, normalised: bool, alpha_min: float = 0.5) -> torch.Tensor:
    """The depth a render predicts: ``out.depth`` as the renderer sums it (MonoGS, SplaTAM),
    or with ``normalised`` divided by alpha where alpha >= ``alpha_min`` and 0 elsewhere (a
    map fitted with ``mapping.normalised_depth``)."""
    return surface_depth(out.depth, out.alpha, alpha_min, eps=1e-8) if normalised else out.depth


def depth_l1_cm(pred_depth: torch.Tensor, gt_depth: torch.Tensor) -> float:
    """Mean absolute depth error over GT depth > 0, in centimetres."""
    if pred_depth.shape != gt_depth.shape or pred_depth.ndim != 2:
        raise EvalError(f"depth maps must both be [H, W], got {tuple(pred_depth.shape)} and"
                        f" {tuple(gt_depth.shape)} (param=depth)")
    m = gt_depth > 0
    if not bool(m.any()):
        raise EvalError("depth L1: the GT depth has no valid pixel (param=depth)")
    return 100.0 * float((pred_depth.to(torch.float64) - gt_depth.to(torch.float64))[m].abs().mean())
