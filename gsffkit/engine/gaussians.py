"""The map: isotropic Gaussians with colour and an N-dim semantic feature.

Parameters are stored pre-activation (log-scale, opacity logit) so optimisers work in an
unconstrained space; colours are stored as RGB (SplaTAM style) and converted to SH0 only at
export (f_dc = (rgb - 0.5) / C0).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import torch

SH_C0 = 0.28209479177387814


@dataclass
class GaussianMap:
    """Tensors of one map; all on one device, float32 unless the caller chooses otherwise.

    means [N, 3] world positions; log_scales [N] log std in metres; opacity_logits [N];
    colors [N, 3] RGB; features [N, F] (F may be 0); created_at [N] int64 keyframe
    index (bookkeeping for window pruning and debugging).
    """

    means: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    colors: torch.Tensor
    features: torch.Tensor
    created_at: torch.Tensor

    @classmethod
    def empty(cls, feature_dim: int, device=None, dtype=torch.float32) -> "GaussianMap":
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        return cls(z(0, 3), z(0), z(0), z(0, 3), z(0, feature_dim),
                   torch.zeros(0, dtype=torch.int64, device=device))

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def feature_dim(self) -> int:
        return self.features.shape[1]

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def cat(self, other: "GaussianMap") -> "GaussianMap":
        return GaussianMap(**{k: torch.cat([v, getattr(other, k)], 0) for k, v in self.tensors().items()})

    def select(self, mask_or_index: torch.Tensor) -> "GaussianMap":
        return GaussianMap(**{k: v[mask_or_index] for k, v in self.tensors().items()})

    def detach(self) -> "GaussianMap":
        return GaussianMap(**{k: v.detach().clone() for k, v in self.tensors().items()})

    def to(self, device) -> "GaussianMap":
        return GaussianMap(**{k: v.to(device) for k, v in self.tensors().items()})

    def save(self, path: str | Path) -> None:
        """safetensors file (atomic)."""
        from safetensors.torch import save

        from gsffkit.atomic import atomic_write_bytes

        atomic_write_bytes(path, save({k: v.detach().contiguous().cpu() for k, v in self.tensors().items()}))

    @classmethod
    def load(cls, path: str | Path, device=None) -> "GaussianMap":
        from safetensors.torch import load_file

        d = load_file(str(path))
        return cls(**{f.name: d[f.name].to(device) if device else d[f.name] for f in fields(cls)})
