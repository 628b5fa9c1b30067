"""Differentiable SE(3)/SO(3) in torch (device and dtype follow the inputs).

Twists are ``xi = [rho (translation, 3), theta (rotation, 3)]``, MonoGS's order;
``se3_exp(xi) @ world_to_cam`` is the left update used by the renderer and tracking.
Quaternions are wxyz. The NumPy twins for io/eval live in :mod:`gsffkit.geometry`.
"""

from __future__ import annotations

import torch


def skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] skew-symmetric matrices with skew(a) @ b = a x b."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def so3_exp(theta: torch.Tensor) -> torch.Tensor:
    """Rodrigues: [..., 3] axis-angle -> [..., 3, 3] rotation; Taylor series near zero."""
    angle2 = (theta * theta).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = angle2 < 1e-8
    angle2_safe = torch.where(small, torch.ones_like(angle2), angle2)
    angle = angle2_safe.sqrt()
    a = torch.where(small, 1.0 - angle2 / 6.0, torch.sin(angle) / angle)
    b = torch.where(small, 0.5 - angle2 / 24.0, (1.0 - torch.cos(angle)) / angle2_safe)
    K = skew(theta)
    eye = torch.eye(3, dtype=theta.dtype, device=theta.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """[..., 6] twist [rho, theta] -> [..., 4, 4] rigid transform."""
    rho, theta = xi[..., :3], xi[..., 3:]
    angle2 = (theta * theta).sum(-1, keepdim=True)[..., None]
    small = angle2 < 1e-8
    angle2_safe = torch.where(small, torch.ones_like(angle2), angle2)
    angle = angle2_safe.sqrt()
    b = torch.where(small, 0.5 - angle2 / 24.0, (1.0 - torch.cos(angle)) / angle2_safe)
    c = torch.where(small, 1.0 / 6.0 - angle2 / 120.0, (angle - torch.sin(angle)) / (angle2_safe * angle))
    K = skew(theta)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(K)
    R = so3_exp(theta)
    V = eye + b * K + c * (K @ K)
    t = (V @ rho[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(xi.shape[:-1] + (1, 4), dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 3] axis-angle (angles in [0, pi))."""
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5).clamp(-1.0 + 1e-7, 1.0 - 1e-7)
    angle = torch.acos(cos)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = torch.sin(angle)
    factor = torch.where(angle < 1e-4, 0.5 + angle**2 / 12.0, angle / (2.0 * s.clamp_min(1e-12)))
    return w * factor[..., None]


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] rigid transform -> [..., 6] twist [rho, theta] (inverse of se3_exp)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    theta = so3_log(R)
    angle2 = (theta * theta).sum(-1, keepdim=True)[..., None]
    small = angle2 < 1e-8
    angle2_safe = torch.where(small, torch.ones_like(angle2), angle2)
    angle = angle2_safe.sqrt()
    K = skew(theta)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand_as(K)
    # V^-1 = I - K/2 + (1/angle^2) (1 - (angle/2) cot(angle/2)) K^2
    coef = torch.where(small, 1.0 / 12.0 + angle2 / 720.0,
                       (1.0 - (angle / 2.0) / torch.tan(angle / 2.0)) / angle2_safe)
    Vinv = eye - 0.5 * K + coef * (K @ K)
    rho = (Vinv @ t[..., None])[..., 0]
    return torch.cat([rho, theta], dim=-1)


def invert_se3(T: torch.Tensor) -> torch.Tensor:
    """Inverse of [..., 4, 4] rigid transforms without a general matrix inverse."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    return torch.cat([top, T[..., 3:, :]], dim=-2)


def orthonormalise(T: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] transforms with each rotation block replaced by its nearest rotation (SVD,
    det +1). :func:`invert_se3` transposes the rotation, so a block that is only nearly
    orthonormal comes back from a pose-times-inverse update with its error grown: a keyframe
    moved by every loop closure of a run, without this, ended 1 m off after fifteen closures
    (its rotation's error x3 a closure, from float32 tracking's 1e-7)."""
    U, _, Vh = torch.linalg.svd(T[..., :3, :3])
    d = torch.linalg.det(U @ Vh)
    U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], dim=-1)
    out = T.clone()
    out[..., :3, :3] = U @ Vh
    return out


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] wxyz (normalised here) -> [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


