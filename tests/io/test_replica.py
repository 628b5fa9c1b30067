"""Replica (NICE-SLAM layout) reader: round trip, cam_params lookup, traj length, real data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsffkit.errors import DatasetError
from gsffkit.io.replica import ReplicaReader
from tests.helpers.fixtures import expected_depth, expected_rgb, random_depth, rng, write_gray, write_replica


def test_round_trip_with_cam_params_in_parent_and_longer_traj(tmp_path):
    w = write_replica(tmp_path, n=3, traj_lines=10)
    r = ReplicaReader(w.root)
    assert len(r) == 3 and r.info.dataset == "replica" and r.info.name == "office0"
    assert r.info.intrinsics.fx == 10.0 and r.info.depth_scale == 6553.5
    assert r.info.depth_noise == "none"  # rendered depth
    assert r.info.extra["cam_params"] == str(w.root.parent / "cam_params.json")
    for i, f in enumerate(r):
        np.testing.assert_array_equal(f.rgb, expected_rgb(w.rgb[i]))  # JPEG: vs cv2.imread of the file
        np.testing.assert_array_equal(f.depth, expected_depth(w.depth[i], 6553.5))
        np.testing.assert_array_equal(f.cam_to_world, w.poses[i])
        assert f.timestamp == pytest.approx(i / 30.0)
        assert f.source_name == f"results/frame{i:06d}.jpg"


def test_cam_params_in_scene_folder_and_overrides(tmp_path):
    w = write_replica(tmp_path, n=2, cam_params="scene")
    r = ReplicaReader(w.root, fx=11.0, depth_scale=1000.0)
    assert r.info.intrinsics.fx == 11.0 and r.info.intrinsics.fy == 10.0
    np.testing.assert_array_equal(r[0].depth, expected_depth(w.depth[0], 1000.0))
    assert r.info.extra["options"]["fx"] == 11.0


def test_without_cam_params_uses_table_or_options(tmp_path):
    w = write_replica(tmp_path, n=1, cam_params=None)
    with pytest.raises(DatasetError, match=r"principal point \(599.5, 339.5\) is outside the 16x12"):
        ReplicaReader(w.root, width=16, height=12)
    assert ReplicaReader(w.root, **w.options).info.intrinsics.cx == w.options["cx"]


def test_traj_shorter_than_images(tmp_path):
    w = write_replica(tmp_path, n=4, traj_lines=2)
    with pytest.raises(DatasetError, match=r"traj.txt has 2 poses but the images need 4.*frame=2"):
        ReplicaReader(w.root)


def test_more_depth_than_colour(tmp_path):
    w = write_replica(tmp_path, n=2)
    write_gray(w.root / "results" / "depth000002.png", random_depth(rng()))
    with pytest.raises(DatasetError, match=r"2 colour files but 3 depth files"):
        ReplicaReader(w.root)


def test_non_rigid_pose(tmp_path):
    w = write_replica(tmp_path, n=2)
    lines = (w.root / "traj.txt").read_text().splitlines()
    vals = lines[1].split()
    vals[0] = str(float(vals[0]) * 1.5)
    lines[1] = " ".join(vals)
    (w.root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"not rigid.*frame=1, param=pose"):
        ReplicaReader(w.root)


def test_bad_cam_params(tmp_path):
    w = write_replica(tmp_path, n=1)
    (w.root.parent / "cam_params.json").write_text(json.dumps({"camera": {"w": 16, "h": 12, "fx": 1}}))
    with pytest.raises(DatasetError, match=r"lacks 'fy'.*param=fy"):
        ReplicaReader(w.root)
    (w.root.parent / "cam_params.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"invalid JSON.*cam_params"):
        ReplicaReader(w.root)


def test_missing_results_folder(tmp_path):
    (tmp_path / "room0").mkdir()
    with pytest.raises(DatasetError, match=r"folder not found.*param=results"):
        ReplicaReader(tmp_path / "room0")


@pytest.mark.realdata
def test_real_office0(shared_data):
    r = ReplicaReader(shared_data / "replica" / "office0")
    assert len(r) == 4  # traj.txt has 2000 lines; the images decide
    i = r.info.intrinsics
    assert (i.width, i.height, i.fx, i.fy, i.cx, i.cy) == (1200, 680, 600.0, 600.0, 599.5, 339.5)
    assert r.info.depth_scale == 6553.5
    f = r[3]
    assert f.rgb.shape == (680, 1200, 3) and f.depth.shape == (680, 1200)
    valid = f.depth[f.depth > 0]
    assert valid.size / f.depth.size > 0.99 and 1.0 < valid.min() and valid.max() < 3.7
    lines = (shared_data / "replica" / "office0" / "traj.txt").read_text().splitlines()
    np.testing.assert_array_equal(f.cam_to_world, np.array(lines[3].split(), float).reshape(4, 4))
