"""ROS recordings as frame sources: TUM's ROS1 ``.bag`` files and ROS2 recordings (MCAP).

Both go through ``rosbags.highlevel.AnyReader``, which deserialises with the message
definitions embedded in the recording (so TUM's ``tf/tfMessage`` needs no typestore entry).
It opens a ROS1 ``.bag``, a rosbag2 folder (``metadata.yaml`` + sqlite3 or mcap storage) or a
bare ROS2 ``.mcap`` file.

Streams (topic names are options; defaults are the TUM RGB-D bag names):

- colour ``/camera/rgb/image_color`` (sensor_msgs/Image rgb8, bgr8, rgba8, bgra8 or mono8)
  -> float32 RGB ``u8 / 255`` (as :mod:`gsffkit.io.images`);
- depth ``/camera/depth/image`` (32FC1 metres, NaN = invalid) or ``/camera/depth/image_raw``
  (16UC1 millimetres, ``depth_scale`` 1000) -> float32 metres, 0 = invalid;
- calibration ``/camera/rgb/camera_info`` (K, D, size), or the fx/fy/cx/cy options;
- ground truth: ``/tf`` (+ ``/tf_static`` when present), the pose of ``tf_child`` in
  ``tf_parent`` composed along the tf tree, each edge at its sample nearest the colour stamp
  (within ``pose_max_dt``); or a pose topic (geometry_msgs PoseStamped,
  PoseWithCovarianceStamped, TransformStamped or nav_msgs Odometry). TUM's bags publish the
  motion-capture pose as ``/world -> /kinect`` plus the openni tree down to
  ``/openni_rgb_optical_frame`` [UNCONFIRMED: no real TUM bag could be downloaded here]; the
  default child is that optical frame, so poses follow the OpenCV camera axes.

Colour and depth are associated by header stamp with :mod:`gsffkit.io.associate` (the same
methods as the TUM folder reader). Frames without a pose within ``pose_max_dt`` are kept with
``pose_valid`` False. Images are indexed once at open (header stamps read from the first bytes
of each serialised message, no image decoding) and decoded on access.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from gsffkit.config import bounded
from gsffkit.errors import DatasetError, require, where
from gsffkit.io.associate import associate
from gsffkit.io.base import drops_from_association, parse_options
from gsffkit.io.camera import LensOverrides, apply_overrides
from gsffkit.io.images import to_float_rgb
from gsffkit.io.ros_msgs import TfTree, depth_metres, pose_msg_matrix, raw_header_stamp, rgb_u8, stamp_of, tf_matrix
from gsffkit.structures import Frame, Intrinsics, SequenceInfo

log = logging.getLogger(__name__)

RGB_TOPICS = ("/camera/rgb/image_color", "/camera/rgb/image_raw")  # TUM bag names first
DEPTH_TOPICS = ("/camera/depth/image", "/camera/depth/image_raw")
INFO_TOPIC = "/camera/rgb/camera_info"
TF_TOPICS = ("/tf", "/tf_static")


@dataclass(frozen=True)
class _Streams:
    """The :class:`RosOptions` fields listed before the camera overrides: topics and ground truth."""

    rgb_topic: str | None = None
    """Colour topic; default None = the first of /camera/rgb/image_color, /camera/rgb/image_raw
    present (TUM bags)."""
    depth_topic: str | None = None
    """Depth topic; default None = the first of /camera/depth/image (32FC1 m),
    /camera/depth/image_raw (16UC1 mm) present (TUM bags)."""
    camera_info_topic: str = INFO_TOPIC
    """sensor_msgs/CameraInfo topic for K and D; default /camera/rgb/camera_info (TUM bags)."""
    pose_topic: str | None = "/tf"
    """'/tf' (tf tree, default, TUM bags), a pose topic (PoseStamped & co.), or None (no GT)."""
    tf_parent: str = "world"
    """tf world frame; default 'world' (TUM bags; leading '/' ignored)."""
    tf_child: str = "openni_rgb_optical_frame"
    """tf camera frame; default 'openni_rgb_optical_frame' (TUM bags, OpenCV axes) [UNCONFIRMED]."""
    pose_max_dt: float = bounded(0.02, gt=0)
    """Max |pose stamp - colour stamp| in s; default 0.02 (TUM associate.py window)."""
    assoc: str = "tum20ms"
    """Colour/depth association: 'tum20ms' (default: TUM associate.py, one-to-one) or
    'slam80ms' (MonoGS/SplaTAM)."""
    max_dt: float | None = bounded(None, gt=0)
    """Association window in s; default None = the method's (0.02 tum20ms, 0.08 slam80ms)."""
    depth_scale: float = bounded(1000.0, gt=0)
    """16UC1 depth units per metre; default 1000 (openni millimetres). 32FC1 is metres."""


