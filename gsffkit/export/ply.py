"""The standard 3DGS PLY (INRIA layout, anchors.md 6.1) and a semantic variant, plus a reader.

Standard (``ply``): binary little-endian, one ``vertex`` element, all float32, in the order
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``:
SH degree 0 (no ``f_rest_*``), ``f_dc = (rgb - 0.5) / C0``, ``opacity`` = logit, ``scale_*`` =
the isotropic log-scale tiled to 3, ``rot`` = identity (w, x, y, z) = (1, 0, 0, 0), normals 0.
This is what SplaTAM's ``export_ply.py`` writes; SuperSplat and antimatter15/splat read it.

Semantic (``ply-semantic``): the same properties first, in the same order (so any 3DGS viewer
still loads it), with ``f_dc`` taken from a fixed label palette so a plain viewer shows the
classes, followed by ``int label`` and ``float f_feat_0 .. f_feat_{F-1}``. The true colours are
not lost: they are in the standard export. Sidecars ``<name>.features.npy`` (float32 [N, F])
and ``<name>.labels.npy`` (int32 [N]) carry the same data for tools that ignore extra
properties.

Written with numpy structured arrays (no dependency).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.errors import ExportError

SH_C0 = 0.28209479177387814

STANDARD_PROPERTIES = (
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)

_PLY_TO_NUMPY = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}
_NUMPY_TO_PLY = {"<f4": "float", "<i4": "int", "<u2": "ushort", "<u1": "uchar", "|u1": "uchar"}

# A fixed palette (void black, then 20 well-separated colours; further ids by golden-ratio hue).
_BASE_PALETTE = np.array([
    [0, 0, 0], [174, 199, 232], [152, 223, 138], [31, 119, 180], [255, 187, 120], [188, 189, 34],
    [140, 86, 75], [255, 152, 150], [214, 39, 40], [197, 176, 213], [148, 103, 189],
    [196, 156, 148], [23, 190, 207], [247, 182, 210], [219, 219, 141], [255, 127, 14],
    [158, 218, 229], [44, 160, 44], [112, 128, 144], [227, 119, 194], [82, 84, 163],
], dtype=np.float64) / 255.0


def label_palette(num_labels: int) -> np.ndarray:
    """[num_labels, 3] RGB in [0, 1]; id 0 (void) is black. The same id always gets the same colour."""
    if num_labels <= len(_BASE_PALETTE):
        return _BASE_PALETTE[:num_labels].copy()
    import colorsys

    extra = [colorsys.hsv_to_rgb((i * 0.6180339887498949) % 1.0, 0.65, 0.9)
             for i in range(len(_BASE_PALETTE), num_labels)]
    return np.concatenate([_BASE_PALETTE, np.array(extra)], 0)


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    return (np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0


def sh_dc_to_rgb(f_dc: np.ndarray) -> np.ndarray:
    return np.asarray(f_dc, dtype=np.float64) * SH_C0 + 0.5


def _header(n: int, props: list[tuple[str, str]]) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment written by gsffkit (3DGS INRIA layout, SH degree 0)",
             f"element vertex {n}"]
    lines += [f"property {t} {name}" for name, t in props]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def gaussians_ply_bytes(means, log_scales, opacity_logits, colors, *, labels=None, features=None,
                        palette_colors: bool = False) -> bytes:
    """Encode Gaussians as a 3DGS PLY.

    Args:
        means [N, 3], log_scales [N] (or [N, 1], isotropic), opacity_logits [N], colors [N, 3] RGB.
        labels: optional [N] int class ids -> ``int label`` property.
        features: optional [N, F] -> ``float f_feat_*`` properties.
        palette_colors: write f_dc from :func:`label_palette` of ``labels`` instead of ``colors``.
    """
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    n = len(means)
    log_scales = np.asarray(log_scales, dtype=np.float64).reshape(-1)
    opacity = np.asarray(opacity_logits, dtype=np.float64).reshape(-1)
    colors = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
    for name, arr in (("log_scales", log_scales), ("opacity_logits", opacity), ("colors", colors)):
        if len(arr) != n:
            raise ExportError(f"{name} has {len(arr)} rows for {n} Gaussians (param={name})")
    props: list[tuple[str, str]] = [(p, "float") for p in STANDARD_PROPERTIES]
    dt = [(p, "<f4") for p in STANDARD_PROPERTIES]
    if labels is not None:
        labels = np.asarray(labels).reshape(-1)
        if len(labels) != n:
            raise ExportError(f"labels has {len(labels)} rows for {n} Gaussians (param=labels)")
        props.append(("label", "int"))
        dt.append(("label", "<i4"))
    if features is not None:
        features = np.asarray(features, dtype=np.float32).reshape(n, -1)
        props += [(f"f_feat_{i}", "float") for i in range(features.shape[1])]
        dt += [(f"f_feat_{i}", "<f4") for i in range(features.shape[1])]
    rec = np.zeros(n, dtype=np.dtype(dt))
    rec["x"], rec["y"], rec["z"] = means[:, 0], means[:, 1], means[:, 2]
    if palette_colors:
        if labels is None:
            raise ExportError("palette colours need labels (param=labels)")
        pal = label_palette(int(labels.max()) + 1 if n else 1)
        rgb = pal[np.clip(labels, 0, None)]
    else:
        rgb = colors
    dc = rgb_to_sh_dc(rgb)
    for k in range(3):
        rec[f"f_dc_{k}"] = dc[:, k]
        rec[f"scale_{k}"] = log_scales
    rec["opacity"] = opacity
    rec["rot_0"] = 1.0
    if labels is not None:
        rec["label"] = labels.astype(np.int32)
    if features is not None:
        for i in range(features.shape[1]):
            rec[f"f_feat_{i}"] = features[:, i]
    return _header(n, props) + rec.tobytes()


@dataclass(frozen=True)
class PlyGaussians:
    """What :func:`read_ply_gaussians` returns (float32 arrays as stored)."""

    properties: tuple[str, ...]
    means: np.ndarray  # [N, 3]
    normals: np.ndarray  # [N, 3]
    f_dc: np.ndarray  # [N, 3]
    opacity: np.ndarray  # [N] logit
    scales: np.ndarray  # [N, 3] log
    rotations: np.ndarray  # [N, 4] wxyz, as stored
    labels: np.ndarray | None  # [N] int
    features: np.ndarray | None  # [N, F]
    raw: np.ndarray  # the structured vertex array

    def __len__(self) -> int:
        return len(self.means)

    @property
    def colors(self) -> np.ndarray:
        """RGB from f_dc (0.5 + C0 f_dc)."""
        return sh_dc_to_rgb(self.f_dc)


def parse_ply_header(data: bytes, source: str = "<bytes>") -> tuple[int, list[tuple[str, str]], int]:
    """(vertex count, [(name, ply type)], byte offset of the body) for a binary LE PLY with a
    single vertex element."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ExportError(f"not a PLY file (missing 'ply' / 'end_header') (path={source})")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    n, props, element = None, [], None
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            if parts[1:2] != ["binary_little_endian"]:
                raise ExportError(f"only binary_little_endian PLY is read, got '{' '.join(parts[1:])}' (path={source})")
        elif parts[0] == "element":
            element = parts[1]
            if element != "vertex":
                raise ExportError(f"unexpected PLY element '{element}' (only 'vertex') (path={source})")
            n = int(parts[2])
        elif parts[0] == "property":
            if parts[1] == "list" or parts[1] not in _PLY_TO_NUMPY:
                raise ExportError(f"unsupported PLY property type '{parts[1]}' (path={source}, param={parts[-1]})")
            props.append((parts[2], parts[1]))
    if n is None:
        raise ExportError(f"PLY has no vertex element (path={source})")
    return n, props, end + len(b"end_header\n")


