"""Every setting is checked where it is declared (gsffkit.config: ``bounded`` fields, checked in
each config dataclass's ``__post_init__``), so Python calls, ``--set``, ``-o`` and CLI flags fail
alike: one test per failure mode, each asserting ConfigError (or the CLI's exit code 2) and a
one-line message naming the parameter, plus the defaults of every config dataclass against
their own ranges."""

from __future__ import annotations

import dataclasses
import importlib
import math
import pkgutil

import pytest
from click.testing import Result

import gsffkit
from gsffkit.config import FieldError, apply_overrides, bounds_of, from_dict
from gsffkit.engine.config import PRESETS, SlamConfig, preset
from gsffkit.engine.mapping import MappingConfig
from gsffkit.errors import ConfigError
from gsffkit.frames import parse_frames, target_size
from gsffkit.io.camera import CameraOverrides
from gsffkit.io.folder import FolderOptions, FolderReader
from gsffkit.io.store import StoreConfig
from gsffkit.io.synthetic import SyntheticConfig
from gsffkit.runinfo import RunOptions
from gsffkit.structures import Intrinsics
from tests.helpers import fixtures as fx
from tests.helpers.cli_runner import invoke

STORE_FRAMES = 12


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    """A workspace whose last sequence is a 12-frame synthetic store."""
    from gsffkit.io.store import write_store
    from gsffkit.io.synthetic import open_synthetic
    from gsffkit.workspace import SequenceRef, Workspace

    root = tmp_path_factory.mktemp("ws")
    folder = Workspace(root).sequence_dir("synthetic", "room")
    write_store(open_synthetic("room", width=32, height=24, num_frames=STORE_FRAMES), folder)
    Workspace(root).remember_sequence(SequenceRef("synthetic", "room", folder))
    return root


def cli_fails(r: Result, param: str, *needles: str) -> str:
    """Exit code 2 and exactly one ``error:`` line that ends with ``param=<param>)`` and holds
    every needle."""
    assert r.exit_code == 2, f"exit {r.exit_code}\nstdout: {r.stdout}\nstderr: {r.stderr}\n{r.exception!r}"
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return one_line(lines[0], param, *needles)


def one_line(msg: str, param: str, *needles: str) -> str:
    assert "\n" not in msg and msg.endswith(f"param={param})"), msg
    assert msg.count("param=") == 1, msg  # one where-part, not one per wrapping layer
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def raises(param: str, fn, *args, **kwargs) -> str:
    with pytest.raises(ConfigError) as info:
        fn(*args, **kwargs)
    return one_line(str(info.value), param)


def run(ws, *args: str) -> Result:
    return invoke(ws, ws, "run", "--no-eval", *args)


# ----------------------------------------------------------------------------- run --set


def test_set_negative_iterations(ws):
    cli_fails(run(ws, "--set", "mapping.iterations=-1"), "mapping.iterations", "mapping.iterations=-1 must be >= 0")
    msg = raises("mapping.iterations", apply_overrides, SlamConfig(), ["mapping.iterations=-1"])
    assert msg == "mapping.iterations=-1 must be >= 0 (param=mapping.iterations)"
    assert raises("iterations", MappingConfig, iterations=-1) == "iterations=-1 must be >= 0 (param=iterations)"


def test_set_overlap_tau_above_one(ws):
    cli_fails(run(ws, "--set", "keyframes.overlap_tau=2"), "keyframes.overlap_tau", "=2.0", "in [0, 1]")


def test_set_window_size_zero(ws):
    cli_fails(run(ws, "--set", "keyframes.window_size=0"), "keyframes.window_size", "=0", ">= 1")


def test_set_nested_nan_names_the_dotted_key():
    raises("tracking.gn_huber", apply_overrides, SlamConfig(), ["tracking.gn_huber=NaN"])
    msg = raises("mapping.rho_pc", from_dict, SlamConfig, {"mapping": {"rho_pc": 0}})
    assert "(0, 1]" in msg


def test_set_component_to_a_scalar(ws):
    cli_fails(run(ws, "--set", "mapping=3"), "mapping", "mapping=3", "MappingConfig", "mapping.iterations=")
    raises("mapping", SlamConfig, mapping=3)
    raises("tracking", from_dict, SlamConfig, {"tracking": "gn"})


# ----------------------------------------------------------------------------- run flags


def test_frames_past_the_store(ws):
    cli_fails(run(ws, "--frames", "0:50", "--run-id", "f50"), "frames", "'0:50'", "50 frames",
              f"has {STORE_FRAMES}")
    assert not list(ws.rglob("*f50*"))  # a rejected run leaves no partial folder for --resume to pick
    raises("frames", parse_frames, "10:20:2", STORE_FRAMES)
    raises("frames", parse_frames, "-13:", STORE_FRAMES)
    # open ends and exact bounds stay valid
    assert parse_frames("5:", STORE_FRAMES) == list(range(5, STORE_FRAMES))
    assert parse_frames("::3", STORE_FRAMES) == [0, 3, 6, 9]
    assert parse_frames(f"0:{STORE_FRAMES}", STORE_FRAMES) == list(range(STORE_FRAMES))
    assert parse_frames(f"-{STORE_FRAMES}:", STORE_FRAMES) == list(range(STORE_FRAMES))


