"""PSNR / SSIM / depth L1 against hand values and an independent NumPy SSIM."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffkit.errors import EvalError
from gsffkit.eval import depth_l1_cm, psnr, ssim


def test_psnr_constant_offset_is_20_db():
    gt = torch.full((6, 7, 3), 0.5, dtype=torch.float64)
    assert psnr(gt + 0.1, gt) == pytest.approx(20.0, abs=1e-9)  # MSE 0.01
    assert psnr(gt, gt) == math.inf


def test_psnr_counts_only_masked_pixels():
    gt = torch.full((4, 4, 3), 0.5, dtype=torch.float64)
    pred = gt.clone()
    pred[:2] += 0.1  # error on the top half
    pred[2:] += 0.3  # larger error on the bottom half, excluded by the mask
    mask = torch.zeros(4, 4, dtype=torch.bool)
    mask[:2] = True
    assert psnr(pred, gt, mask) == pytest.approx(20.0, abs=1e-9)
    # unmasked: MSE = (0.01 + 0.09) / 2
    assert psnr(pred, gt) == pytest.approx(-10 * math.log10(0.05), abs=1e-9)
    with pytest.raises(EvalError, match="no pixel"):
        psnr(pred, gt, torch.zeros(4, 4, dtype=torch.bool))


def _ssim_reference(x: np.ndarray, y: np.ndarray) -> float:
    """Textbook SSIM (Wang et al. 2004) with an 11x11 Gaussian window (sigma 1.5), valid
    region only, mean over pixels and channels."""
    from scipy.signal import convolve2d

    g = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5**2))
    g /= g.sum()
    w = np.outer(g, g)
    c1, c2 = 0.01**2, 0.03**2
    vals = []
    for c in range(3):
        a, b = x[..., c].astype(np.float64), y[..., c].astype(np.float64)
        f = lambda z: convolve2d(z, w, mode="valid")  # noqa: E731
        mu_a, mu_b = f(a), f(b)
        saa, sbb, sab = f(a * a) - mu_a**2, f(b * b) - mu_b**2, f(a * b) - mu_a * mu_b
        m = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))
        vals.append(m.mean())
    return float(np.mean(vals))


def test_ssim_matches_independent_reference():
    rng = np.random.default_rng(0)
    gt = rng.uniform(size=(24, 30, 3)).astype(np.float32)
    pred = np.clip(gt + rng.normal(scale=0.1, size=gt.shape), 0, 1).astype(np.float32)
    ours = ssim(torch.from_numpy(pred), torch.from_numpy(gt))
    assert ours == pytest.approx(_ssim_reference(pred, gt), abs=1e-5)
    assert ssim(torch.from_numpy(gt), torch.from_numpy(gt)) == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(EvalError, match="11x11"):
        ssim(torch.zeros(8, 8, 3), torch.zeros(8, 8, 3))


def test_depth_l1_over_valid_gt_in_cm():
    gt = torch.tensor([[1.0, 2.0], [0.0, 4.0]])
    pred = torch.tensor([[1.02, 1.96], [9.0, 4.0]])  # the invalid pixel's error is ignored
    assert depth_l1_cm(pred, gt) == pytest.approx((2 + 4 + 0) / 3, abs=1e-5)
    with pytest.raises(EvalError, match="no valid"):
        depth_l1_cm(pred, torch.zeros(2, 2))
