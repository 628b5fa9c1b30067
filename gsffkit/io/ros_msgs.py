"""ROS message decoding for :mod:`gsffkit.io.ros`: header stamps, sensor_msgs/Image arrays,
pose messages and the tf tree.

Works on the messages ``rosbags`` deserialises (ROS1 and ROS2 field spellings both), and on the
raw serialised bytes where only a header stamp is needed.
"""

from __future__ import annotations

import struct
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from gsffkit.errors import DatasetError, where
from gsffkit.geometry import invert_se3, pose_from_tq, xyzw_to_wxyz
from gsffkit.io.images import depth_to_metres


def norm_frame(name: str) -> str:
    return name.lstrip("/")


def stamp_of(header: Any) -> float:
    st = header.stamp
    sec = getattr(st, "sec", None)
    if sec is None:
        sec = st.secs
    nsec = getattr(st, "nanosec", None)
    if nsec is None:
        nsec = st.nsecs
    return float(sec) + float(nsec) * 1e-9


def raw_header_stamp(raw: bytes | memoryview, is2: bool) -> float:
    """Header stamp of a serialised message that starts with a std_msgs/Header.

    ROS1: uint32 seq, uint32 secs, uint32 nsecs (little endian). ROS2 CDR: a 4-byte
    encapsulation header (byte 1: 1 = little endian), then int32 sec, uint32 nanosec.
    """
    b = bytes(raw[:12])
    if is2:
        fmt = "<iI" if b[1] == 1 else ">iI"
        sec, nsec = struct.unpack(fmt, b[4:12])
    else:
        sec, nsec = struct.unpack("<II", b[4:12])
    return float(sec) + float(nsec) * 1e-9


def tf_matrix(translation: Any, rotation: Any) -> np.ndarray:
    q = xyzw_to_wxyz(np.array([rotation.x, rotation.y, rotation.z, rotation.w], np.float64))
    return pose_from_tq(np.array([translation.x, translation.y, translation.z], np.float64), q)


def pose_msg_matrix(msg: Any) -> tuple[float, np.ndarray]:
    """(stamp, cam_to_world) from PoseStamped, PoseWithCovarianceStamped, TransformStamped or Odometry."""
    if hasattr(msg, "transform"):
        return stamp_of(msg.header), tf_matrix(msg.transform.translation, msg.transform.rotation)
    pose = msg.pose
    if hasattr(pose, "pose"):  # ...WithCovariance
        pose = pose.pose
    return stamp_of(msg.header), tf_matrix(pose.position, pose.orientation)


def image_array(msg: Any, path: Path, frame: int | None, param: str) -> tuple[np.ndarray, str]:
    """sensor_msgs/Image -> (HxW or HxWxC array, encoding), honouring step and endianness."""
    enc = str(msg.encoding).lower()
    spec = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4),
            "bgra8": (np.uint8, 4), "mono8": (np.uint8, 1), "8uc1": (np.uint8, 1),
            "8uc3": (np.uint8, 3), "16uc1": (np.uint16, 1), "mono16": (np.uint16, 1),
            "32fc1": (np.float32, 1)}.get(enc)
    if spec is None:
        raise DatasetError(f"unsupported image encoding '{msg.encoding}'{where(path, frame, param)}")
    dtype, ch = spec
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * ch * np.dtype(dtype).itemsize
    data = np.frombuffer(memoryview(msg.data), np.uint8)
    if step < row or data.size < step * h:
        raise DatasetError(f"image data has {data.size} bytes, expected {h} rows of step {step} "
                           f">= {row}{where(path, frame, param)}")
    rows = data[: step * h].reshape(h, step)[:, :row]
    order = ">" if int(getattr(msg, "is_bigendian", 0)) else "<"
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order)).astype(dtype, copy=False)
    arr = arr.reshape(h, w, ch) if ch > 1 else arr.reshape(h, w)
    return arr, enc


def rgb_u8(msg: Any, path: Path, frame: int | None) -> np.ndarray:
    arr, enc = image_array(msg, path, frame, "rgb_topic")
    if arr.ndim == 2:
        return np.ascontiguousarray(np.repeat(arr[:, :, None], 3, axis=2))
    if enc.startswith("bgr"):
        return np.ascontiguousarray(arr[:, :, 2::-1])
    return np.ascontiguousarray(arr[:, :, :3])


def depth_metres(msg: Any, depth_scale: float, path: Path, frame: int | None) -> np.ndarray:
    arr, enc = image_array(msg, path, frame, "depth_topic")
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.float32):
        raise DatasetError(f"depth must be 16UC1 or 32FC1, got '{msg.encoding}'"
                           f"{where(path, frame, 'depth_topic')}")
    if arr.dtype == np.float32:
        return depth_to_metres(arr, 1.0)
    return depth_to_metres(arr, depth_scale, (0,))


class TfTree:
    """Transforms per (parent, child) edge over time; pose of one frame in another at time t."""

    def __init__(self) -> None:
        self.edges: dict[tuple[str, str], tuple[list[float], list[np.ndarray]]] = {}
        self.static: dict[tuple[str, str], np.ndarray] = {}

    def add(self, parent: str, child: str, stamp: float, T: np.ndarray, static: bool) -> None:
        key = (norm_frame(parent), norm_frame(child))
        if static:
            self.static[key] = T
        else:
            ts, Ts = self.edges.setdefault(key, ([], []))
            ts.append(stamp)
            Ts.append(T)

    def frames(self) -> list[str]:
        return sorted({f for k in list(self.edges) + list(self.static) for f in k})

    def chain(self, parent: str, child: str) -> list[tuple[tuple[str, str], bool]] | None:
        """Edges from parent to child (breadth-first); bool = traversed forward."""
        parent, child = norm_frame(parent), norm_frame(child)
        adj: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
        for a, b in list(self.edges) + list(self.static):
            adj.setdefault(a, []).append((b, (a, b), True))
            adj.setdefault(b, []).append((a, (a, b), False))
        prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {parent: None}
        todo = deque([parent])
        while todo:
            f = todo.popleft()
            if f == child:
                break
            for g, e, fwd in adj.get(f, []):
                if g not in prev:
                    prev[g] = (f, e, fwd)
                    todo.append(g)
        if child not in prev:
            return None
        out = []
        f = child
        while prev[f] is not None:
            p, e, fwd = prev[f]
            out.append((e, fwd))
            f = p
        return out[::-1]

    def finalize(self) -> None:
        for key, (ts, Ts) in self.edges.items():
            order = np.argsort(np.asarray(ts), kind="stable")
            self.edges[key] = (np.asarray(ts)[order], np.stack(Ts)[order])

    def lookup(self, chain: list, t: float, max_dt: float) -> np.ndarray | None:
        T = np.eye(4)
        for e, fwd in chain:
            if e in self.static:
                E = self.static[e]
            else:
                ts, Ts = self.edges[e]
                k = int(np.searchsorted(ts, t))
                cand = [j for j in (k - 1, k) if 0 <= j < len(ts)]
                j = min(cand, key=lambda j: abs(ts[j] - t))
                if abs(ts[j] - t) > max_dt:
                    return None
                E = Ts[j]
            T = T @ (E if fwd else invert_se3(E))
        return T
