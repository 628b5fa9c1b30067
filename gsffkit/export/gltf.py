"""The map as Gaussian splats in glTF 2.0 with ``KHR_gaussian_splatting`` (``gltf`` / ``glb``).

One mesh with one primitive, mode POINTS (0), one vertex per Gaussian, float32 attributes:

- ``POSITION`` (VEC3): the mean in glTF's frame (y up, right-handed, metres; converted from
  our OpenCV-axes world by :mod:`gsffkit.export.conventions`: (x, y, z) -> (x, -y, -z));
- ``KHR_gaussian_splatting:ROTATION`` (VEC4, unit quaternion x, y, z, w; our Gaussians are
  isotropic, so this is the frame rotation applied to the identity);
- ``KHR_gaussian_splatting:SCALE`` (VEC3, linear standard deviations: exp(log_scale) x 3);
- ``KHR_gaussian_splatting:OPACITY`` (SCALAR, sigmoid(opacity_logit), in [0, 1]);
- ``KHR_gaussian_splatting:SH_DEGREE_0_COEF_0`` (VEC3, the DC coefficients, colour =
  0.5 + C0 * coef, C0 = 0.28209479177387814, the same numbers as the PLY's ``f_dc_*``);
- ``COLOR_0`` (VEC3, rgb clipped to [0, 1]): the fallback, so plain viewers show a point cloud;
- with labels: ``_LABEL`` (SCALAR float, the decoded class id, exact below 2^24; a float
  because vertex attributes must be 4-byte aligned and glTF has no 32-bit integer attribute
  type) and, with features,
  ``_FEATURE_0``, ``_FEATURE_1``, ... (VEC4 each, channels 4k .. 4k+3, zero-padded):
  application-specific attributes, underscore-prefixed as glTF 2.0 section 3.7.2.1 asks.

The primitive's extension object is ``{"kernel": "ellipse", "colorSpace":
"srgb_rec709_display", "projection": "perspective", "sortingMethod": "cameraDistance"}``
(3-sigma ellipse, the colours are the input images' display sRGB). ``extras`` carries the
class names. ``glb`` is one binary file; ``gltf`` is JSON plus a ``<stem>.bin`` buffer.
Written with pygltflib.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.export.conventions import points_to_gltf, rotations_to_gltf
from gsffkit.export.ply import rgb_to_sh_dc

EXTENSION = "KHR_gaussian_splatting"
EXTENSION_OBJECT = {"kernel": "ellipse", "colorSpace": "srgb_rec709_display", "projection": "perspective",
                    "sortingMethod": "cameraDistance"}
ROTATION = f"{EXTENSION}:ROTATION"
SCALE = f"{EXTENSION}:SCALE"
OPACITY = f"{EXTENSION}:OPACITY"
SH0 = f"{EXTENSION}:SH_DEGREE_0_COEF_0"

_FLOAT = 5126
_ARRAY_BUFFER = 34962
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}


@dataclass(frozen=True)
class SplatArrays:
    """Per-Gaussian values in glTF's frame and units, what the file carries."""

    positions: np.ndarray  # [N, 3] float32
    rotations: np.ndarray  # [N, 4] xyzw
    scales: np.ndarray  # [N, 3] linear
    opacities: np.ndarray  # [N] in [0, 1]
    sh0: np.ndarray  # [N, 3]
    colors: np.ndarray  # [N, 3] in [0, 1]
    labels: np.ndarray | None = None  # [N] float32 class ids
    features: np.ndarray | None = None  # [N, F] float32


def splat_arrays(means, log_scales, opacity_logits, colors, *, labels=None, features=None) -> SplatArrays:
    """Convert map tensors (numpy, our frame) to the glTF values."""
    means = np.asarray(means, np.float64).reshape(-1, 3)
    n = len(means)
    ls = np.asarray(log_scales, np.float64).reshape(n, -1)
    scales = np.exp(np.broadcast_to(ls, (n, 3)) if ls.shape[1] == 1 else ls)
    rgb = np.asarray(colors, np.float64).reshape(n, 3)
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return SplatArrays(
        positions=points_to_gltf(means).astype(np.float32),
        rotations=rotations_to_gltf(ident).astype(np.float32),
        scales=scales.astype(np.float32),
        opacities=(1.0 / (1.0 + np.exp(-np.asarray(opacity_logits, np.float64).reshape(n)))).astype(np.float32),
        sh0=rgb_to_sh_dc(rgb).astype(np.float32),
        colors=np.clip(rgb, 0.0, 1.0).astype(np.float32),
        labels=None if labels is None else np.asarray(labels).reshape(n).astype(np.float32),
        features=None if features is None else np.asarray(features, np.float32).reshape(n, -1),
    )


