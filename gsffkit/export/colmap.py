"""The run as a COLMAP sparse model plus its images (``colmap``), for 3DGS trainers (gsplat's
simple_trainer, the INRIA train.py) to start from our poses.

Layout (under the output folder, default ``exports/colmap``)::

    images/frame_<store index>.png    the input colour at the run's resolution, undistorted
    sparse/0/cameras.bin ...          written by pycolmap (cameras, images, points3D, and on
                                      pycolmap >= 3.12 rigs and frames)

One PINHOLE camera (fx, fy, cx, cy at the run's resolution); one image per processed frame
(or every k-th) with ``cam_from_world`` = inverse of our estimated cam_to_world. COLMAP's
camera axes are OpenCV's (x right, y down, z forward), as ours, so poses are copied without
any axis change and the world frame is the run's. points3D: the Gaussian means with their
colour (uint8), empty tracks (no 2D observations: the trainers only read xyz and rgb).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded, check_fields
from gsffkit.errors import ExportError


@dataclass(frozen=True)
class ColmapOptions:
    """``gsffkit export --format colmap -o key=value``."""

    every: int = bounded(1, ge=1)
    """Write every k-th processed frame (ours: all, as the trainers expect dense views)."""
    max_points: int = bounded(0, ge=0)
    """At most this many points3D (evenly strided over the map); 0 = every Gaussian."""

    def __post_init__(self) -> None:
        check_fields(self)


def _cam_from_world(pycolmap, T_cw: np.ndarray):
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.ascontiguousarray(T_cw[:3, :3])),
                            np.ascontiguousarray(T_cw[:3, 3]))


def build_reconstruction(intr, names: list[str], cam_to_world: np.ndarray, points: np.ndarray,
                         colors_u8: np.ndarray):
    """A pycolmap.Reconstruction with one PINHOLE camera, the images at the given poses and
    the points; portable over pycolmap 3.11 .. 4.x (dependencies.md section 2)."""
    import pycolmap

    from gsffkit.geometry import invert_se3

    cam = pycolmap.Camera(camera_id=1, model="PINHOLE", width=int(intr.width), height=int(intr.height),
                          params=[float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy)])
    rec = pycolmap.Reconstruction()
    rec.add_camera(cam)
    rigs = hasattr(pycolmap, "Frame")
    if rigs:
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(cam.sensor_id)
        rec.add_rig(rig)
    for i, (name, T) in enumerate(zip(names, cam_to_world, strict=True), start=1):
        cfw = _cam_from_world(pycolmap, invert_se3(np.asarray(T, np.float64)))
        img = pycolmap.Image(name=name, camera_id=1, image_id=i)
        if rigs:
            fr = pycolmap.Frame(frame_id=i, rig_id=1)
            fr.rig_from_world = cfw
            fr.add_data_id(img.data_id)
            img.frame_id = i
            rec.add_frame(fr)
            rec.add_image(img)
            rec.register_frame(i)
        else:  # pragma: no cover - pycolmap <= 3.11
            img.cam_from_world = cfw
            rec.add_image(img)
            rec.register_image(i)
    for xyz, rgb in zip(np.asarray(points, np.float64), colors_u8, strict=True):
        rec.add_point3D(xyz, pycolmap.Track(), np.asarray(rgb, np.uint8))
    return rec


def export_colmap(run_dir: Path, name: str, opts: ColmapOptions) -> dict[str, bytes]:
    """``colmap``: sparse/0 (pycolmap) + images/ of the processed frames."""
    import cv2

    from gsffkit.export.scene import load_scene

    scene = load_scene(run_dir)
    try:
        intr = scene.intrinsics
        poses = scene.trajectory.cam_to_world
        positions = scene.positions("frames", opts.every)
        files: dict[str, bytes] = {}
        names = []
        for p in positions:
            fr = scene.frame(p)
            rgb = np.clip(np.asarray(fr.rgb, np.float32), 0, 1)
            bgr = cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
            if fr.intrinsics.distortion and any(fr.intrinsics.distortion):
                bgr = cv2.undistort(bgr, fr.intrinsics.K, np.asarray(fr.intrinsics.distortion, np.float64))
            img_name = f"frame_{scene.info.frame_indices[p]:06d}.png"
            ok, buf = cv2.imencode(".png", bgr)
            if not ok:  # pragma: no cover - cv2 failure
                raise ExportError(f"PNG encoding failed (frame={scene.info.frame_indices[p]})")
            files[f"{name}/images/{img_name}"] = buf.tobytes()
            names.append(img_name)
        g = scene.gmap
        idx = np.arange(len(g))
        if opts.max_points and len(idx) > opts.max_points:
            idx = idx[np.linspace(0, len(idx) - 1, opts.max_points).round().astype(np.int64)]
        pts = g.means.numpy()[idx]
        cols = np.round(np.clip(g.colors.numpy()[idx], 0, 1) * 255).astype(np.uint8)
        rec = build_reconstruction(intr, names, poses[positions], pts, cols)
        with tempfile.TemporaryDirectory(prefix="gsffkit-colmap-") as tmp:
            rec.write(tmp)
            for f in sorted(Path(tmp).iterdir()):
                files[f"{name}/sparse/0/{f.name}"] = f.read_bytes()
        return files
    finally:
        scene.close()
