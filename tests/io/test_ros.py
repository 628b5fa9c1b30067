"""ROS readers: exact round trip from ROS1 bags and ROS2 MCAP recordings written with rosbags."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import DatasetError
from gsffkit.io.ros import RosbagReader, detect_ros2, detect_rosbag1
from gsffkit.structures import FrameSource
from tests.helpers.ros_bags import D, H, K, N, W
from tests.helpers.ros_bags import write_bag as _write

pytest.importorskip("rosbags")

def _check(reader, rgb, mm, metres, cam_poses, rgb_ts, depth16=False):
    assert isinstance(reader, FrameSource)
    assert len(reader) == N and reader.info.num_frames == N
    intr = reader.info.intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (*K, W, H)
    assert intr.distortion == D
    for i, f in enumerate(reader):
        assert f.rgb.dtype == np.float32 and np.array_equal(f.rgb, rgb[i].astype(np.float32) / np.float32(255))
        want = mm[i].astype(np.float32) / np.float32(1000.0) if depth16 else np.nan_to_num(metres[i], nan=0.0)
        assert f.depth.dtype == np.float32 and f.depth.tobytes() == want.tobytes()
        assert f.depth[0, :4].tolist() == [0.0] * 4
        assert abs(f.timestamp - rgb_ts[i]) < 1e-6
        if cam_poses[i] is None:
            assert f.cam_to_world is None and not f.pose_valid
        else:
            assert f.pose_valid
            np.testing.assert_allclose(f.cam_to_world, cam_poses[i], atol=1e-12)


@pytest.mark.parametrize("depth16", [False, True])
def test_ros1_bag_round_trip(tmp_path, depth16):
    p = tmp_path / "rgbd_dataset_freiburg1_xyz.bag"
    rgb, mm, metres, poses, cam_poses, rgb_ts = _write(p, ros2=False, depth16=depth16)
    assert detect_rosbag1(p) and not detect_ros2(p)
    with RosbagReader(p) as r:
        _check(r, rgb, mm, metres, cam_poses, rgb_ts, depth16)
        assert r.info.extra["format"] == "rosbag1" and r.info.name == "rgbd_dataset_freiburg1_xyz"
        # random access == sequential
        assert np.array_equal(r[3].rgb, list(r)[3].rgb) and r[-1].index == N - 1


def test_ros2_mcap_round_trip(tmp_path):
    p = tmp_path / "rec2"
    rgb, mm, metres, poses, cam_poses, rgb_ts = _write(p, ros2=True, bgr=True)
    mcap = next(p.glob("*.mcap"))
    assert detect_ros2(mcap) and detect_ros2(p) and not detect_rosbag1(mcap)
    for path in (p, mcap):  # the rosbag2 folder and the bare .mcap file
        with RosbagReader(path) as r:
            _check(r, rgb, mm, metres, cam_poses, rgb_ts)
            assert r.info.extra["format"] == "ros2"


def test_pose_topic_option_and_missing_pose(tmp_path):
    p = tmp_path / "b.bag"
    rgb, mm, metres, poses, cam_poses, rgb_ts = _write(p, ros2=False, pose_topic=True, skip_pose=2)
    with RosbagReader(p, pose_topic="/gt/pose") as r:
        for i in range(N):
            np.testing.assert_allclose(r[i].cam_to_world, poses[i], atol=1e-12)  # PoseStamped has all 5
    with RosbagReader(p, tf_child="kinect") as r:
        assert r.info.num_invalid_poses == 1
        assert r[2].cam_to_world is None and not r[2].pose_valid
        np.testing.assert_allclose(r[1].cam_to_world, poses[1], atol=1e-12)
    with RosbagReader(p, pose_topic=None) as r:
        assert not r.info.has_pose and r[0].cam_to_world is None


def test_intrinsics_override_without_camera_info(tmp_path):
    p = tmp_path / "b.bag"
    _write(p, ros2=False, with_info=False)
    with pytest.raises(DatasetError, match=r"'/camera/rgb/camera_info' not in the recording \(topics present: "
                                           r"/camera/depth/image, /camera/rgb/image_color, /tf\)"):
        RosbagReader(p)
    with RosbagReader(p, fx=500.0, fy=501.0, cx=16.0, cy=12.0) as r:
        assert (r.info.intrinsics.fx, r.info.intrinsics.width, r.info.intrinsics.height) == (500.0, W, H)


def test_missing_topic_names_topics_present(tmp_path):
    p = tmp_path / "b.bag"
    _write(p, ros2=False)
    with pytest.raises(DatasetError, match=r"'/kinect/rgb' not in the recording \(topics present: "
                                           r"/camera/depth/image, /camera/rgb/camera_info, /camera/rgb/image_color, /tf\)"
                                           r".*param=rgb_topic"):
        RosbagReader(p, rgb_topic="/kinect/rgb")
    with pytest.raises(DatasetError, match=r"no path from 'world' to 'nowhere' \(frames present: kinect, "
                                           r"openni_rgb_optical_frame, world\)"):
        RosbagReader(p, tf_child="nowhere")


def test_bad_path(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        RosbagReader(tmp_path / "none.bag")
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    assert not detect_rosbag1(tmp_path / "junk.bag")
    with pytest.raises(DatasetError, match="cannot open"):
        RosbagReader(tmp_path / "junk.bag")


def test_bag_to_store_round_trip(tmp_path):
    """Bag -> sequence store -> frames equal to what the bag reader yields."""
    from gsffkit.io.store import SequenceStore, write_store

    p = tmp_path / "b.bag"
    _write(p, ros2=False, depth16=True)
    with RosbagReader(p) as r:
        write_store(r, tmp_path / "store")
        frames = list(r)
    with SequenceStore(tmp_path / "store") as st:
        assert st.manifest["topics"]["/camera/depth"]["encodings"] == {"16UC1": N}
        for a, b in zip(frames, st, strict=True):
            assert a.rgb.tobytes() == b.rgb.tobytes() and a.depth.tobytes() == b.depth.tobytes()
            assert a.cam_to_world.tobytes() == b.cam_to_world.tobytes() and a.intrinsics == b.intrinsics


def test_registered_with_the_source_registry(tmp_path):
    sources = pytest.importorskip("gsffkit.io.sources")
    assert {"rosbag1", "ros2"} <= set(sources.known_formats())
    p = tmp_path / "b.bag"
    _write(p, ros2=False)
    assert "rosbag1" in sources.detect_formats(p)
    src = sources.open_source(p)
    try:
        assert isinstance(src, RosbagReader) and len(src) == N
    finally:
        src.close()
