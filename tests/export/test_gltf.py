"""glTF / GLB splats (KHR_gaussian_splatting): read back with pygltflib, checked by the
Khronos validator and against PlayCanvas splat-transform's .glb of our 3DGS PLY."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gsffkit import export as ex
from gsffkit.export.conventions import SPLAT_TRANSFORM_TO_OURS

pygltflib = pytest.importorskip("pygltflib")

NODE_MODULES = Path(__file__).resolve().parents[2] / ".cache" / "npm" / "node_modules"
KHR = "KHR_gaussian_splatting"
_NP = {5126: np.float32, 5123: np.uint16, 5121: np.uint8}
_NC = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _attributes(gltf) -> dict[str, np.ndarray]:
    """Every attribute of the first primitive as an [N, C] array (normalised ints -> [0, 1])."""
    blob = gltf.binary_blob()
    out = {}
    for name, idx in vars(gltf.meshes[0].primitives[0].attributes).items():
        if idx is None:
            continue
        a = gltf.accessors[idx]
        bv = gltf.bufferViews[a.bufferView]
        nc = _NC[a.type]
        arr = np.frombuffer(blob, _NP[a.componentType], a.count * nc, bv.byteOffset + (a.byteOffset or 0))
        arr = arr.reshape(a.count, nc)
        out[name] = arr / np.iinfo(arr.dtype).max if a.normalized else arr
    return out


def _map(scene):
    g = scene.gmap
    return g.means.numpy(), g.log_scales.numpy(), g.opacity_logits.numpy(), g.colors.numpy()


def test_glb_carries_the_map_exactly(tiny, scene, tmp_path):
    (p,) = ex.export(tiny.run, "glb", tmp_path / "m.glb")
    gltf = pygltflib.GLTF2().load_binary(str(p))
    prim = gltf.meshes[0].primitives[0]
    assert prim.mode == pygltflib.POINTS and gltf.extensionsUsed == [KHR]
    assert prim.extensions[KHR]["kernel"] == "ellipse"
    assert prim.extensions[KHR]["colorSpace"] == "srgb_rec709_display"
    a = _attributes(gltf)
    means, ls, op, col = _map(scene)
    n = len(means)
    np.testing.assert_array_equal(a["POSITION"], (means * [1, -1, -1]).astype(np.float32))
    np.testing.assert_allclose(a[f"{KHR}:SCALE"], np.repeat(np.exp(ls)[:, None], 3, 1), rtol=1e-6)
    np.testing.assert_allclose(a[f"{KHR}:OPACITY"][:, 0], 1 / (1 + np.exp(-op)), rtol=1e-6)
    np.testing.assert_allclose(a[f"{KHR}:SH_DEGREE_0_COEF_0"] * 0.28209479177387814 + 0.5, col, atol=1e-6)
    # identity orientation seen from glTF's frame: 180 degrees about x, xyzw
    np.testing.assert_array_equal(a[f"{KHR}:ROTATION"], np.tile([1, 0, 0, 0], (n, 1)))
    np.testing.assert_allclose(a["COLOR_0"], np.clip(col, 0, 1), atol=1e-7)
    np.testing.assert_array_equal(a["_LABEL"][:, 0], scene.labels)
    feats = np.concatenate([a[f"_FEATURE_{k}"] for k in range(4)], 1)
    np.testing.assert_array_equal(feats[:, :scene.gmap.feature_dim], scene.gmap.features.numpy())
    assert gltf.extras["class_names"] == list(scene.info.class_names)
    acc = gltf.accessors[prim.attributes.POSITION]
    np.testing.assert_allclose(acc.min, a["POSITION"].min(0))
    np.testing.assert_allclose(acc.max, a["POSITION"].max(0))


@pytest.mark.filterwarnings("ignore:Conversion will leave")
def test_gltf_json_plus_bin_equals_the_glb(tiny, tmp_path):
    paths = ex.export(tiny.run, "gltf", tmp_path / "s.gltf")
    assert [q.name for q in paths] == ["s.gltf", "s.bin"]
    doc = json.loads(paths[0].read_text())
    assert doc["buffers"] == [{"byteLength": paths[1].stat().st_size, "uri": "s.bin"}]
    (glb,) = ex.export(tiny.run, "glb", tmp_path / "s.glb")
    ours = pygltflib.GLTF2().load(str(paths[0]))
    ours.convert_buffers(pygltflib.BufferFormat.BINARYBLOB)
    ref = _attributes(pygltflib.GLTF2().load_binary(str(glb)))
    got = _attributes(ours)
    assert sorted(got) == sorted(ref)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k])


def test_plain_run_has_no_label_attributes(tiny, tmp_path):
    (p,) = ex.export(tiny.plain, "glb", tmp_path / "p.glb")
    a = _attributes(pygltflib.GLTF2().load_binary(str(p)))
    assert "_LABEL" not in a and f"{KHR}:SCALE" in a


def _need(tool: str) -> None:
    if shutil.which("node") is None:
        pytest.skip("node is not installed (scripts/setup.sh installs the npm test tools where npm exists)")
    if not (NODE_MODULES / tool).is_dir():
        pytest.skip(f"npm package {tool} is not in .cache/npm (run scripts/setup.sh with npm available)")


VALIDATE_JS = """
const v = require(process.argv[1]); const fs = require('fs'); const path = require('path');
const file = process.argv[2];
v.validateBytes(new Uint8Array(fs.readFileSync(file)), {uri: path.basename(file), maxIssues: 0,
  externalResourceFunction: (u) => Promise.resolve(new Uint8Array(
    fs.readFileSync(path.join(path.dirname(file), decodeURIComponent(u)))))})
  .then((r) => process.stdout.write(JSON.stringify(r.issues)))
  .catch((e) => { process.stderr.write(String(e)); process.exit(1); });
