"""The export registry on a run folder: formats, sidecars, trajectories, overwrite, errors."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit import export as ex
from gsffkit.errors import ExportError
from gsffkit.eval import decode_labels
from gsffkit.export.ply import read_ply_gaussians
from gsffkit.export.trajectory import read_kitti
from gsffkit.trajectory import read_tum
from tests.helpers import fakerun


@pytest.fixture(scope="module")
def gmap():
    return fakerun.make_map(n_side=5)


@pytest.fixture
def run(tmp_path, gmap):
    return fakerun.make_run(tmp_path, gmap, fakerun.gt_poses(5))


def test_ply_default_location_and_exact_round_trip(run, gmap):
    (p,) = ex.export(run, "ply")
    assert p == run / "exports" / "map.ply"
    g = read_ply_gaussians(p)
    np.testing.assert_array_equal(g.means, gmap.means.numpy())
    np.testing.assert_array_equal(g.opacity, gmap.opacity_logits.numpy())
    np.testing.assert_array_equal(g.scales, np.repeat(gmap.log_scales.numpy()[:, None], 3, 1))
    np.testing.assert_allclose(g.colors, gmap.colors.numpy(), atol=1e-6)


def test_ply_semantic_writes_sidecars(run, gmap, tmp_path):
    out = tmp_path / "o" / "scene.ply"
    paths = ex.export(run, "ply-semantic", out)
    assert [p.name for p in paths] == ["scene.ply", "scene.features.npy", "scene.labels.npy"]
    labels = decode_labels(gmap.features, fakerun.K).numpy()
    g = read_ply_gaussians(out)
    np.testing.assert_array_equal(g.labels, labels)
    np.testing.assert_array_equal(g.features, gmap.features.numpy())
    np.testing.assert_array_equal(np.load(tmp_path / "o" / "scene.features.npy"), gmap.features.numpy())
    np.testing.assert_array_equal(np.load(tmp_path / "o" / "scene.labels.npy"), labels)
    assert set(labels.tolist()) == {1, 2}


def test_ply_semantic_needs_labels(tmp_path, gmap):
    run = fakerun.make_run(tmp_path, gmap, fakerun.gt_poses(5), num_classes=0)
    with pytest.raises(ExportError, match="no semantic labels"):
        ex.export(run, "ply-semantic")


def test_trajectories_round_trip(run, tmp_path):
    poses = fakerun.gt_poses(5)
    (tum,) = ex.export(run, "trajectory-tum", tmp_path / "t.txt")
    t = read_tum(tum)
    np.testing.assert_allclose(t.cam_to_world, poses, atol=1e-12)
    np.testing.assert_allclose(t.timestamps, 0.1 * np.arange(5), atol=1e-6)
    (kitti,) = ex.export(run, "trajectory-kitti", tmp_path / "k.txt")
    lines = kitti.read_text().splitlines()
    assert len(lines) == 5 and all(len(ln.split()) == 12 for ln in lines)
    np.testing.assert_allclose(read_kitti(kitti), poses, atol=1e-12)
    assert [float(v) for v in lines[2].split()][3] == pytest.approx(poses[2, 0, 3])  # tx is the 4th number


def test_refuses_to_overwrite_unless_asked(run):
    (p,) = ex.export(run, "ply")
    p.write_bytes(b"old")
    with pytest.raises(ExportError, match="--overwrite"):
        ex.export(run, "ply")
    assert p.read_bytes() == b"old"
    ex.export(run, "ply", overwrite=True)
    assert p.read_bytes().startswith(b"ply\n")
    assert not [q for q in p.parent.iterdir() if q.name.endswith(".tmp")]


def test_unknown_format_lists_available_and_missing_extras(run):
    ex.register(ex.ExportFormat("fancy", "needs a missing module", "x.bin", lambda r, n: b"",
                                requires=("gsffkit_no_such_module",), extra="fancy"))
    try:
        with pytest.raises(ExportError) as e:
            ex.export(run, "plyy")
        msg = str(e.value)
        assert "plyy" in msg and "ply-semantic" in msg and "trajectory-kitti" in msg
        assert "fancy (needs gsffkit_no_such_module: pip install 'gsffkit[fancy]')" in msg
        with pytest.raises(ImportError, match=r"gsffkit\[fancy\]"):
            ex.export(run, "fancy")
    finally:
        ex.FORMATS.pop("fancy")


def test_failed_export_leaves_nothing(run, tmp_path):
    def boom(run_dir, name):
        return {name: b"a", "second.bin": None}  # the second file cannot be written

    ex.register(ex.ExportFormat("boom", "", "b.bin", boom))
    try:
        with pytest.raises(TypeError):
            ex.export(run, "boom", tmp_path / "b.bin")
    finally:
        ex.FORMATS.pop("boom")
    assert list(tmp_path.glob("*b.bin*")) == [] and not (tmp_path / "second.bin").exists()
