"""exr: per-keyframe multi-channel OpenEXR read back with the OpenEXR package."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit import export as ex

OpenEXR = pytest.importorskip("OpenEXR")


def _read(p):
    with OpenEXR.File(str(p), separate_channels=True) as f:
        return dict(f.header()), {k: np.array(v.pixels) for k, v in f.channels().items()}


def test_keyframe_files_carry_the_renders(tiny, scene, tmp_path):
    from gsffkit.eval import decode_labels
    from gsffkit.export.scene import expected_depth

    paths = ex.export(tiny.run, "exr", tmp_path / "e")
    kf = scene.positions("keyframes")
    assert sorted(p.name for p in paths) == [f"frame_{scene.info.frame_indices[p]:06d}.exr" for p in kf]
    p = kf[-1]
    hdr, ch = _read(tmp_path / "e" / f"frame_{scene.info.frame_indices[p]:06d}.exr")
    assert {"R", "G", "B", "Z", "A", "label", "pca.R", "pca.G", "pca.B"} == set(ch)
    T = scene.trajectory.cam_to_world[p]
    np.testing.assert_array_equal(hdr["camToWorld"], T)
    assert hdr["frameIndex"] == scene.info.frame_indices[p]
    np.testing.assert_array_equal(hdr["intrinsics"], scene.intrinsics.K)
    assert hdr["classNames"].split(",") == list(scene.info.class_names)
    out = scene.render(T, features=True)
    np.testing.assert_array_equal(ch["Z"], expected_depth(out))
    np.testing.assert_array_equal(ch["A"], out.alpha.numpy())
    np.testing.assert_array_equal(np.stack([ch[c] for c in "RGB"], -1), out.rgb.numpy())
    assert ch["label"].dtype == np.uint32
    np.testing.assert_array_equal(ch["label"], decode_labels(out.features, scene.info.num_classes).numpy())
    assert ch["Z"].shape == (scene.intrinsics.height, scene.intrinsics.width)
    # the PCA channels are a linear image of the rendered features: a least-squares fit explains them
    f = out.features.numpy().reshape(-1, scene.gmap.feature_dim).astype(np.float64)
    pca = np.stack([ch[f"pca.{c}"] for c in "RGB"], -1).reshape(-1, 3).astype(np.float64)
    A = np.concatenate([f, out.alpha.numpy().reshape(-1, 1)], 1)
    coef, *_ = np.linalg.lstsq(A, pca, rcond=None)
    np.testing.assert_allclose(A @ coef, pca, atol=1e-3 * np.abs(pca).max())
    assert pca.std(0).min() > 0


def test_every_kth_frame_with_all_features(tiny, scene, tmp_path):
    paths = ex.export(tiny.run, "exr", tmp_path / "e", options=["views=frames", "every=3", "features=full"])
    assert len(paths) == 2
    _, ch = _read(paths[0])
    F = scene.gmap.feature_dim
    assert {f"feat.{c:02d}" for c in range(F)} <= set(ch)
    out = scene.render(scene.trajectory.cam_to_world[0], features=True)
    np.testing.assert_array_equal(np.stack([ch[f"feat.{c:02d}"] for c in range(F)], -1), out.features.numpy())


def test_plain_run_has_no_label_channel(tiny, tmp_path):
    paths = ex.export(tiny.plain, "exr", tmp_path / "e", options=["features=none"])
    _, ch = _read(paths[0])
    assert set(ch) == {"R", "G", "B", "Z", "A"}
