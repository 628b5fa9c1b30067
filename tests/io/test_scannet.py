"""ScanNet SensReader export: resize to depth resolution, NYU40 labels, flagged inf poses."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from gsffkit.errors import DatasetError
from gsffkit.io.scannet import ScanNetReader
from tests.helpers.fixtures import (
    expected_depth,
    expected_rgb,
    random_depth,
    rng,
    write_gray,
    write_matrix,
    write_scannet,
)

NYU = {0: 0, 1: 1, 2: 5, 40: 39, 999: 0}  # the fixture's tsv; 999 is not in it


def _nyu(raw):
    return np.vectorize(NYU.get)(raw).astype(np.int32)


def test_round_trip_resized_colour_scaled_intrinsics_nyu40_labels(tmp_path):
    w = write_scannet(tmp_path, n=3)
    r = ScanNetReader(w.root, **w.options)
    i = r.info.intrinsics
    # colour K (40, 41, 15.5, 11.5) at 32x24 scaled by 16/32, 12/24
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (20.0, 20.5, 7.75, 5.75, 16, 12)
    assert r.info.label_mapping == "nyu40" and r.info.num_classes == 41 and r.info.class_names[5] == "chair"
    for k, f in enumerate(r):
        ref = cv2.resize(w.rgb[k], (16, 12), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_array_equal(f.rgb, expected_rgb(ref))
        np.testing.assert_array_equal(f.depth, expected_depth(w.depth[k], 1000.0))
        np.testing.assert_array_equal(f.labels, cv2.resize(_nyu(w.labels[k]), (16, 12),
                                                           interpolation=cv2.INTER_NEAREST))
        np.testing.assert_allclose(f.cam_to_world, w.poses[k], atol=1e-15)
        assert f.source_name == f"color/{k}.jpg"


def test_depth_intrinsics_option(tmp_path):
    w = write_scannet(tmp_path, n=1, labels=False)
    i = ScanNetReader(w.root, intrinsics="depth", **w.options).info.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy) == (19.0, 20.0, 7.5, 5.5)


def test_crop_edge(tmp_path):
    w = write_scannet(tmp_path, n=1)
    r = ScanNetReader(w.root, crop_edge=2, **w.options)
    f = r[0]
    assert f.rgb.shape == (8, 12, 3) and f.labels.shape == (8, 12)
    assert r.info.intrinsics.cx == 7.75 - 2 and r.info.intrinsics.cy == 5.75 - 2
    np.testing.assert_array_equal(f.depth, expected_depth(w.depth[0], 1000.0)[2:-2, 2:-2])


def test_inf_pose_is_a_flagged_frame(tmp_path):
    w = write_scannet(tmp_path, n=3, nan_pose_at=1)
    r = ScanNetReader(w.root, **w.options)
    assert len(r) == 3 and r.info.num_invalid_poses == 1 and r.info.has_pose
    f = r[1]
    assert not f.pose_valid and f.cam_to_world is None
    assert r[2].pose_valid and r[2].cam_to_world is not None


def test_non_rigid_pose_is_an_error(tmp_path):
    w = write_scannet(tmp_path, n=2)
    write_matrix(w.root / "pose" / "1.txt", np.diag([2.0, 1, 1, 1]))
    with pytest.raises(DatasetError, match=r"not rigid.*1.txt, frame=1, param=pose"):
        ScanNetReader(w.root, **w.options)


def test_without_tsv_labels_stay_raw_with_warning(tmp_path, caplog):
    w = write_scannet(tmp_path, n=1, tsv=None)
    with caplog.at_level(logging.WARNING, logger="gsffkit.io.scannet"):
        r = ScanNetReader(w.root, **w.options)
    assert "labels kept as raw" in caplog.text and r.info.label_mapping == "raw"
    np.testing.assert_array_equal(r[0].labels, cv2.resize(w.labels[0], (16, 12), interpolation=cv2.INTER_NEAREST))
    with pytest.raises(DatasetError, match=r"needs scannetv2-labels.combined.tsv.*param=label_tsv"):
        ScanNetReader(w.root, labels="nyu40", **w.options)


def test_tsv_in_scene_folder_and_labels_none(tmp_path):
    w = write_scannet(tmp_path, n=1, tsv="scene")
    assert ScanNetReader(w.root, **w.options).info.label_mapping == "nyu40"
    r = ScanNetReader(w.root, labels="none", **w.options)
    assert not r.info.has_labels and r[0].labels is None


def test_more_depth_than_colour(tmp_path):
    w = write_scannet(tmp_path, n=2, labels=False)
    write_gray(w.root / "depth" / "2.png", random_depth(rng(), 16, 12))
    with pytest.raises(DatasetError, match=r"2 colour files but 3 depth files"):
        ScanNetReader(w.root, **w.options)


def test_colour_not_at_colour_resolution(tmp_path):
    w = write_scannet(tmp_path, n=1, labels=False)
    r = ScanNetReader(w.root, color_width=64, color_height=48, width=16, height=12)
    with pytest.raises(DatasetError, match=r"colour is 32x24 but the colour intrinsics are for 64x48.*param=rgb"):
        r[0]


def test_bad_intrinsics_file(tmp_path):
    w = write_scannet(tmp_path, n=1)
    (w.root / "intrinsic" / "intrinsic_color.txt").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(DatasetError, match=r"expected a 4x4 or 3x3 matrix, found 6 numbers.*param=intrinsic_color"):
        ScanNetReader(w.root, **w.options)
