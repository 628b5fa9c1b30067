"""Loss pieces of eq. 6 against hand-computed values and a NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsffkit.engine.losses import edge_mask, image_gradient, masked_l1, tracking_loss, tracking_masks
from gsffkit.errors import EngineError


def test_masked_l1_means_over_all_pixels():
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target = torch.tensor([[0.0, 0.0], [0.0, 10.0]])
    mask = torch.tensor([[True, False], [True, True]])
    # |d| = 1, 2, 3, 6; masked: 1 + 3 + 6 = 10 over 4 pixels (MonoGS normalisation)
    assert masked_l1(pred, target, mask).item() == pytest.approx(2.5)
    assert masked_l1(pred, target).item() == pytest.approx(3.0)


def test_masked_l1_broadcasts_mask_over_channels_and_weights():
    pred = torch.zeros(1, 2, 3)
    target = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]])
    w = torch.tensor([[0.5, 0.0]])
    # 0.5 * (1 + 2 + 3) / 6 elements
    assert masked_l1(pred, target, w).item() == pytest.approx(0.5)


def test_masked_l1_gradient_reaches_pred_only_where_masked():
    pred = torch.tensor([[1.0, -1.0]], requires_grad=True)
    masked_l1(pred, torch.zeros(1, 2), torch.tensor([[True, False]])).backward()
    assert pred.grad.tolist() == [[0.5, 0.0]]


def test_masked_l1_shape_mismatch_raises():
    with pytest.raises(EngineError, match="param=target"):
        masked_l1(torch.zeros(2, 2), torch.zeros(2, 3))
    with pytest.raises(EngineError, match="param=mask"):
        masked_l1(torch.zeros(2, 2), torch.zeros(2, 2), torch.ones(3, 3, dtype=torch.bool))


def test_image_gradient_of_ramp_is_its_slope():
    x = torch.arange(8, dtype=torch.float64)
    img = (0.2 + 0.05 * x)[None, :].repeat(6, 1)
    gx, gy = image_gradient(img)
    assert torch.allclose(gx[:, 1:-1], torch.full((6, 6), 0.05, dtype=torch.float64))
    # reflect padding: the border columns see the same neighbour on both sides
    assert torch.allclose(gx[:, [0, -1]], torch.zeros(6, 2, dtype=torch.float64))
    assert torch.allclose(gy, torch.zeros_like(gy))


def test_image_gradient_is_zero_next_to_dark_pixels():
    img = torch.full((5, 5), 0.5)
    img[2, 2] = 0.0  # MonoGS: any |v| <= 0.01 in the 3x3 neighbourhood silences the gradient
    gx, gy = image_gradient(img)
    assert (gx[1:4, 1:4] == 0).all() and (gy[1:4, 1:4] == 0).all()
    assert gx[0, 0] == 0 and gy[4, 4] == 0  # flat elsewhere
    gx_all, _ = image_gradient(img, dark_eps=0.0)
    assert gx_all[2, 1] != 0  # without the dark test the dip has a gradient


def _row_image(profile: np.ndarray, rows: int) -> torch.Tensor:
    return torch.from_numpy(np.repeat(profile[None, :], rows, 0)).float()


def _reference_magnitude(profile: np.ndarray) -> np.ndarray:
    """Row-constant image: Scharr/32 reduces to the central difference / 2 (reflect border)."""
    p = np.concatenate([[profile[1]], profile, [profile[-2]]])
    return np.abs(p[2:] - p[:-2]) / 2.0


def test_edge_mask_global_keeps_pixels_above_threshold_times_median():
    x = np.arange(40, dtype=np.float64)
    profile = 0.3 + 0.01 * x + 0.3 * (x >= 20)  # a ramp (gradient 0.01 everywhere) and a step
    img = _row_image(profile, 6)
    mask = edge_mask(img, edge_threshold=1.1, mode="global")
    expected_cols = {19, 20}  # the two columns whose central difference spans the step
    assert mask.shape == (6, 40)
    assert set(np.nonzero(mask[3].numpy())[0].tolist()) == expected_cols
    assert (mask == mask[0:1]).all()
    # rgb input uses the channel mean
    rgb = img[..., None].repeat(1, 1, 3)
    assert torch.equal(edge_mask(rgb), mask)


def test_edge_mask_block_uses_per_block_medians():
    x = np.arange(16, dtype=np.float64)
    strong = 0.3 + 0.01 * x + 0.2 * (x >= 8)  # strong texture (0.01/px) and a strong step
    weak = 0.55 + 0.001 * x + 0.015 * (x >= 8)  # weak texture (0.001/px) and a weak step
    profile = np.concatenate([strong, strong + 0.1, weak])  # three 16-column blocks
    img = _row_image(profile, 12)
    mag = _reference_magnitude(profile)
    glob = edge_mask(img, edge_threshold=1.1, mode="global")
    block = edge_mask(img, edge_threshold=1.1, mode="block", block_grid=3)
    # reference: per 16-column block (row blocks are identical), torch's lower median
    exp = np.zeros(48, dtype=bool)
    for c0 in (0, 16, 32):
        seg = np.repeat(mag[None, c0:c0 + 16], 4, 0).ravel()
        med = np.sort(seg)[(seg.size - 1) // 2]
        exp[c0:c0 + 16] = mag[c0:c0 + 16] > 1.1 * med
    assert np.array_equal(block[0].numpy(), exp) and (block == block[0:1]).all()
    assert exp[39] and exp[40]  # the weak step survives with its block's median (0.001) ...
    assert not glob[0, 39] and not glob[0, 40]  # ... but not with the global one (0.01)
    assert glob[0, 7] and glob[0, 8]


def test_edge_mask_bad_arguments_raise():
    with pytest.raises(EngineError, match="param=mode"):
        edge_mask(torch.rand(8, 8, 3), mode="tiles")
    with pytest.raises(EngineError, match="param=rgb"):
        edge_mask(torch.rand(8))


def _pair():
    rgb_hat = torch.tensor([[[0.5, 0.5, 0.5], [0.2, 0.2, 0.2]], [[0.9, 0.9, 0.9], [0.1, 0.1, 0.1]]])
    obs = torch.tensor([[[0.4, 0.4, 0.4], [0.0, 0.0, 0.0]], [[0.6, 0.6, 0.6], [0.3, 0.3, 0.3]]])
    depth_hat = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    obs_depth = torch.tensor([[1.5, 2.0], [0.0, 3.0]])
    alpha = torch.tensor([[0.99, 0.99], [0.99, 0.5]])
    return rgb_hat, depth_hat, alpha, obs, obs_depth


def test_tracking_masks_combine_alpha_depth_boundary_and_edge():
    rgb_hat, depth_hat, alpha, obs, obs_depth = _pair()
    m = tracking_masks(alpha, obs, obs_depth, None)
    # alpha > 0.95 and D > 0: only the top row
    assert m.visibility.tolist() == [[True, True], [False, False]]
    # the black observed pixel (rgb sum 0 <= 0.01) is not used for colour
    assert m.color.tolist() == [[True, False], [False, False]]
    edge = torch.tensor([[False, True], [True, True]])
    assert tracking_masks(alpha, obs, obs_depth, edge).color.tolist() == [[False, False], [False, False]]


def test_tracking_loss_matches_hand_computation():
    rgb_hat, depth_hat, alpha, obs, obs_depth = _pair()
    out = tracking_loss(rgb_hat, depth_hat, alpha, obs, obs_depth, None, lambda_t=0.9)
    color = 3 * 0.1 / 12  # only pixel (0, 0): |0.5 - 0.4| on 3 channels, over 2*2*3 elements
    depth = (0.5 + 0.0) / 4  # pixels (0, 0) and (0, 1), over 4 pixels
    assert out.color.item() == pytest.approx(color)
    assert out.depth.item() == pytest.approx(depth)
    assert out.total.item() == pytest.approx(0.9 * color + 0.1 * depth)
    assert (out.n_color, out.n_depth) == (1, 2)


def test_tracking_loss_without_valid_pixels_raises_instead_of_nan():
    rgb_hat, depth_hat, alpha, obs, obs_depth = _pair()
    with pytest.raises(EngineError, match=r"frame=12, param=alpha_mask"):
        tracking_loss(rgb_hat, depth_hat, torch.zeros_like(alpha), obs, obs_depth, None, frame=12)
    with pytest.raises(EngineError, match="no valid pixel"):
        tracking_loss(rgb_hat, depth_hat, alpha, obs, torch.zeros_like(obs_depth), None)
