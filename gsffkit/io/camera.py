"""Reader intrinsics: the camera-overrides record every reader's options share, and the one
function that applies it to the calibration a reader found.

Each reader starts from its dataset's calibration (a calibration file, the dataset's published
constants, a ROS CameraInfo) and lets the user replace any value with ``-o fx=...`` and friends.
The override fields are declared here once; a reader's options dataclass inherits the record
for the values it accepts:

- :class:`PinholeOverrides`: ``fx fy cx cy`` (ScanNet, whose image sizes are its own options);
- :class:`CameraOverrides`: + ``width height`` (Replica, Replica semantic, 7-Scenes);
- :class:`LensOverrides`: + ``distortion`` (folder, TUM, ROS).

The options stay flat (``-o fx=500``, ``FolderReader(path, fx=500)``). Field order is part of
the stored output (a store's manifest lists the reader options in field order), and dataclasses
put the fields of base classes first, last base first: an options class that has fields before
the overrides lists them in a small dataclass named as the last base
(``class TumOptions(LensOverrides, _TumCamera)``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from gsffkit.config import bounded, check_fields
from gsffkit.errors import DatasetError, where
from gsffkit.structures import Intrinsics


@dataclass(frozen=True)
class PinholeOverrides:
    """Camera-matrix overrides in pixels; None keeps the reader's calibration (its options class
    says where that comes from)."""

    fx: float | None = bounded(None, gt=0)
    """Focal length x in px (> 0); default None = the reader's calibration."""
    fy: float | None = bounded(None, gt=0)
    """Focal length y in px (> 0); default None = the reader's calibration."""
    cx: float | None = bounded(None, ge=0)
    """Principal point x in px (>= 0); default None = the reader's calibration."""
    cy: float | None = bounded(None, ge=0)
    """Principal point y in px (>= 0); default None = the reader's calibration."""

    def __post_init__(self) -> None:  # the readers' options classes inherit it
        check_fields(self)


@dataclass(frozen=True)
class CameraOverrides(PinholeOverrides):
    """:class:`PinholeOverrides` plus the image size."""

    width: int | None = bounded(None, ge=1)
    """Image width in px (>= 1); default None = the reader's calibration."""
    height: int | None = bounded(None, ge=1)
    """Image height in px (>= 1); default None = the reader's calibration."""


@dataclass(frozen=True)
class LensOverrides(CameraOverrides):
    """:class:`CameraOverrides` plus the lens distortion."""

    distortion: tuple[float, ...] | None = None
    """OpenCV k1 k2 p1 p2 [k3 ...]; default None = the reader's calibration."""


OVERRIDES = tuple(f.name for f in dataclasses.fields(LensOverrides))
"""Every override field, in record order (fx fy cx cy width height distortion)."""
_REQUIRED = OVERRIDES[:6]  # what a reader without any calibration needs


def apply_overrides(base: Intrinsics | None, overrides: PinholeOverrides, path, hint: str = "") -> Intrinsics:
    """``base`` with every override field of ``overrides`` that is not None (distortion as
    floats), validated by :func:`check_intrinsics`.

    ``base`` None means the reader found no calibration: then fx, fy, cx, cy, width and height
    must all be set, else a DatasetError names the missing ones (and ``hint``). Fields the
    record does not have count as None.
    """
    vals = {}
    for name in OVERRIDES:
        v = getattr(overrides, name, None)
        if v is not None:
            vals[name] = tuple(float(x) for x in v) if name == "distortion" else v
    if base is None:
        missing = [n for n in _REQUIRED if n not in vals]
        if missing:
            raise DatasetError(f"no intrinsics: missing {', '.join(missing)}{hint}"
                               f"{where(path, param='intrinsics')}")
        base = Intrinsics(0, 0, 0, 0, 0, 0)
    return check_intrinsics(dataclasses.replace(base, **vals), path)


def intrinsics_from_K(K: np.ndarray, width: int, height: int, distortion=(), path=None) -> Intrinsics:
    """Intrinsics from a 3x3 (or the top-left of a 4x4) camera matrix."""
    K = np.asarray(K, np.float64)
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      int(width), int(height), tuple(float(d) for d in distortion))


def check_intrinsics(intr: Intrinsics, path) -> Intrinsics:
    """Finite positive focal lengths and image size; principal point inside the image."""
    for name in ("fx", "fy", "cx", "cy"):
        v = getattr(intr, name)
        if not math.isfinite(v):
            raise DatasetError(f"intrinsics {name}={v} is not finite{where(path, param=name)}")
    for name in ("fx", "fy", "width", "height"):
        if getattr(intr, name) <= 0:
            raise DatasetError(f"intrinsics {name}={getattr(intr, name)} must be > 0{where(path, param=name)}")
    if not (0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        raise DatasetError(f"principal point ({intr.cx}, {intr.cy}) is outside the "
                           f"{intr.width}x{intr.height} image{where(path, param='cx/cy')}")
    if intr.distortion and (len(intr.distortion) not in (4, 5, 8)
                            or not all(math.isfinite(d) for d in intr.distortion)):
        raise DatasetError(f"distortion must be 4, 5 or 8 finite numbers (k1 k2 p1 p2 [k3 ...]), "
                           f"got {list(intr.distortion)}{where(path, param='distortion')}")
    return intr