def read_ply_gaussians(src: str | Path | bytes) -> PlyGaussians:
    """Read a 3DGS PLY written by gsffkit or any INRIA-layout writer (SH degree 0 or more; only
    the DC term is returned)."""
    source = "<bytes>"
    if isinstance(src, (str, Path)):
        source = str(src)
        try:
            data = Path(src).read_bytes()
        except OSError as exc:
            raise ExportError(f"cannot read PLY: {exc.strerror} (path={src})") from None
    else:
        data = bytes(src)
    n, props, off = parse_ply_header(data, source)
    dt = np.dtype([(name, _PLY_TO_NUMPY[t]) for name, t in props])
    if len(data) - off < n * dt.itemsize:
        raise ExportError(f"PLY body is truncated: {len(data) - off} bytes for {n} vertices of"
                          f" {dt.itemsize} bytes (path={source})")
    rec = np.frombuffer(data, dtype=dt, count=n, offset=off)
    names = [p for p, _ in props]
    missing = [p for p in STANDARD_PROPERTIES if p not in names and not p.startswith("n")]
    if missing:
        raise ExportError(f"PLY lacks 3DGS properties {missing} (path={source})")

    def cols(keys):
        return np.stack([rec[k] for k in keys], 1) if keys else np.zeros((n, 0), np.float32)

    normals = cols(["nx", "ny", "nz"]) if "nx" in names else np.zeros((n, 3), np.float32)
    feat_keys = sorted((p for p in names if p.startswith("f_feat_")), key=lambda p: int(p.rsplit("_", 1)[1]))
    return PlyGaussians(
        properties=tuple(names), means=cols(["x", "y", "z"]), normals=normals,
        f_dc=cols(["f_dc_0", "f_dc_1", "f_dc_2"]), opacity=np.array(rec["opacity"]),
        scales=cols(["scale_0", "scale_1", "scale_2"]), rotations=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        labels=np.array(rec["label"]) if "label" in names else None,
        features=cols(feat_keys) if feat_keys else None, raw=rec,
    )


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