@dataclass(frozen=True)
class RosOptions(LensOverrides, _Streams):
    """Options of :class:`RosbagReader`.

    Camera overrides (:class:`~gsffkit.io.camera.LensOverrides`) default to the CameraInfo
    message: fx, fy, cx, cy = K[0], K[4], K[2], K[5]; width and height = its size, else the
    images'; distortion = D (all zeros -> none).
    """

    name: str | None = None
    """Sequence name; default None = the recording's file name without suffix."""


# ----------------------------------------------------------------------------- the reader


class RosbagReader:
    """Frames from a ROS1 bag or a ROS2 recording (implements ``FrameSource``).

    Keeps the recording open; use as a context manager or call :meth:`close`.
    """

    dataset = "ros"

    def __init__(self, path: str | Path, **options: Any):
        AnyReader = require("rosbags.highlevel", "ros", "reading ROS recordings").AnyReader
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"ROS recording does not exist{where(self.path, param='path')}")
        self.options: RosOptions = parse_options(RosOptions, options, self.path)
        opts = self.options
        try:
            self._reader = AnyReader([self.path])
            self._reader.open()
        except Exception as exc:  # rosbags raises its own error types for bad files
            raise DatasetError(f"cannot open ROS recording ({type(exc).__name__}: {exc})"
                               f"{where(self.path)}") from exc
        try:
            self._setup(opts)
        except BaseException:
            self.close()
            raise

    # -- setup
    def _topic(self, wanted: str | None, defaults: tuple[str, ...], param: str) -> str:
        present = sorted({c.topic for c in self._reader.connections})
        cands = (wanted,) if wanted else defaults
        for t in cands:
            if t in present:
                return t
        raise DatasetError(f"topic {' or '.join(repr(t) for t in cands)} not in the recording "
                           f"(topics present: {', '.join(present) or 'none'}){where(self.path, param=param)}")

    def _conns(self, topic: str) -> list:
        return [c for c in self._reader.connections if c.topic == topic]

    def _stamps(self, topic: str) -> tuple[np.ndarray, list[tuple[Any, int]]]:
        """Header stamps of every message on an image topic, and (connection, log time) per message."""
        is2 = self._reader.is2
        stamps, where_ = [], []
        for conn, lt, raw in self._reader.messages(connections=self._conns(topic)):
            stamps.append(raw_header_stamp(raw, is2))
            where_.append((conn, lt))
        order = np.argsort(np.asarray(stamps), kind="stable")
        return np.asarray(stamps, np.float64)[order], [where_[k] for k in order]

    def _setup(self, opts: RosOptions) -> None:
        self._rgb_topic = self._topic(opts.rgb_topic, RGB_TOPICS, "rgb_topic")
        self._depth_topic = self._topic(opts.depth_topic, DEPTH_TOPICS, "depth_topic")
        rgb_ts, self._rgb_at = self._stamps(self._rgb_topic)
        depth_ts, self._depth_at = self._stamps(self._depth_topic)
        self._rgb_ts, self._depth_ts = rgb_ts, depth_ts
        if len(rgb_ts) == 0:
            raise DatasetError(f"topic '{self._rgb_topic}' has no messages{where(self.path, param='rgb_topic')}")

        # calibration
        base = None
        have_all = all(getattr(opts, k) is not None for k in ("fx", "fy", "cx", "cy"))
        info_conns = self._conns(opts.camera_info_topic)
        if info_conns:
            for conn, _, raw in self._reader.messages(connections=info_conns):
                msg = self._reader.deserialize(raw, conn.msgtype)
                K = np.asarray(getattr(msg, "K", getattr(msg, "k", None)), np.float64).reshape(3, 3)
                D = tuple(float(x) for x in np.asarray(getattr(msg, "D", getattr(msg, "d", ())), np.float64))
                if not any(D):
                    D = ()
                base = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                                  int(msg.width), int(msg.height), D[:5] if len(D) > 5 and not any(D[5:]) else D)
                break
        elif not have_all:
            self._topic(opts.camera_info_topic, (), "camera_info_topic")  # raises with the topic list
        if base is None or base.width == 0 or base.height == 0:
            first = self._decode_rgb(0)
            h, w = first.shape[:2]
            base = Intrinsics(base.fx if base else 0.0, base.fy if base else 0.0,
                              base.cx if base else 0.0, base.cy if base else 0.0, w, h,
                              base.distortion if base else ())
            if not have_all and (base.fx <= 0 or base.fy <= 0):
                raise DatasetError(f"camera info has no focal length; pass fx/fy/cx/cy"
                                   f"{where(self.path, param='camera_info_topic')}")
        self._intr = apply_overrides(base, opts, self.path)

        # ground truth
        pose_ts = None
        self._poses: list[np.ndarray | None] | None = None
        if opts.pose_topic is not None:
            pose_ts, pose_T = self._read_poses(opts)
        else:
            pose_T = None

        assoc = associate(opts.assoc, rgb_ts, depth_ts, None, max_dt=opts.max_dt,
                          names=(self._rgb_topic, self._depth_topic, "pose"), path=self.path)
        self._assoc = assoc
        self._frames_rgb = assoc.rgb
        self._frames_depth = assoc.depth
        n = len(assoc.rgb)
        self._cam_to_world: list[np.ndarray | None] = [None] * n
        if pose_T is not None:
            for k, i in enumerate(assoc.rgb):
                self._cam_to_world[k] = pose_T(float(rgb_ts[i]))
        n_invalid = sum(T is None for T in self._cam_to_world) if pose_T is not None else 0
        if pose_T is not None and n_invalid == n:
            raise DatasetError(f"no colour frame has a pose within pose_max_dt={opts.pose_max_dt:g} s"
                               f"{where(self.path, param='pose_max_dt')}")
        if n_invalid:
            log.info("%d/%d frames have no pose within %g s", n_invalid, n, opts.pose_max_dt)
        names = [f"{self._rgb_topic}@{t:.6f}" for t in rgb_ts]
        fmt = "ros2" if self._reader.is2 else "rosbag1"
        self.info = SequenceInfo(
            dataset=self.dataset, name=opts.name or self.path.name.split(".")[0], num_frames=n,
            intrinsics=self._intr, has_pose=pose_T is not None, has_labels=False,
            depth_scale=float(opts.depth_scale), source_path=str(self.path),
            num_invalid_poses=n_invalid,
            dropped=tuple(drops_from_association(assoc.dropped, names)),
            extra={"format": fmt, "rgb_topic": self._rgb_topic, "depth_topic": self._depth_topic,
                   "camera_info_topic": opts.camera_info_topic if info_conns else None,
                   "pose_topic": opts.pose_topic, "tf_parent": opts.tf_parent, "tf_child": opts.tf_child,
                   "assoc": assoc.method, "max_dt": assoc.max_dt, "pose_max_dt": opts.pose_max_dt},
        )
        log.info("%s: %d frames from %s + %s", self.path, n, self._rgb_topic, self._depth_topic)

    def _read_poses(self, opts: RosOptions):
        if opts.pose_topic == "/tf":
            tree = TfTree()
            conns = [c for c in self._reader.connections if c.topic in TF_TOPICS]
            if not conns:
                self._topic("/tf", (), "pose_topic")
            for conn, _, raw in self._reader.messages(connections=conns):
                msg = self._reader.deserialize(raw, conn.msgtype)
                for tr in msg.transforms:
                    tree.add(tr.header.frame_id, tr.child_frame_id, stamp_of(tr.header),
                             tf_matrix(tr.transform.translation, tr.transform.rotation),
                             static=conn.topic == "/tf_static")
            chain = tree.chain(opts.tf_parent, opts.tf_child)
            if chain is None:
                raise DatasetError(f"tf has no path from '{opts.tf_parent}' to '{opts.tf_child}' "
                                   f"(frames present: {', '.join(tree.frames()) or 'none'})"
                                   f"{where(self.path, param='tf_child')}")
            tree.finalize()
            return None, lambda t: tree.lookup(chain, t, opts.pose_max_dt)
        topic = self._topic(opts.pose_topic, (), "pose_topic")
        stamps, mats = [], []
        for conn, _, raw in self._reader.messages(connections=self._conns(topic)):
            s, T = pose_msg_matrix(self._reader.deserialize(raw, conn.msgtype))
            stamps.append(s)
            mats.append(T)
        if not stamps:
            raise DatasetError(f"pose topic '{topic}' has no messages{where(self.path, param='pose_topic')}")
        order = np.argsort(stamps, kind="stable")
        ts = np.asarray(stamps)[order]
        Ts = [mats[k] for k in order]

        def at(t: float) -> np.ndarray | None:
            k = int(np.searchsorted(ts, t))
            j = min((j for j in (k - 1, k) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t))
            return Ts[j].copy() if abs(ts[j] - t) <= opts.pose_max_dt else None

        return ts, at

    # -- decoding
    def _message(self, at: tuple[Any, int], topic: str, stamp: float) -> Any:
        conn, lt = at
        for c, _, raw in self._reader.messages(connections=[conn], start=lt, stop=lt + 1):
            msg = self._reader.deserialize(raw, c.msgtype)
            if abs(stamp_of(msg.header) - stamp) < 1e-9:
                return msg
        raise DatasetError(f"message at {stamp:.9f} vanished from '{topic}'{where(self.path)}")  # pragma: no cover

    def _decode_rgb(self, i_rgb: int) -> np.ndarray:
        msg = self._message(self._rgb_at[i_rgb], self._rgb_topic, float(self._rgb_ts[i_rgb]))
        return rgb_u8(msg, self.path, i_rgb)

    def __len__(self) -> int:
        return len(self._frames_rgb)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        i = int(index) + (n if index < 0 else 0)
        if not 0 <= i < n:
            raise IndexError(f"frame {index} out of range for {n} frames")
        if self._reader is None:
            raise DatasetError(f"ROS recording is closed{where(self.path)}")
        ir, jd = int(self._frames_rgb[i]), int(self._frames_depth[i])
        u8 = self._decode_rgb(ir)
        dmsg = self._message(self._depth_at[jd], self._depth_topic, float(self._depth_ts[jd]))
        depth = depth_metres(dmsg, self.options.depth_scale, self.path, i)
        w, h = self._intr.width, self._intr.height
        for what, a in (("colour", u8), ("depth", depth)):
            if a.shape[:2] != (h, w):
                raise DatasetError(f"{what} is {a.shape[1]}x{a.shape[0]} but the intrinsics are for "
                                   f"{w}x{h}{where(self.path, i, 'width/height')}")
        T = self._cam_to_world[i]
        ts = float(self._rgb_ts[ir])
        return Frame(index=i, timestamp=ts, rgb=to_float_rgb(u8), depth=depth, intrinsics=self._intr,
                     cam_to_world=None if T is None else T.copy(),
                     pose_valid=T is not None or not self.info.has_pose,
                     source_name=f"{self._rgb_topic}@{ts:.6f}")

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        r = getattr(self, "_reader", None)
        if r is not None:
            try:
                r.close()
            finally:
                self._reader = None

    def __enter__(self) -> "RosbagReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ----------------------------------------------------------------------------- detection


def detect_rosbag1(path: Path) -> bool:
    """A ``.bag`` file starting with the ROS1 bag magic."""
    path = Path(path)
    if not (path.is_file() and path.suffix == ".bag"):
        return False
    with open(path, "rb") as f:
        return f.read(13) == b"#ROSBAG V2.0\n"


def detect_ros2(path: Path) -> bool:
    """A ``.mcap`` file whose schemas are ROS2 (ros2msg/ros2idl), or a rosbag2 folder."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    if not (path.is_file() and path.suffix == ".mcap"):
        return False
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # not a readable mcap: not ours
        return False
    if summary is None:
        return False
    return any(s.encoding in ("ros2msg", "ros2idl") for s in summary.schemas.values())
