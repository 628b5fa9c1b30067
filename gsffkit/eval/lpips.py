"""LPIPS: which backbone weights the evaluation was given, and why LPIPS was or was not computed.

LPIPS (Zhang et al., CVPR 2018) compares unit-normalised activations of an ImageNet backbone
(AlexNet or VGG) through learned per-channel linear heads; it needs the backbone's and the
heads' trained weights, and gsffkit never downloads any. A user points the evaluation at a
local weights file with ``gsffkit eval --lpips-weights PATH`` or the environment variable
``GSFFKIT_LPIPS_WEIGHTS`` (the flag wins; an empty variable counts as unset).

A given file is checked before anything is evaluated: it must exist, be a file and load as a
state dict of tensors (``.safetensors`` through safetensors, anything else through
``torch.load(weights_only=True)``); otherwise :class:`EvalError` names the file and the flag.

This version does not run the LPIPS network itself: with weights the report says so (and, when
torchvision is not installed, that torchvision is missing); without weights it says
"not computed: no weights given". No LPIPS value is ever estimated.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from gsffkit.errors import EvalError, where
from gsffkit.eval.render_metrics import Unavailable

ENV_VAR = "GSFFKIT_LPIPS_WEIGHTS"
PARAM = "--lpips-weights"


def resolve_weights(path: str | Path | None = None) -> Path | None:
    """The weights file to use (``path``, else $GSFFKIT_LPIPS_WEIGHTS, else None), checked."""
    if path is None or str(path) == "":
        path = os.environ.get(ENV_VAR) or None
        param = ENV_VAR
    else:
        param = PARAM
    if path is None:
        return None
    p = Path(path).expanduser()
    if not p.exists():
        raise EvalError("LPIPS weights file not found" + where(path=p, param=param))
    if not p.is_file():
        raise EvalError("LPIPS weights must be a file (a state dict), not a folder" + where(path=p, param=param))
    _check_state_dict(p, param)
    return p


def _check_state_dict(p: Path, param: str) -> None:
    import torch

    try:
        if p.suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(p), framework="pt") as f:
                n = len(list(f.keys()))
            ok = n > 0
        else:
            sd = torch.load(p, map_location="cpu", weights_only=True)
            ok = isinstance(sd, dict) and any(isinstance(v, torch.Tensor) for v in sd.values())
    except Exception as exc:  # any reader failure means: not a weights file
        raise EvalError(f"LPIPS weights are not a readable state dict ({type(exc).__name__})"
                        + where(path=p, param=param)) from None
    if not ok:
        raise EvalError("LPIPS weights file holds no tensor" + where(path=p, param=param))


def lpips_status(weights: Path | None) -> Unavailable:
    """The report's LPIPS entry (never a number; see the module docstring)."""
    if weights is None:
        return Unavailable("lpips", f"not computed: no weights given ({PARAM} PATH or {ENV_VAR})")
    if importlib.util.find_spec("torchvision") is None:
        return Unavailable("lpips", f"not computed: torchvision missing (weights {weights.name} given)")
    return Unavailable("lpips", f"not computed: this gsffkit version does not run the LPIPS network "
                                f"(weights {weights.name} checked)")
