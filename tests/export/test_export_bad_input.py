"""Bad input for every issue-16 format, through the CLI: a run with no map, a damaged
checkpoint, an unfinished run, a format that needs labels on a run without them, a bad
option. Each is one ``error:`` line, exit code 2, and nothing in exports/."""

from __future__ import annotations

import shutil

import pytest

from tests.helpers.cli_runner import invoke

FORMATS = ("glb", "gltf", "splat", "mesh", "mesh-semantic", "colmap", "exr", "mcap")


def _copy(tiny, run_id: str):
    dst = tiny.run.parent / run_id
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(tiny.run, dst)
    return dst


def _one_line_exit_2(r, *needles):
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in r.output, r.output
    for s in needles:
        assert s in lines[0], lines[0]
    return lines[0]


def _export(tiny, run_id, fmt, *extra):
    return invoke(tiny.ws.root, tiny.ws.root, "export", run_id, "--format", fmt, *extra)


@pytest.mark.parametrize("fmt", FORMATS)
def test_run_without_a_map(tiny, fmt):
    run = _copy(tiny, f"nomap-{fmt}")
    (run / "checkpoint" / "map.safetensors").unlink()
    _one_line_exit_2(_export(tiny, run.name, fmt), "no map checkpoint", "map.safetensors")
    assert not (run / "exports").exists()


@pytest.mark.parametrize("fmt", FORMATS)
def test_damaged_checkpoint(tiny, fmt):
    run = _copy(tiny, f"flip-{fmt}")
    p = run / "checkpoint" / "map.safetensors"
    data = bytearray(p.read_bytes())
    data[-8] ^= 0x40
    p.write_bytes(bytes(data))
    _one_line_exit_2(_export(tiny, run.name, fmt), "damaged", "map.safetensors")
    assert not (run / "exports").exists()


@pytest.mark.parametrize("fmt", ["mesh-semantic", "ply-semantic"])
def test_labels_needed_on_a_run_without_them(tiny, fmt):
    _one_line_exit_2(_export(tiny, "plain", fmt), "semantic labels")
    assert not (tiny.plain / "exports").exists()


def test_unfinished_run(tiny):
    partial = tiny.run.parent / ".cut.partial"
    partial.mkdir(exist_ok=True)
    shutil.copytree(tiny.run / "checkpoint", partial / "checkpoint", dirs_exist_ok=True)
    (partial / "options.json").write_text("{}")
    try:
        for spec in ("cut", str(partial)):
            _one_line_exit_2(_export(tiny, spec, "glb"), "did not finish", "--resume --run-id cut")
        assert not (partial / "exports").exists()
    finally:
        shutil.rmtree(partial)


def test_bad_option_and_format_without_options(tiny):
    run = _copy(tiny, "opts")
    _one_line_exit_2(_export(tiny, "opts", "mesh", "-o", "voxel_size=-1"), "voxel_size")
    _one_line_exit_2(_export(tiny, "opts", "mesh", "-o", "no_such=1"), "no_such")
    _one_line_exit_2(_export(tiny, "opts", "glb", "-o", "every=2"), "takes no options")
    assert not (run / "exports").exists()


def test_list_shows_every_format_with_its_frame(tiny):
    r = invoke(tiny.ws.root, tiny.ws.root, "export", "--list")
    assert r.exit_code == 0, r.output
    rows = {ln.split()[0]: ln for ln in r.output.splitlines() if ln.strip()}
    assert set(FORMATS) <= set(rows)
    for fmt in ("glb", "gltf"):
        assert "y-up" in rows[fmt]
    for fmt in ("splat", "mesh", "colmap", "exr", "mcap", "ply", "trajectory-tum", "trajectory-kitti"):
        assert "OpenCV" in rows[fmt], rows[fmt]
    assert "frame as" in rows["ply-semantic"] and "frames as" in rows["mesh-semantic"]
