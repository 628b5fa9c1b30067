"""Typed records shared by every stage. Leaf module: imports numpy only.

Conventions (kept everywhere in gsffkit):

- Camera axes: OpenCV (x right, y down, z forward). Units: metres, seconds.
- Poses are 4x4 float64 matrices named by direction: ``cam_to_world`` maps camera
  coordinates to world coordinates; ``world_to_cam`` is its inverse.
- Quaternions are ``wxyz`` inside gsffkit; file formats that use ``xyzw`` (TUM) are converted
  at the file boundary.
- Images: ``rgb`` float32 HxWx3 in [0, 1]; ``depth`` float32 HxW metres with 0 = invalid;
  ``labels`` int32 HxW with 0 = void.
- Pixel (u, v) covers [u, u+1) x [v, v+1); its centre is (u + 0.5, v + 0.5) and a camera point
  projects to u = fx * x / z + cx (the convention of gsplat and the 3DGS rasterizers).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one image size, with optional OpenCV distortion (k1 k2 p1 p2 k3)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.width, self.height)

    def resized(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics for the same camera resampled to ``width`` x ``height`` (fx, cx scale by
        width ratio; fy, cy by height ratio), as SplaTAM and NICE-SLAM scale them."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(
            self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
            width=int(width), height=int(height),
        )

    def cropped(self, edge: int) -> "Intrinsics":
        """Intrinsics after removing ``edge`` pixels from each border."""
        return dataclasses.replace(
            self, cx=self.cx - edge, cy=self.cy - edge,
            width=self.width - 2 * edge, height=self.height - 2 * edge,
        )

    def undistorted(self) -> "Intrinsics":
        """The same camera without distortion coefficients (after undistorting the image)."""
        return dataclasses.replace(self, distortion=())

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Intrinsics":
        return cls(
            fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
            width=int(d["width"]), height=int(d["height"]),
            distortion=tuple(float(x) for x in d.get("distortion", ())),
        )


@dataclass(frozen=True)
class Observation:
    """What the SLAM engine sees of one frame: images and calibration, never ground truth."""

    index: int
    timestamp: float
    rgb: np.ndarray  # float32 HxWx3 in [0, 1]
    depth: np.ndarray  # float32 HxW metres, 0 = invalid
    intrinsics: Intrinsics


@dataclass(frozen=True)
class Frame:
    """One frame of a sequence as stored: images, calibration and optional ground truth.

    ``cam_to_world`` is None when the dataset has no pose for this frame or the pose is
    invalid (``pose_valid`` False, e.g. ScanNet inf/NaN poses). ``labels`` is None without
    semantic ground truth.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    cam_to_world: np.ndarray | None = None
    labels: np.ndarray | None = None
    pose_valid: bool = True
    source_name: str = ""

    def observation(self) -> Observation:
        """The ground-truth-free view handed to the engine."""
        return Observation(self.index, self.timestamp, self.rgb, self.depth, self.intrinsics)


@dataclass(frozen=True)
class DroppedFrame:
    """A source frame that was not stored, and why (recorded in the manifest)."""

    source_index: int
    name: str
    reason: str


DepthNoise = Literal["quadratic", "constant", "none", "unknown"]
"""How a sensor's depth error grows with range (:attr:`SequenceInfo.depth_noise`):
"quadratic" (structured light / stereo: Kinect v1, Structure sensor, RealSense), "constant",
"none" (rendered depth), "unknown"."""


@dataclass(frozen=True)
class SequenceInfo:
    """Metadata of a sequence (what a reader found, what the store's manifest records)."""

    dataset: str  # "tum", "replica", "replica-semantic", "scannet", "7scenes", "folder", "ros", "synthetic"
    name: str  # e.g. "fr1_desk", "room0", "scene0000_00", "redkitchen"
    num_frames: int
    intrinsics: Intrinsics
    has_pose: bool
    has_labels: bool
    depth_scale: float  # source units per metre (5000 TUM, 6553.5 Replica, 1000 ScanNet/7-Scenes)
    source_path: str = ""
    num_classes: int = 0  # label ids are in [0, num_classes); 0 = void
    class_names: tuple[str, ...] = ()
    label_mapping: str = ""  # "raw" | "remap_unique" | "pkl" | "json" | "nyu40" | "" (no labels)
    num_invalid_poses: int = 0
    dropped: tuple[DroppedFrame, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)  # reader options and constants used
    rgb_depth_registered: bool = True  # False: colour pixels do not line up with depth pixels
    # (two unregistered cameras, e.g. 7-Scenes); the engine then tracks on depth alone
    depth_noise: DepthNoise = "unknown"  # from the sensor; engine.config.adapt_to_sequence follows it

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["intrinsics"] = self.intrinsics.to_dict()
        d["class_names"] = list(self.class_names)
        d["dropped"] = [dataclasses.asdict(x) for x in self.dropped]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SequenceInfo":
        d = dict(d)
        d["intrinsics"] = Intrinsics.from_dict(d["intrinsics"])
        d["class_names"] = tuple(d.get("class_names", ()))
        d["dropped"] = tuple(DroppedFrame(**x) for x in d.get("dropped", ()))
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@runtime_checkable
class FrameSource(Protocol):
    """Random-access frames: what readers produce and what the sequence store serves."""

    info: SequenceInfo

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]: ...


@dataclass(frozen=True)
class PriorFrame:
    """Per-frame semantic supervision handed to the engine.

    ``labels``: int32 HxW class ids (0 = void/ignored), or None.
    ``features``: float32 HxWxM feature targets (e.g. text-embedding maps), or None.
    ``confidence``: float32 HxW weights in [0, 1], or None (all ones).
    """

    index: int
    labels: np.ndarray | None = None
    features: np.ndarray | None = None
    confidence: np.ndarray | None = None


@dataclass(frozen=True)
class Vocabulary:
    """Names and their text embeddings, shared by a prior cache, the engine's label decoding
    (paper eq. 12) and text queries.

    ``names[i]`` is label index i; ``embeddings`` is float32 (L, M) with L2-normalised rows;
    ``encoder`` says which text encoder produced them (queries must use the same one).
    """

    names: tuple[str, ...]
    embeddings: np.ndarray
    encoder: str

    def __post_init__(self):
        if self.embeddings.ndim != 2 or self.embeddings.shape[0] != len(self.names):
            raise ValueError(f"vocabulary embeddings {self.embeddings.shape} do not match {len(self.names)} names")

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])


@runtime_checkable
class PriorSource(Protocol):
    """A provider of per-frame semantic supervision (``--priors gt|none|...``).

    ``kind`` is "labels", "features" or "none". ``num_classes`` counts label ids including
    void (0) for "labels"; ``feature_dim`` is M for "features". Providers that know names may
    also carry ``vocabulary`` (a :class:`Vocabulary`, or None): read it with
    ``getattr(prior, "vocabulary", None)``. For "features" priors it is what eq. 12 decodes
    labels against; for "labels" priors its names are the class names.
    """

    kind: str
    num_classes: int
    feature_dim: int

    def get(self, index: int) -> PriorFrame | None: ...
