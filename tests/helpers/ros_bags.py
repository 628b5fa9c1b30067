"""Tiny ROS recordings written with rosbags: a ROS1 bag or a ROS2 MCAP folder holding a
TUM-like RGB-D sequence (colour, depth, camera info, a tf tree, optionally a pose topic), for
the ROS reader's tests and the ingest CLI's. Needs ``rosbags`` (imported when writing)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gsffkit.geometry import matrix_to_quat, quat_to_matrix

W, H, N = 32, 24, 5
T0 = 1305031102.175304  # a TUM-like stamp
K = (520.9, 521.0, 325.1 / 20, 249.7 / 20)
D = (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q))


def bag_data(seed: int = 0):
    """Colour u8, depth (u16 mm and f32 m), per-frame world->camera poses, stamps."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(N, H, W, 3), dtype=np.uint8)
    mm = rng.integers(500, 5000, size=(N, H, W)).astype(np.uint16)
    mm[:, 0, :4] = 0
    metres = (mm.astype(np.float32) / np.float32(1000.0))
    metres[:, 0, :4] = np.nan  # openni 32FC1 invalid
    poses = []
    for _ in range(N):
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = rng.normal(size=3)
        poses.append(T)
    rgb_ts = T0 + np.arange(N) / 30.0
    depth_ts = rgb_ts + 0.004  # depth a few ms off, as in TUM
    return rgb, mm, metres, poses, rgb_ts, depth_ts


def write_bag(path: Path, ros2: bool, depth16: bool = False, bgr: bool = False, pose_topic: bool = False,
           skip_pose: int | None = None, with_info: bool = True, chain: bool = True):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    rgb, mm, metres, poses, rgb_ts, depth_ts = bag_data()
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        store = get_typestore(Stores.ROS2_HUMBLE)
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        tf_type = "tf2_msgs/msg/TFMessage"
        ser = store.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer

        store = get_typestore(Stores.ROS1_NOETIC)
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf/msg/tfMessage"))
        writer = Writer(path)
        tf_type = "tf/msg/tfMessage"
        ser = store.serialize_ros1
    T = store.types
    Header = T["std_msgs/msg/Header"]
    Image = T["sensor_msgs/msg/Image"]
    Time = T["builtin_interfaces/msg/Time"]

    def header(t, frame="openni_rgb_optical_frame"):
        sec = int(t)
        h = {"stamp": Time(sec=sec, nanosec=int(round((t - sec) * 1e9))), "frame_id": frame}
        if not ros2:
            h["seq"] = 0
        return Header(**h)

    def image(t, arr, enc):
        step = arr.shape[1] * arr.itemsize * (arr.shape[2] if arr.ndim == 3 else 1)
        return Image(header=header(t), height=arr.shape[0], width=arr.shape[1], encoding=enc,
                     is_bigendian=0, step=step, data=np.frombuffer(arr.tobytes(), np.uint8))

    def tstamped(t, parent, child, M):
        q = matrix_to_quat(M[:3, :3])  # wxyz
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(t, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])))

    rgb_topic, depth_topic = "/camera/rgb/image_color", "/camera/depth/image_raw" if depth16 else "/camera/depth/image"
    # TUM-like tf tree: world -> kinect (mocap, moving) -> openni_rgb_optical_frame (static offset)
    offset = np.eye(4)
    offset[:3, :3] = quat_to_matrix(np.array([0.5, -0.5, 0.5, -0.5]))
    offset[:3, 3] = [0.0, -0.02, 0.0]
    cam_poses = []
    with writer:
        c_rgb = writer.add_connection(rgb_topic, Image.__msgtype__, typestore=store)
        c_dep = writer.add_connection(depth_topic, Image.__msgtype__, typestore=store)
        c_inf = writer.add_connection("/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store) if with_info else None
        c_tf = writer.add_connection("/tf", tf_type, typestore=store)
        c_pose = writer.add_connection("/gt/pose", "geometry_msgs/msg/PoseStamped", typestore=store) if pose_topic else None
        Info = T["sensor_msgs/msg/CameraInfo"]
        fx, fy, cx, cy = K
        kw = dict(header=header(rgb_ts[0]), height=H, width=W, distortion_model="plumb_bob",
                  binning_x=0, binning_y=0,
                  roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        mats = dict(D=np.array(D), K=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]), R=np.eye(3).ravel(),
                    P=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]))
        kw.update({(k.lower() if ros2 else k): v for k, v in mats.items()})
        for i in range(N):
            ns = int(rgb_ts[i] * 1e9)
            img = rgb[i][:, :, ::-1] if bgr else rgb[i]
            writer.write(c_rgb, ns, ser(image(rgb_ts[i], np.ascontiguousarray(img), "bgr8" if bgr else "rgb8"), Image.__msgtype__))
            d = mm[i] if depth16 else metres[i]
            writer.write(c_dep, int(depth_ts[i] * 1e9), ser(image(depth_ts[i], d, "16UC1" if depth16 else "32FC1"), Image.__msgtype__))
            if with_info:
                writer.write(c_inf, ns, ser(Info(**kw), Info.__msgtype__))
            if pose_topic:
                q = matrix_to_quat(poses[i][:3, :3])
                P = T["geometry_msgs/msg/PoseStamped"](
                    header=header(rgb_ts[i], "world"),
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=poses[i][0, 3], y=poses[i][1, 3], z=poses[i][2, 3]),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])))
                writer.write(c_pose, ns, ser(P, "geometry_msgs/msg/PoseStamped"))
            if i == skip_pose:
                cam_poses.append(None)
                continue
            kin = poses[i]
            trs = [tstamped(rgb_ts[i] + 0.001, "/world", "/kinect", kin)]
            if chain:
                trs.append(tstamped(rgb_ts[i] + 0.001, "/kinect", "/openni_rgb_optical_frame", offset))
            writer.write(c_tf, ns + 1_000_000, ser(T[tf_type](transforms=trs), tf_type))
            cam_poses.append(kin @ offset if chain else kin)
    return rgb, mm, metres, poses, cam_poses, rgb_ts
