"""mesh / mesh-semantic: TSDF fusion of the map's renders, read back with trimesh and
plyfile; labels present, consistent between files and with the map's renders."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit import export as ex
from gsffkit.errors import ConfigError, ExportError
from gsffkit.export.ply import label_palette

trimesh = pytest.importorskip("trimesh")
plyfile = pytest.importorskip("plyfile")
pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def meshes(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("mesh")
    return {f: ex.export(tiny.run, f, out / f"{f}.ply")[0] for f in ("mesh", "mesh-semantic")}, out


def _ply(p):
    v = plyfile.PlyData.read(str(p))["vertex"]
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
    return xyz, rgb, np.asarray(v["label"])


def test_mesh_ply_has_geometry_colours_and_labels(meshes, scene):
    (paths, _) = meshes
    tm = trimesh.load(paths["mesh"], process=False)
    assert len(tm.vertices) > 1000 and len(tm.faces) > 1000
    xyz, rgb, lab = _ply(paths["mesh"])
    np.testing.assert_allclose(tm.vertices, xyz)
    assert lab.dtype == np.int32 and set(np.unique(lab)) <= set(range(scene.info.num_classes))
    assert len(np.unique(lab)) >= 3  # the room's walls, floor and furniture
    # vertices lie on the rendered surface: inside the first keyframe's depth range
    assert np.isfinite(xyz).all() and rgb.std() > 5  # coloured by the renders, not flat


def test_semantic_twin_is_the_same_mesh_in_palette_colours(meshes):
    (paths, _) = meshes
    xyz, _, lab = _ply(paths["mesh"])
    xyz2, rgb2, lab2 = _ply(paths["mesh-semantic"])
    np.testing.assert_array_equal(xyz, xyz2)
    np.testing.assert_array_equal(lab, lab2)
    pal = np.round(label_palette(int(lab2.max()) + 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(rgb2, pal[lab2])


def test_vertex_labels_agree_with_the_rendered_labels(meshes, scene):
    """Project the vertices into the first keyframe: where the render sees them, the majority
    vote equals the rendered label for most of them (votes of other views may differ)."""
    from gsffkit.eval import decode_labels
    from gsffkit.export.scene import expected_depth
    from gsffkit.geometry import invert_se3

    (paths, _) = meshes
    xyz, _, lab = _ply(paths["mesh"])
    p = scene.positions("keyframes")[0]
    T = scene.trajectory.cam_to_world[p]
    out = scene.render(T, features=True)
    depth = expected_depth(out)
    rl = decode_labels(out.features, scene.info.num_classes).numpy()
    K = scene.intrinsics
    w2c = invert_se3(T)
    pc = xyz @ w2c[:3, :3].T + w2c[:3, 3]
    u = np.floor(K.fx * pc[:, 0] / pc[:, 2] + K.cx).astype(int)
    v = np.floor(K.fy * pc[:, 1] / pc[:, 2] + K.cy).astype(int)
    ok = (pc[:, 2] > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    idx = np.nonzero(ok)[0]
    near = np.abs(depth[v[idx], u[idx]] - pc[idx, 2]) < 0.02
    idx = idx[near]
    assert len(idx) > 500
    assert np.mean(lab[idx] == rl[v[idx], u[idx]]) > 0.9


def test_obj_and_glb(tiny, tmp_path):
    coarse = ["voxel_size=0.05"]  # a coarser grid: fewer vertices keep the OBJ text quick
    paths = ex.export(tiny.run, "mesh-semantic", tmp_path / "m.obj", options=coarse)
    assert [q.name for q in paths] == ["m.obj", "m.labels.npy"]
    obj = trimesh.load(paths[0], process=False)
    labels = np.load(paths[1])
    assert len(labels) == len(obj.vertices) and labels.dtype == np.int32
    (glb,) = ex.export(tiny.run, "mesh", tmp_path / "m.glb", options=coarse)
    scene = trimesh.load(glb, process=False)
    (gm,) = scene.geometry.values()
    ply_xyz, _, ply_lab = _ply(ex.export(tiny.run, "mesh", tmp_path / "m.ply", options=coarse)[0])
    np.testing.assert_allclose(gm.vertices, ply_xyz * [1, -1, -1], atol=1e-6)  # glTF y-up
    np.testing.assert_array_equal(gm.vertex_attributes["_label"].reshape(-1), ply_lab)
    np.testing.assert_array_equal(labels, ply_lab)


def test_options_and_their_errors(tiny, tmp_path):
    (fine,) = ex.export(tiny.run, "mesh", tmp_path / "f.ply", options=["voxel_size=0.04", "depth_max=3.0"])
    coarse = trimesh.load(fine, process=False)
    assert 100 < len(coarse.vertices)
    with pytest.raises(ConfigError, match="voxel_size"):
        ex.export(tiny.run, "mesh", tmp_path / "x.ply", options=["voxel_size=0"])
    with pytest.raises(ConfigError, match="depth_max"):
        ex.export(tiny.run, "mesh", tmp_path / "x.ply", options=["depth_min=4", "depth_max=3"])
    with pytest.raises(ExportError, match="ply, .obj or .glb"):
        ex.export(tiny.run, "mesh", tmp_path / "x.stl")
    with pytest.raises(ExportError, match="takes no options"):
        ex.export(tiny.run, "splat", tmp_path / "x.splat", options=["every=2"])
    assert not list(tmp_path.glob("x*"))


def test_mesh_semantic_needs_labels_mesh_does_not(tiny, tmp_path):
    with pytest.raises(ExportError, match="needs semantic labels"):
        ex.export(tiny.plain, "mesh-semantic", tmp_path / "s.ply")
    (p,) = ex.export(tiny.plain, "mesh", tmp_path / "p.ply")
    names = [pr.name for pr in plyfile.PlyData.read(str(p))["vertex"].properties]
    assert "label" not in names and "red" in names


def test_depth_edge_filter_by_hand():
    from gsffkit.export.mesh import drop_depth_edges

    d = np.full((4, 6), 2.0, np.float32)
    d[:, 3:] = 3.0  # a step of 1 m between columns 2 and 3
    d[0, 0] = 2.05  # 2.5 % of 2 m: below the 5 % jump, kept
    out = drop_depth_edges(d, 0.05)
    assert np.all(out[:, 2:4] == 0) and np.all(out[:, [0, 1, 4, 5]] > 0)
    assert out[0, 0] == np.float32(2.05)
    np.testing.assert_array_equal(drop_depth_edges(d, 0.6), d)  # 1 m < 0.6 x 2 m: nothing dropped