# --------------------------------------------------------------------------- registry glue

def _load(run_dir: Path):
    from gsffkit.engine.checkpoint import load_map
    from gsffkit.runinfo import RunPaths, read_run_info

    paths = RunPaths(Path(run_dir))
    if not paths.map.is_file():
        raise ExportError(f"run has no map checkpoint (path={paths.map})")
    return read_run_info(run_dir), load_map(paths.checkpoint, device="cpu")


def export_ply(run_dir: Path, name: str) -> bytes:
    """``ply`` format: the final map as a standard 3DGS PLY."""
    _, gmap = _load(run_dir)
    return gaussians_ply_bytes(gmap.means.numpy(), gmap.log_scales.numpy(), gmap.opacity_logits.numpy(),
                               gmap.colors.numpy())


def export_ply_semantic(run_dir: Path, name: str) -> dict[str, bytes]:
    """``ply-semantic``: palette-coloured 3DGS PLY with ``label`` and ``f_feat_*``, plus the
    ``.features.npy`` and ``.labels.npy`` sidecars."""
    from gsffkit.eval import decode_labels

    info, gmap = _load(run_dir)
    if info.num_classes <= 0 or gmap.feature_dim == 0:
        raise ExportError(f"run has no semantic labels (num_classes {info.num_classes}, feature_dim "
                          f"{gmap.feature_dim}); use --format ply (path={run_dir})")
    feats = gmap.features.float().numpy()
    labels = decode_labels(gmap.features, info.num_classes).numpy().astype(np.int32)
    stem = name[:-4] if name.endswith(".ply") else name
    ply = gaussians_ply_bytes(gmap.means.numpy(), gmap.log_scales.numpy(), gmap.opacity_logits.numpy(),
                              gmap.colors.numpy(), labels=labels, features=feats, palette_colors=True)
    return {name: ply, f"{stem}.features.npy": npy_bytes(feats.astype(np.float32)),
            f"{stem}.labels.npy": npy_bytes(labels)}