def build_gltf(s: SplatArrays, *, class_names: tuple[str, ...] = ()):
    """A pygltflib.GLTF2 holding the splats, its binary blob set."""
    import pygltflib as g

    blob = bytearray()
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="gsffkit"), extensionsUsed=[EXTENSION])
    attrs = g.Attributes()

    def add(semantic: str, arr: np.ndarray, component: int, with_bounds: bool = False) -> None:
        arr = np.ascontiguousarray(arr)
        ncomp = 1 if arr.ndim == 1 else arr.shape[1]
        while len(blob) % 4:
            blob.append(0)
        view = g.BufferView(buffer=0, byteOffset=len(blob), byteLength=arr.nbytes, target=_ARRAY_BUFFER)
        blob.extend(arr.tobytes())
        gltf.bufferViews.append(view)
        acc = g.Accessor(bufferView=len(gltf.bufferViews) - 1, componentType=component, count=len(arr),
                         type=_TYPES[ncomp])
        if with_bounds and len(arr):
            acc.min = [float(v) for v in np.atleast_1d(arr.min(0))]
            acc.max = [float(v) for v in np.atleast_1d(arr.max(0))]
        gltf.accessors.append(acc)
        setattr(attrs, semantic, len(gltf.accessors) - 1)

    add("POSITION", s.positions, _FLOAT, with_bounds=True)
    add(ROTATION, s.rotations, _FLOAT)
    add(SCALE, s.scales, _FLOAT)
    add(OPACITY, s.opacities, _FLOAT)
    add(SH0, s.sh0, _FLOAT)
    add("COLOR_0", s.colors, _FLOAT)
    if s.labels is not None:
        add("_LABEL", s.labels, _FLOAT)
    if s.features is not None and s.features.shape[1]:
        f = s.features
        pad = -f.shape[1] % 4
        f = np.concatenate([f, np.zeros((len(f), pad), np.float32)], 1) if pad else f
        for k in range(f.shape[1] // 4):
            add(f"_FEATURE_{k}", f[:, 4 * k:4 * k + 4], _FLOAT)
    prim = g.Primitive(attributes=attrs, mode=g.POINTS, extensions={EXTENSION: dict(EXTENSION_OBJECT)})
    gltf.meshes.append(g.Mesh(name="gaussians", primitives=[prim]))
    gltf.nodes.append(g.Node(name="map", mesh=0))
    gltf.scenes.append(g.Scene(nodes=[0]))
    gltf.scene = 0
    extras = {"generator": "gsffkit", "frame": "glTF y-up; from gsffkit world (x, y, z) -> (x, -y, -z)"}
    if class_names:
        extras["class_names"] = list(class_names)
    if s.features is not None:
        extras["feature_dim"] = int(s.features.shape[1])
    gltf.extras = extras
    gltf.buffers.append(g.Buffer(byteLength=len(blob)))
    gltf.set_binary_blob(bytes(blob))
    return gltf


def glb_bytes(gltf) -> bytes:
    return b"".join(gltf.save_to_bytes())


def gltf_files(gltf, name: str) -> dict[str, bytes]:
    """``name`` (JSON) and ``<stem>.bin`` (the buffer, referenced by a relative uri)."""
    stem = name[:-5] if name.endswith(".gltf") else name
    bin_name = f"{Path(stem).name}.bin"
    blob = gltf.binary_blob()
    doc = json.loads(gltf.gltf_to_json())
    doc["buffers"] = [{"byteLength": len(blob), "uri": bin_name}]
    return {name: json.dumps(doc, separators=(",", ":")).encode("utf-8"), bin_name: bytes(blob)}


def _arrays(run_dir: Path) -> tuple[SplatArrays, tuple[str, ...]]:
    from gsffkit.export.scene import load_scene

    sc = load_scene(run_dir)
    g = sc.gmap
    labels = sc.labels if sc.has_labels else None
    feats = g.features.float().numpy() if g.feature_dim else None
    return (splat_arrays(g.means.numpy(), g.log_scales.numpy(), g.opacity_logits.numpy(), g.colors.numpy(),
                         labels=labels, features=feats),
            sc.info.class_names if sc.has_labels else ())


def export_glb(run_dir: Path, name: str) -> bytes:
    """``glb``: KHR_gaussian_splatting splats in one binary glTF."""
    arrays, names = _arrays(run_dir)
    return glb_bytes(build_gltf(arrays, class_names=names))


def export_gltf(run_dir: Path, name: str) -> dict[str, bytes]:
    """``gltf``: KHR_gaussian_splatting splats as .gltf JSON + .bin buffer."""
    arrays, names = _arrays(run_dir)
    return gltf_files(build_gltf(arrays, class_names=names), name)
