"""gsffkit.engine.lie: projection of nearly orthonormal poses back onto SE(3)."""

from __future__ import annotations

import torch

from gsffkit.engine.lie import orthonormalise, se3_exp


def _orthonormality_error(T: torch.Tensor) -> float:
    R = T[..., :3, :3]
    return float((R.transpose(-1, -2) @ R - torch.eye(3, dtype=T.dtype)).abs().max())


def test_orthonormalise_returns_the_rotation_a_symmetric_error_was_added_to():
    """R (I + E) with E symmetric has R as its nearest rotation (polar decomposition): the
    projection must give R back, det +1, and leave the translation and the last row alone."""
    g = torch.Generator().manual_seed(0)
    T = se3_exp(torch.randn(5, 6, generator=g, dtype=torch.float64))
    E = 1e-4 * torch.randn(5, 3, 3, generator=g, dtype=torch.float64)
    bent = T.clone()
    bent[:, :3, :3] = T[:, :3, :3] @ (torch.eye(3, dtype=torch.float64) + 0.5 * (E + E.transpose(-1, -2)))
    out = orthonormalise(bent)
    assert _orthonormality_error(bent) > 1e-5
    assert _orthonormality_error(out) < 1e-12
    assert torch.allclose(torch.linalg.det(out[:, :3, :3]), torch.ones(5, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(out[:, :3, :3], T[:, :3, :3], atol=1e-7)  # error second order in E
    assert out[:, :3, 3].equal(bent[:, :3, 3]) and out[:, 3].equal(bent[:, 3])


def test_orthonormalise_leaves_an_exact_rotation_and_its_input_alone():
    T = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.4, -0.5, 0.6], dtype=torch.float64))
    before = T.clone()
    assert torch.allclose(orthonormalise(T), T, atol=1e-14)
    assert T.equal(before)
