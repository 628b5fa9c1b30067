"""colmap: the sparse model read back with pycolmap; poses, camera, points and images."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit import export as ex
from gsffkit.errors import ExportError
from gsffkit.geometry import invert_se3

pycolmap = pytest.importorskip("pycolmap")


def _matrix(rigid) -> np.ndarray:
    rigid = rigid() if callable(rigid) else rigid
    T = np.eye(4)
    T[:3, :4] = rigid.matrix()
    return T


def test_model_reads_back_with_pycolmap(tiny, scene, tmp_path):
    import cv2

    paths = ex.export(tiny.run, "colmap", tmp_path / "col")
    root = tmp_path / "col"
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    (cam,) = rec.cameras.values()
    K = scene.intrinsics
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == K.size
    np.testing.assert_allclose(cam.params, [K.fx, K.fy, K.cx, K.cy])
    traj = scene.trajectory
    assert len(rec.images) == len(traj)
    for img in rec.images.values():
        idx = int(img.name.split("_")[1].split(".")[0])
        p = scene.info.frame_indices.index(idx)
        np.testing.assert_allclose(_matrix(img.cam_from_world), invert_se3(traj.cam_to_world[p]), atol=1e-9)
        bgr = cv2.imread(str(root / "images" / img.name), cv2.IMREAD_COLOR)
        assert bgr.shape == (K.height, K.width, 3)
        ref = np.round(np.clip(scene.frame(p).rgb, 0, 1) * 255).astype(np.uint8)
        np.testing.assert_array_equal(bgr[..., ::-1], ref)
    g = scene.gmap
    assert len(rec.points3D) == len(g)
    xyz = np.array([pt.xyz for pt in rec.points3D.values()])
    rgb = np.array([pt.color for pt in rec.points3D.values()])
    o1, o2 = np.lexsort(xyz.T), np.lexsort(g.means.numpy().astype(np.float64).T)
    np.testing.assert_allclose(xyz[o1], g.means.numpy()[o2], atol=1e-6)
    np.testing.assert_array_equal(rgb[o1], np.round(np.clip(g.colors.numpy()[o2], 0, 1) * 255))
    assert {q.name for q in paths} >= {"cameras.bin", "images.bin", "points3D.bin"}


def test_stride_and_point_budget_and_no_silent_overwrite(tiny, tmp_path):
    ex.export(tiny.run, "colmap", tmp_path / "c", options=["every=2", "max_points=100"])
    rec = pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0"))
    assert len(rec.images) == 3 and len(rec.points3D) == 100
    assert len(list((tmp_path / "c" / "images").iterdir())) == 3
    with pytest.raises(ExportError, match="--overwrite"):
        ex.export(tiny.run, "colmap", tmp_path / "c")
    ex.export(tiny.run, "colmap", tmp_path / "c", overwrite=True)
    assert len(pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0")).images) == 6
