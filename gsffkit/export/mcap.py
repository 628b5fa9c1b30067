"""The run as a Foxglove-ready MCAP (``mcap``): protobuf Foxglove schemas, as the sequence
store uses (:mod:`gsffkit.io.store`), zstd chunks.

Frames: ``world`` is the run's world frame; ``camera`` (estimated) and ``camera_gt`` use
OpenCV camera axes (x right, y down, z forward), metres. Ground-truth poses are expressed in
the run's world by first-frame alignment (gt_i -> est_0 @ inv(gt_0) @ gt_i), the way a
viewer overlays them without the eval's Umeyama fit. Log times are the frame timestamps.

Topics:

- ``/tf`` (foxglove.FrameTransform): world -> camera per processed frame, and world ->
  camera_gt where the store has ground truth;
- ``/pose/estimated``, ``/pose/gt`` (foxglove.PoseInFrame) per frame;
- ``/trajectory/estimated``, ``/trajectory/gt`` (foxglove.PosesInFrame): the whole path,
  once, at the first frame's time, so it is on screen from the start;
- ``/camera/image`` (foxglove.RawImage rgb8): the input colour at the run's resolution, every
  ``every``-th frame (frame_id camera);
- ``/render/image`` (foxglove.RawImage rgb8): the map rendered at the keyframes (or at every
  ``every``-th frame with ``renders=frames``);
- ``/map/rgb`` and, with semantics, ``/map/labels`` (foxglove.PointCloud in world): the
  Gaussian means with uint8 ``red green blue alpha`` fields (colour, resp. label palette)
  and a uint32 ``label`` field, once, at the first frame's time.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded, check_fields
from gsffkit.errors import ConfigError

TOPIC_TF = "/tf"
TOPIC_POSE_EST, TOPIC_POSE_GT = "/pose/estimated", "/pose/gt"
TOPIC_TRAJ_EST, TOPIC_TRAJ_GT = "/trajectory/estimated", "/trajectory/gt"
TOPIC_IMAGE, TOPIC_RENDER = "/camera/image", "/render/image"
TOPIC_MAP_RGB, TOPIC_MAP_LABELS = "/map/rgb", "/map/labels"
WORLD, CAMERA, CAMERA_GT = "world", "camera", "camera_gt"


@dataclass(frozen=True)
class McapOptions:
    """``gsffkit export --format mcap -o key=value``."""

    every: int = bounded(1, ge=1)
    """Input images of every k-th processed frame (poses are always written for all)."""
    renders: str = "keyframes"
    """keyframes | frames (every ``every``-th) | none: where rendered images are written."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.renders not in ("keyframes", "frames", "none"):
            raise ConfigError(f"renders must be keyframes, frames or none, got {self.renders!r} (param=renders)")


def _ns(t: float) -> int:
    return max(0, int(round(float(t) * 1e9)))


def _pose(msg, T: np.ndarray) -> None:
    from gsffkit.geometry import matrix_to_quat

    q = matrix_to_quat(np.asarray(T[:3, :3], np.float64))  # w, x, y, z
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z = (float(v) for v in q)


def _transform(FrameTransform, T: np.ndarray, child: str, t_ns: int):
    from gsffkit.geometry import matrix_to_quat
    from gsffkit.io.store.encoding import stamp

    msg = FrameTransform(parent_frame_id=WORLD, child_frame_id=child)
    stamp(msg.timestamp, t_ns)
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T[:3, 3])
    q = matrix_to_quat(np.asarray(T[:3, :3], np.float64))
    msg.rotation.w, msg.rotation.x, msg.rotation.y, msg.rotation.z = (float(v) for v in q)
    return msg


def point_cloud(PointCloud, PackedElementField, xyz: np.ndarray, rgb: np.ndarray, labels: np.ndarray, t_ns: int):
    """foxglove.PointCloud: float32 x y z, uint8 red green blue alpha, uint32 label (20 bytes)."""
    from gsffkit.io.store.encoding import stamp

    rec = np.zeros(len(xyz), np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                       ("blue", "u1"), ("alpha", "u1"), ("label", "<u4")]))
    rec["x"], rec["y"], rec["z"] = (xyz[:, k] for k in range(3))
    rgb8 = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    rec["red"], rec["green"], rec["blue"] = (rgb8[:, k] for k in range(3))
    rec["alpha"] = 255
    rec["label"] = labels
    F = PackedElementField
    fields = [F(name=n, offset=rec.dtype.fields[n][1], type=t) for n, t in
              (("x", F.FLOAT32), ("y", F.FLOAT32), ("z", F.FLOAT32), ("red", F.UINT8), ("green", F.UINT8),
               ("blue", F.UINT8), ("alpha", F.UINT8), ("label", F.UINT32))]
    msg = PointCloud(frame_id=WORLD, point_stride=rec.dtype.itemsize, fields=fields, data=rec.tobytes())
    stamp(msg.timestamp, t_ns)
    msg.pose.orientation.w = 1.0
    return msg


