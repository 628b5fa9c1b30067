"""3DGS PLY: header by hand, plyfile as an independent reader, exact round trips."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import ExportError
from gsffkit.export.ply import (
    SH_C0,
    STANDARD_PROPERTIES,
    gaussians_ply_bytes,
    label_palette,
    read_ply_gaussians,
)


def _gaussians(n=7, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)).astype(np.float32), rng.normal(-3, 0.5, n).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.uniform(size=(n, 3)).astype(np.float32))


def _hand_header(data: bytes):
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    return lines, body


def test_standard_header_and_body_by_hand():
    means, ls, op, col = _gaussians(5)
    data = gaussians_ply_bytes(means, ls, op, col)
    lines, body = _hand_header(data)
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    assert "element vertex 5" in lines
    props = [ln.split() for ln in lines if ln.startswith("property")]
    assert [p[2] for p in props] == list(STANDARD_PROPERTIES)
    assert all(p[1] == "float" for p in props)
    assert len(body) == 5 * 17 * 4
    rows = np.frombuffer(body, dtype="<f4").reshape(5, 17)
    np.testing.assert_array_equal(rows[:, 0:3], means)
    np.testing.assert_array_equal(rows[:, 3:6], 0)
    np.testing.assert_allclose(rows[:, 6:9], (col.astype(np.float64) - 0.5) / SH_C0, rtol=1e-6)
    np.testing.assert_array_equal(rows[:, 9], op)
    np.testing.assert_array_equal(rows[:, 10:13], np.repeat(ls[:, None], 3, 1))
    np.testing.assert_array_equal(rows[:, 13:17], np.tile([1, 0, 0, 0], (5, 1)))


def test_plyfile_and_our_reader_agree(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    means, ls, op, col = _gaussians(9)
    p = tmp_path / "m.ply"
    p.write_bytes(gaussians_ply_bytes(means, ls, op, col))
    v = plyfile.PlyData.read(str(p))["vertex"]
    assert [pr.name for pr in v.properties] == list(STANDARD_PROPERTIES)
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), means)
    np.testing.assert_array_equal(v["opacity"], op)
    ours = read_ply_gaussians(p)
    np.testing.assert_array_equal(ours.means, means)
    np.testing.assert_array_equal(ours.opacity, op)
    np.testing.assert_array_equal(ours.scales[:, 2], ls)
    np.testing.assert_allclose(ours.colors, col, atol=1e-6)
    assert ours.labels is None and ours.features is None


def test_semantic_ply_keeps_the_standard_layout_first(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    means, ls, op, col = _gaussians(6)
    labels = np.array([0, 1, 2, 2, 5, 1], dtype=np.int32)
    feats = np.random.default_rng(1).normal(size=(6, 4)).astype(np.float32)
    p = tmp_path / "s.ply"
    p.write_bytes(gaussians_ply_bytes(means, ls, op, col, labels=labels, features=feats, palette_colors=True))
    v = plyfile.PlyData.read(str(p))["vertex"]
    names = [pr.name for pr in v.properties]
    assert names[:17] == list(STANDARD_PROPERTIES)
    assert names[17:] == ["label", "f_feat_0", "f_feat_1", "f_feat_2", "f_feat_3"]
    np.testing.assert_array_equal(v["label"], labels)
    np.testing.assert_array_equal(np.stack([v[f"f_feat_{i}"] for i in range(4)], 1), feats)
    ours = read_ply_gaussians(p.read_bytes())
    np.testing.assert_array_equal(ours.labels, labels)
    np.testing.assert_array_equal(ours.features, feats)
    np.testing.assert_allclose(ours.colors, label_palette(6)[labels], atol=1e-6)
    np.testing.assert_allclose(ours.colors[0], 0.0, atol=1e-6)  # void is black


def test_palette_is_fixed_and_distinct():
    p = label_palette(40)
    assert p.shape == (40, 3) and np.all(p[0] == 0)
    np.testing.assert_array_equal(label_palette(40)[:10], label_palette(10))
    assert len({tuple(np.round(c, 4)) for c in p}) == 40


def test_reader_rejects_bad_files(tmp_path):
    with pytest.raises(ExportError, match="not a PLY"):
        read_ply_gaussians(b"hello")
    good = gaussians_ply_bytes(*_gaussians(4))
    with pytest.raises(ExportError, match="truncated"):
        read_ply_gaussians(good[:-10])
    ascii_ply = good.replace(b"binary_little_endian", b"ascii", 1)
    with pytest.raises(ExportError, match="binary_little_endian"):
        read_ply_gaussians(ascii_ply)
    with pytest.raises(ExportError, match="cannot read"):
        read_ply_gaussians(tmp_path / "missing.ply")
