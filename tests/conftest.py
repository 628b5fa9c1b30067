"""Shared fixtures: real-data location, deterministic seeds, gpu marker auto-skip."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# tests/helpers holds the shared builders (tests/test_suite_layout.py keeps test modules out of
# imports); their asserts (e.g. cli_runner.ok) get pytest's failure messages like a test's own.
pytest.register_assert_rewrite("tests.helpers")

SHARED_DATA = Path(os.environ.get("GSFFKIT_SHARED_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data")).resolve()


def pytest_collection_modifyitems(config, items):
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except ImportError:  # pragma: no cover
        has_cuda = False
    skip_gpu = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "gpu" in item.keywords and not has_cuda:
            item.add_marker(skip_gpu)


@pytest.fixture
def shared_data() -> Path:
    """../shared/data, or skip."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def gsplat_on_cpu(monkeypatch):
    """gsplat's rasterization() on CPU tensors (tests/helpers/gsplat_cpu.py), or skip."""
    pytest.importorskip("gsplat")
    from tests.helpers.gsplat_cpu import patch_gsplat_for_cpu

    patch_gsplat_for_cpu(monkeypatch)


@pytest.fixture(autouse=True)
def _seed():
    import random

    import numpy as np

    random.seed(0)
    np.random.seed(0)
    try:
        import torch

        torch.manual_seed(0)
    except ImportError:  # pragma: no cover
        pass