"""


@pytest.mark.parametrize("fmt", ["glb", "gltf"])
def test_khronos_validator_finds_only_the_unknown_extension(tiny, tmp_path, fmt):
    _need("gltf-validator")
    (p, *_) = ex.export(tiny.run, fmt, tmp_path / f"v.{fmt}")
    r = subprocess.run(["node", "-e", VALIDATE_JS, str(NODE_MODULES / "gltf-validator"), str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    issues = json.loads(r.stdout)
    errors = [m for m in issues["messages"] if m["severity"] == 0]
    allowed = [m for m in errors if m["code"] == "MESH_PRIMITIVE_INVALID_ATTRIBUTE"
               and m["pointer"].split("/")[-1].startswith(f"{KHR}:")]
    assert errors == allowed, errors
    assert {m["pointer"].split("/")[-1] for m in allowed} == {f"{KHR}:{k}" for k in
                                                             ("ROTATION", "SCALE", "OPACITY", "SH_DEGREE_0_COEF_0")}
    others = {m["code"] for m in issues["messages"] if m["severity"] in (1, 2)}
    assert others <= {"UNSUPPORTED_EXTENSION"}, issues["messages"]
    assert issues["numWarnings"] == 0


def test_same_splats_as_playcanvas_splat_transform(tiny, tmp_path):
    _need("@playcanvas/splat-transform")
    (ply,) = ex.export(tiny.run, "ply", tmp_path / "m.ply")
    theirs_path = tmp_path / "theirs.glb"
    r = subprocess.run([str(NODE_MODULES / ".bin" / "splat-transform"), str(ply), str(theirs_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and theirs_path.is_file(), r.stdout + r.stderr
    (ours_path,) = ex.export(tiny.run, "glb", tmp_path / "ours.glb")
    theirs = _attributes(pygltflib.GLTF2().load_binary(str(theirs_path)))
    ours = _attributes(pygltflib.GLTF2().load_binary(str(ours_path)))
    assert set(theirs) <= set(ours)
    assert len(theirs["POSITION"]) == len(ours["POSITION"])
    # the PLY order is kept by both; positions differ by the documented axis convention
    np.testing.assert_allclose(ours["POSITION"], theirs["POSITION"] @ SPLAT_TRANSFORM_TO_OURS.T, atol=1e-6)
    for k in ("SCALE", "OPACITY", "SH_DEGREE_0_COEF_0"):
        np.testing.assert_allclose(ours[f"{KHR}:{k}"], theirs[f"{KHR}:{k}"], rtol=1e-5, atol=1e-6, err_msg=k)
    np.testing.assert_allclose(ours["COLOR_0"], theirs["COLOR_0"][:, :3], atol=1 / 255 + 1e-6)