def test_downscale_zero_is_an_error_not_ignored(ws):
    cli_fails(run(ws, "--downscale", "0"), "downscale", "downscale=0.0 must be >= 1")
    raises("downscale", RunOptions, downscale=0)
    raises("downscale", target_size, Intrinsics(50, 50, 16, 12, 32, 24), None, 0)


def test_resolution_too_large(ws):
    cli_fails(run(ws, "--resolution", "100000x100000"), "resolution", "(100000, 100000)", "[8, 8192]")
    raises("resolution", RunOptions, resolution=(4, 240))


# ----------------------------------------------------------------------------- ingest


@pytest.mark.parametrize("args,shown", [
    (("-o", "depth_scale=-1000"), "depth_scale=-1000.0 must be > 0"),
    (("-o", "depth_scale=0"), "depth_scale=0.0 must be > 0"),
    (("-o", "depth_scale=NaN"), "depth_scale=nan must be a finite number > 0"),
    (("--depth-scale", "-1000"), "depth_scale=-1000.0 must be > 0"),
])
def test_ingest_depth_scale_out_of_range(tmp_path, args, shown):
    w = fx.write_folder(tmp_path, n=2)
    r = invoke(tmp_path / "ws", tmp_path, "ingest", str(w.root), "--format", "folder", *args)
    cli_fails(r, "depth_scale", shown, f"path={w.root}")
    assert not (tmp_path / "ws" / "sequences").exists()


@pytest.mark.parametrize("fps", ["-30", "0"])
def test_ingest_synthetic_fps_out_of_range(tmp_path, fps):
    r = invoke(tmp_path / "ws", tmp_path, "ingest", "synthetic/room", "-o", "num_frames=2", "-o", f"fps={fps}")
    cli_fails(r, "fps", f"fps={float(fps)} must be > 0", "path=synthetic/room")
    assert not (tmp_path / "ws" / "sequences").exists()


def test_ingest_store_setting_out_of_range(tmp_path):
    r = invoke(tmp_path / "ws", tmp_path, "ingest", "synthetic/room", "-o", "num_frames=2",
               "--set", "store.zstd_level=30")
    cli_fails(r, "store.zstd_level", "store.zstd_level=30 must be in [1, 22]")


def test_reader_and_scene_options_in_python(tmp_path):
    w = fx.write_folder(tmp_path, n=2)
    msg = raises("depth_scale", FolderReader, w.root, depth_scale=math.inf)
    assert f"path={w.root}" in msg
    raises("fps", FolderOptions, fps=0.0)
    raises("width", CameraOverrides, width=0)
    raises("fx", FolderOptions, fx=-1.0)
    raises("num_frames", SyntheticConfig, num_frames=0)
    raises("depth_noise_std", SyntheticConfig, depth_noise_std=-0.1)
    raises("store.png_level", StoreConfig, png_level=10)


# ----------------------------------------------------------------------------- every config class


def config_classes() -> list[type]:
    """Every public dataclass of gsffkit that declares a range on one of its fields."""
    out = []
    for mod_info in pkgutil.walk_packages(gsffkit.__path__, "gsffkit."):
        mod = importlib.import_module(mod_info.name)
        for name, obj in vars(mod).items():
            if (isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == mod.__name__
                    and not name.startswith("_") and any(bounds_of(f) for f in dataclasses.fields(obj))):
                out.append(obj)
    return out


def test_every_default_passes_and_every_range_is_checked():
    classes = config_classes()
    names = {c.__name__ for c in classes}
    assert {"SlamConfig", "TrackingConfig", "KeyframeConfig", "MappingConfig", "FeatureConfig", "RenderSettings",
            "StoreConfig", "SyntheticConfig", "RunOptions", "CameraOverrides", "FolderOptions", "TumOptions",
            "ReplicaOptions", "ReplicaSemanticOptions", "ScanNetOptions", "SevenScenesOptions",
            "RosOptions"} <= names, names
    for cls in classes:
        cls()  # the defaults pass their own ranges
        for f in dataclasses.fields(cls):
            if bounds_of(f) is not None:  # ... and the check runs for every bounded field
                with pytest.raises(FieldError, match=rf"{f.name}=nan .*param=(store\.)?{f.name}\)$"):
                    cls(**{f.name: math.nan})
    for name in PRESETS:
        assert isinstance(preset(name), SlamConfig)