def export_mcap(run_dir: Path, name: str, opts: McapOptions) -> bytes:
    """``mcap``: poses, images, renders and the map of the run in one Foxglove MCAP."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.writer import CompressionType, Writer

    from gsffkit.export.ply import label_palette
    from gsffkit.export.scene import load_scene
    from gsffkit.geometry import invert_se3
    from gsffkit.io.store.encoding import ProtobufChannels, raw_image, stamp

    scene = load_scene(run_dir)
    try:
        traj = scene.trajectory
        est = traj.cam_to_world
        n = len(est)
        t_ns = [_ns(t) for t in traj.timestamps]
        frames = {p: scene.frame(p) for p in range(n)}
        gt_raw = [frames[p].cam_to_world if frames[p].pose_valid else None for p in range(n)]
        first = next((p for p in range(n) if gt_raw[p] is not None), None)
        gt = [None] * n
        if first is not None:
            align = est[first] @ invert_se3(gt_raw[first])
            gt = [None if T is None else align @ T for T in gt_raw]

        buf = io.BytesIO()
        writer = Writer(buf, compression=CompressionType.ZSTD)
        writer.start(profile="", library="gsffkit")
        ch = ProtobufChannels(writer)
        seq = [0]

        def put(topic, msg, t):
            ch.write_message(topic, msg, t, t, seq[0])
            seq[0] += 1

        t0 = t_ns[0]
        for topic, poses in ((TOPIC_TRAJ_EST, list(est)), (TOPIC_TRAJ_GT, [T for T in gt if T is not None])):
            if poses:
                msg = PosesInFrame(frame_id=WORLD)
                stamp(msg.timestamp, t0)
                for T in poses:
                    _pose(msg.poses.add(), T)
                put(topic, msg, t0)
        g = scene.gmap
        xyz = g.means.numpy().astype(np.float32)
        labels = scene.labels.astype(np.uint32) if scene.has_labels else np.zeros(len(xyz), np.uint32)
        put(TOPIC_MAP_RGB, point_cloud(PointCloud, PackedElementField, xyz, g.colors.numpy(), labels, t0), t0)
        if scene.has_labels:
            pal = label_palette(max(int(labels.max()) + 1, scene.info.num_classes))[labels]
            put(TOPIC_MAP_LABELS, point_cloud(PointCloud, PackedElementField, xyz, pal, labels, t0), t0)

        if opts.renders == "keyframes":
            render_at = set(scene.positions("keyframes"))
        elif opts.renders == "frames":
            render_at = set(scene.positions("frames", opts.every))
        else:
            render_at = set()
        for p in range(n):
            t = t_ns[p]
            put(TOPIC_TF, _transform(FrameTransform, est[p], CAMERA, t), t)
            pose = PoseInFrame(frame_id=WORLD)
            stamp(pose.timestamp, t)
            _pose(pose.pose, est[p])
            put(TOPIC_POSE_EST, pose, t)
            if gt[p] is not None:
                put(TOPIC_TF, _transform(FrameTransform, gt[p], CAMERA_GT, t), t)
                pose = PoseInFrame(frame_id=WORLD)
                stamp(pose.timestamp, t)
                _pose(pose.pose, gt[p])
                put(TOPIC_POSE_GT, pose, t)
            if p % opts.every == 0:
                rgb8 = np.round(np.clip(np.asarray(frames[p].rgb, np.float32), 0, 1) * 255).astype(np.uint8)
                put(TOPIC_IMAGE, raw_image(RawImage, rgb8, "rgb8", t, CAMERA), t)
            if p in render_at:
                out = scene.render(est[p])
                rgb8 = np.round(np.clip(out.rgb.numpy(), 0, 1) * 255).astype(np.uint8)
                put(TOPIC_RENDER, raw_image(RawImage, rgb8, "rgb8", t, CAMERA), t)
        writer.add_metadata("gsffkit", {"run": scene.run_dir.name, "sequence": scene.info.sequence,
                                        "frames": "world: run world; camera, camera_gt: OpenCV axes",
                                        "class_names": ",".join(scene.info.class_names)})
        writer.finish()
        return buf.getvalue()
    finally:
        scene.close()
