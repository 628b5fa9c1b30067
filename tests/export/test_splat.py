"""antimatter15 .splat: decoded by an independent numpy reader written from the layout
(32-byte records, no header) and compared with the map."""

from __future__ import annotations

import numpy as np

from gsffkit import export as ex


def _decode(data: bytes):
    n = len(data) // 32
    assert len(data) == 32 * n
    raw = np.frombuffer(data, np.uint8).reshape(n, 32)
    f = raw[:, :24].copy().view("<f4").reshape(n, 6)
    return f[:, :3], f[:, 3:6], raw[:, 24:28], raw[:, 28:32]


def test_splat_records_match_the_map(tiny, scene, tmp_path):
    (p,) = ex.export(tiny.run, "splat", tmp_path / "m.splat")
    pos, scale, rgba, rot = _decode(p.read_bytes())
    g = scene.gmap
    means, ls = g.means.numpy(), g.log_scales.numpy().astype(np.float64)
    op, col = g.opacity_logits.numpy().astype(np.float64), g.colors.numpy().astype(np.float64)
    assert len(pos) == len(means)
    # the viewer's order: decreasing volume x opacity
    key = np.exp(3 * ls) / (1 + np.exp(-op))
    order = np.argsort(-key, kind="stable")
    assert np.all(np.diff(key[order]) <= 0)
    np.testing.assert_array_equal(pos, means[order])
    np.testing.assert_allclose(scale, np.repeat(np.exp(ls[order])[:, None], 3, 1), rtol=1e-6)
    np.testing.assert_array_equal(rgba[:, :3], np.floor(np.clip(col[order], 0, 1) * 255).astype(np.uint8))
    np.testing.assert_array_equal(rgba[:, 3], np.floor(255 / (1 + np.exp(-op[order]))).astype(np.uint8))
    np.testing.assert_array_equal(rot, np.tile([255, 128, 128, 128], (len(pos), 1)))  # identity w=1
    # from the decoded values alone: the order holds up to the alpha byte's rounding
    vol = np.prod(scale.astype(np.float64), 1)
    a = rgba[:, 3] / 255.0
    assert np.all(vol[1:] * a[1:] <= vol[:-1] * (a[:-1] + 1 / 255) * (1 + 1e-6))
