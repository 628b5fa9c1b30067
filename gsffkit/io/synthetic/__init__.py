"""The built-in synthetic scene: a procedural furnished room, raycast with Open3D.

``gsffkit ingest synthetic/<name>`` (or :func:`open_synthetic`) yields an RGB-D sequence with
exact ground truth (poses, depth, per-pixel class ids). It is the default scene of the demo,
the tests and the benchmarks, so it is built to be easy to track and map: view-consistent
texture with gradients at several scales, realistic hand-held motion (~1.5 cm and ~0.7 deg
per frame at 30 Hz, like TUM fr1_desk), a closed loop that revisits its start, and every
surface at least ``clearance`` (0.5 m) from the camera path.

World frame: metres, z up, the room is the box [0, L] x [0, W] x [0, H] (``room_size``,
default 4 x 3 x 2.6 m). The camera stays near the back wall (x ~ 0.85 m) and looks along +x
into the furnished half of the room; camera axes are OpenCV (x right, y down, z forward).

Determinism: everything derives from ``numpy.random.default_rng([crc32(name), seed])``; the
texture uses only IEEE-exact arithmetic (+, *, floor, no transcendental functions) and depth
is recomputed in float64 from the hit triangle's plane, so frames are bit-identical across
runs. Across machines only the triangle hit at an exact edge could differ (Embree's kernels
are ISA-dependent); poses use ``math.sin``/``math.cos`` (libm, last-ulp differences possible).
Bump ``SCENE_VERSION`` whenever the generated images change.

Harder variants (issue 14; every default leaves the frames above unchanged, pinned by
tests/io/test_synthetic_variants.py): ``motion="handheld"`` and ``rotation_speed`` (jerky,
fast-rotating camera), ``exposure="auto"`` (per-frame affine colour gain and bias, ground truth
in ``SyntheticSource.exposure`` and ``info.extra["exposure"]``), ``depth_noise="kinect"``,
``depth_holes``, ``edge_dropout`` and ``max_depth`` (a Kinect-like depth sensor),
``texture="low"|"mixed"`` and ``layout="office"|"corridor"|"cluttered"``. The sensor model
applies to frames only; ``render`` gives ground truth. :mod:`.stats` measures per-frame motion
and holds the option sets proposed for the tracking suite (SUITE_PRESETS).

Modules: :mod:`.config` (SyntheticConfig, its validation, class names, DEPTH_SCALE,
SCENE_VERSION), :mod:`.geometry` (primitives, the furniture layout, SceneObject / SceneMesh),
:mod:`.texture` (view-consistent value noise and class patterns, shading), :mod:`.trajectory`
(the hand-held camera loop), :mod:`.reader` (SyntheticSource, open_synthetic, the raycast,
detect_synthetic, which the format table of :mod:`gsffkit.io.sources` names), :mod:`.stats`
(motion statistics, SUITE_PRESETS). Dependencies run one way: config <- geometry, texture,
trajectory <- reader <- stats.
"""

from gsffkit.io.synthetic.config import (
    CLASS_NAMES,
    DEPTH_SCALE,
    SCENE_VERSION,
    SyntheticConfig,
    SyntheticFrameIndexError,
)
from gsffkit.io.synthetic.geometry import SceneMesh, SceneObject
from gsffkit.io.synthetic.reader import (
    SyntheticSource,
    SyntheticView,
    detect_synthetic,
    open_synthetic,
    scene_seed,
)
from gsffkit.io.synthetic.trajectory import LOOP_FRAMES

__all__ = [
    "CLASS_NAMES", "DEPTH_SCALE", "LOOP_FRAMES", "SCENE_VERSION", "SceneMesh", "SceneObject",
    "SyntheticConfig", "SyntheticFrameIndexError", "SyntheticSource", "SyntheticView",
    "detect_synthetic", "open_synthetic", "scene_seed",
]
