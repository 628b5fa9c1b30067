"""A triangle mesh of the map by TSDF fusion of its own renders (``mesh`` / ``mesh-semantic``).

At every keyframe pose (or every k-th processed frame) the map is rendered at the run's
resolution; the alpha-normalised depth (pixels with alpha >= ``alpha_min`` inside
[``depth_min``, ``depth_max``]) and the rendered colour are integrated into an Open3D tensor
``VoxelBlockGrid`` (the legacy ScalableTSDFVolume returns empty meshes in the 0.20 wheel)
and marching cubes extracts the surface. Each vertex gets a label by majority vote of the
rendered argmax labels (eq. 12 decoding of the rendered feature map) over the views that
see it: projected inside the image with its depth within one truncation distance of the
rendered depth; a vertex no view sees is void (0).

``mesh``: vertex colours from the fused rendered colour, plus the ``label`` attribute when the
run has labels. ``mesh-semantic``: the same mesh coloured by the label palette
(:func:`gsffkit.export.ply.label_palette`), with ``label``; it needs labels.

The file type follows the output name: ``.ply`` (default; ``property int label`` per
vertex), ``.obj`` (vertex colours on ``v`` lines; labels in a ``<stem>.labels.npy``
sidecar) or ``.glb`` (``_label`` float attribute). PLY and OBJ keep our world frame (OpenCV
axes, metres); GLB is converted to glTF's y-up frame ((x, y, z) -> (x, -y, -z), see
:mod:`gsffkit.export.conventions`). Written with trimesh.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.config import bounded, check_fields
from gsffkit.errors import ConfigError, ExportError, where
from gsffkit.geometry import project_to_pixels

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MeshOptions:
    """TSDF fusion settings (``gsffkit export --format mesh -o key=value``)."""

    voxel_size: float = bounded(0.02, gt=0)
    """Voxel edge in metres (ours: 2 cm keeps 1 cm-scale detail of the synthetic room at 320x240)."""
    trunc_voxels: float = bounded(4.0, gt=0)
    """Truncation distance in voxels (Open3D's VoxelBlockGrid examples use 4-8)."""
    depth_min: float = bounded(0.1, ge=0)
    """Rendered depth below this (metres) is not fused (ours; the renderer's near plane is 0.01)."""
    depth_max: float = bounded(6.0, gt=0)
    """Rendered depth beyond this (metres) is not fused (ours: indoor rooms; Open3D's default is 3)."""
    alpha_min: float = bounded(0.5, gt=0, le=1)
    """Pixels whose rendered alpha is below this carry no depth (ours, the eval's valid-depth rule)."""
    edge_jump: float = bounded(0.05, ge=0)
    """Pixels whose depth differs from a 4-neighbour's by more than this fraction of their own
    are not fused: there the render blends two surfaces (ours; 0 turns the filter off)."""
    weight_threshold: float = bounded(0.5, ge=0)
    """Marching cubes keeps voxels whose fused weight exceeds this (ours: 0.5 keeps voxels seen
    once; Open3D's default 3.0 empties meshes of fewer than 4 views)."""
    views: str = "keyframes"
    """keyframes | frames (every ``every``-th processed frame)."""
    every: int = bounded(1, ge=1)
    """Stride over processed frames when views = frames."""
    block_count: int = bounded(10000, ge=64)
    """Voxel blocks (8^3 voxels each) reserved up front; the grid grows past it when needed,
    at a cost (ours: 10000 allocates in 0.2 s; Open3D's examples reserve 40000 16^3 blocks, 3 GB)."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.views not in ("keyframes", "frames"):
            raise ConfigError(f"views must be keyframes or frames, got {self.views!r} (param=views)")
        if self.depth_max <= self.depth_min:
            raise ConfigError(f"depth_max {self.depth_max} must exceed depth_min {self.depth_min} (param=depth_max)")


@dataclass(frozen=True)
class LabelledMesh:
    """The fused mesh in our world frame."""

    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    colors: np.ndarray  # [V, 3] float32 in [0, 1], fused rendered colour
    labels: np.ndarray | None  # [V] int32, None without semantics
    views: int  # how many renders were fused


def fuse_mesh(scene, opts: MeshOptions = MeshOptions(), *, with_labels: bool = True) -> LabelledMesh:
    """TSDF-fuse renders of ``scene`` (:class:`gsffkit.export.scene.RunScene`)."""
    import open3d as o3d
    import open3d.core as o3c

    from gsffkit.eval import decode_labels
    from gsffkit.export.scene import expected_depth
    from gsffkit.geometry import invert_se3

    intr = scene.intrinsics
    K = o3c.Tensor(intr.K, o3c.float64)
    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=float(opts.voxel_size), block_resolution=8,
        block_count=int(opts.block_count), device=dev)
    label_views = []
    with_labels = with_labels and scene.has_labels
    poses = scene.trajectory.cam_to_world
    positions = scene.positions(opts.views, opts.every)
    for p in positions:
        out = scene.render(poses[p], intr, features=with_labels)
        depth = expected_depth(out, opts.alpha_min)
        depth = np.where((depth >= opts.depth_min) & (depth <= opts.depth_max), depth, 0.0).astype(np.float32)
        if opts.edge_jump > 0:
            depth = drop_depth_edges(depth, opts.edge_jump)
        rgb = np.clip(out.rgb.numpy(), 0, 1).astype(np.float32)
        w2c = invert_se3(poses[p])
        ext = o3c.Tensor(w2c, o3c.float64)
        d_img, c_img = o3d.t.geometry.Image(o3c.Tensor(depth)), o3d.t.geometry.Image(o3c.Tensor(rgb))
        try:
            coords = vbg.compute_unique_block_coordinates(d_img, K, ext, 1.0, float(opts.depth_max),
                                                          float(opts.trunc_voxels))
            vbg.integrate(coords, d_img, c_img, K, K, ext, 1.0, float(opts.depth_max), float(opts.trunc_voxels))
        except RuntimeError as exc:  # the hash map is full
            raise ExportError(f"TSDF fusion failed ({str(exc).splitlines()[0]}); raise block_count or voxel_size"
                              + where(frame=int(scene.info.frame_indices[p]), param="block_count")) from None
        if with_labels:
            lab = decode_labels(out.features, scene.info.num_classes).numpy().astype(np.int32)
            label_views.append((w2c, depth, lab))
    m = vbg.extract_triangle_mesh(weight_threshold=float(opts.weight_threshold))
    verts = m.vertex.positions.numpy().astype(np.float64)
    faces = m.triangle.indices.numpy().astype(np.int64) if "indices" in m.triangle else np.zeros((0, 3), np.int64)
    colors = (m.vertex.colors.numpy().astype(np.float32) if "colors" in m.vertex
              else np.zeros((len(verts), 3), np.float32))
    verts, faces, colors = _canonical_order(verts, faces, colors)
    if len(faces) == 0:
        raise ExportError(f"TSDF fusion of {len(positions)} render(s) gave an empty mesh; check depth_min/"
                          f"depth_max and voxel_size" + where(path=scene.run_dir, param="voxel_size"))
    labels = None
    if with_labels:
        labels = vote_labels(verts, label_views, intr, scene.info.num_classes,
                             opts.trunc_voxels * opts.voxel_size)
    log.info("mesh: %d vertices, %d faces from %d renders", len(verts), len(faces), len(positions))
    return LabelledMesh(verts, faces, np.clip(colors, 0, 1), labels, len(positions))


def drop_depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """``depth`` with 0 where a 4-neighbour (valid or not) differs by more than ``jump * depth``."""
    d = depth.astype(np.float64)
    pad = np.pad(d, 1, mode="edge")
    bad = np.zeros(d.shape, bool)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + d.shape[0], dx:dx + d.shape[1]]
        bad |= np.abs(nb - d) > jump * d
    return np.where(bad, 0.0, depth).astype(np.float32)


def _canonical_order(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray):
    """Vertices sorted by (x, y, z) and faces by their vertex ids: marching cubes runs
    multi-threaded and emits them in varying order; sorting makes the file reproducible."""
    order = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[faces]
    faces = faces[np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))] if len(faces) else faces
    return verts[order], faces, colors[order]


def vote_labels(verts: np.ndarray, views, intr, num_classes: int, max_gap: float) -> np.ndarray:
    """[V] majority label over ``views`` = [(world_to_cam, depth [H, W], labels [H, W])]: a
    view votes where the vertex projects inside the image, in front of the camera, within
    ``max_gap`` of the view's depth there. Ties go to the smaller id; no vote: 0."""
    votes = np.zeros((len(verts), num_classes), np.int64)
    for w2c, depth, lab in views:
        idx, u, v, z = project_to_pixels(verts, w2c, intr, 1e-6)
        d = depth[v, u]
        keep = (d > 0) & (np.abs(d - z) <= max_gap)
        np.add.at(votes, (idx[keep], lab[v[keep], u[keep]]), 1)
    out = votes.argmax(1).astype(np.int32)
    out[votes.sum(1) == 0] = 0
    return out


def mesh_files(mesh: LabelledMesh, name: str, *, palette: bool = False) -> dict[str, bytes]:
    """Encode with trimesh by the extension of ``name`` (.ply / .obj / .glb)."""
    import trimesh

    from gsffkit.export.conventions import points_to_gltf
    from gsffkit.export.ply import label_palette, npy_bytes

    ext = Path(name).suffix.lower()
    if ext not in (".ply", ".obj", ".glb"):
        raise ExportError(f"mesh output must end in .ply, .obj or .glb, got '{name}' (param=--out)")
    if palette:
        if mesh.labels is None:
            raise ExportError("palette colours need labels (param=--format)")
        rgb = label_palette(int(mesh.labels.max()) + 1)[mesh.labels]
    else:
        rgb = mesh.colors
    rgba = np.concatenate([np.round(np.clip(rgb, 0, 1) * 255), np.full((len(rgb), 1), 255)], 1).astype(np.uint8)
    verts = points_to_gltf(mesh.vertices) if ext == ".glb" else mesh.vertices
    tm = trimesh.Trimesh(vertices=verts, faces=mesh.faces, vertex_colors=rgba, process=False)
    files: dict[str, bytes] = {}
    if mesh.labels is not None:
        if ext == ".obj":
            files[f"{Path(name).stem}.labels.npy"] = npy_bytes(mesh.labels.astype(np.int32))
        else:
            tm.vertex_attributes["label"] = mesh.labels.astype(np.int32)
    data = tm.export(file_type=ext[1:])
    files = {name: data.encode("utf-8") if isinstance(data, str) else bytes(data), **files}
    return files


def export_mesh(run_dir: Path, name: str, opts: MeshOptions) -> dict[str, bytes]:
    """``mesh``: TSDF mesh of the map's renders, rendered colours (+ ``label`` with semantics)."""
    from gsffkit.export.scene import load_scene

    scene = load_scene(run_dir)
    try:
        return mesh_files(fuse_mesh(scene, opts), name)
    finally:
        scene.close()


def export_mesh_semantic(run_dir: Path, name: str, opts: MeshOptions) -> dict[str, bytes]:
    """``mesh-semantic``: the same mesh coloured by the label palette, with ``label``."""
    from gsffkit.export.scene import load_scene

    scene = load_scene(run_dir, need_labels="mesh-semantic")
    try:
        return mesh_files(fuse_mesh(scene, opts), name, palette=True)
    finally:
        scene.close()
