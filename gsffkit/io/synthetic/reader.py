"""The synthetic FrameSource: builds the scene from a :class:`SyntheticConfig`, raycasts frames
on demand, and detects ``synthetic/<name>`` specs (the ``synthetic`` entry of the format
table in :mod:`gsffkit.io.sources`).

RGB is quantised to 1/255, depth (z along the optical axis) to 1/5000 m, so a TUM-style store
(uint16, depth_scale 5000) holds it exactly.
"""

from __future__ import annotations

import logging
import math
import os
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from gsffkit.errors import ConfigError, DatasetError, where
from gsffkit.io.synthetic.config import (
    _C,
    CLASS_NAMES,
    DEPTH_SCALE,
    SyntheticConfig,
    SyntheticFrameIndexError,
)
from gsffkit.io.synthetic.geometry import (
    _CYLINDER,
    _FLAT,
    _SPHERE,
    LAYOUT_BOX,
    SceneMesh,
    SceneObject,
    _clutter,
    _Group,
    _layout,
    _layout_corridor,
    _layout_office,
    _room,
)
from gsffkit.io.synthetic.texture import (
    _PALETTE,
    _Lattice,
    _shade,
    _Texture,
    _texture_strength,
    _value_noise,
    _weaken_palette,
)
from gsffkit.io.synthetic.trajectory import LOOP_FRAMES, _Handheld, _Path, _pose, _pose_variant, _TrajParams
from gsffkit.structures import Frame, Intrinsics, SequenceInfo

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SyntheticView:
    """A rendered view: rgb float32 HxWx3 in [0, 1] (quantised to 1/255), depth float32 HxW
    metres (quantised to 1/5000, 0 where a ray missed), labels int32 HxW (0 = void)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


# --------------------------------------------------------------------------------------------
# The source.


_LAYOUTS = {"room": _layout, "office": _layout_office, "corridor": _layout_corridor, "cluttered": _layout}
_PATHS = {"room": _Path(), "office": _Path(), "cluttered": _Path(),
          "corridor": _Path(x0=0.85, walk=0.8, lateral=0.45, ahead=4.0, focus_z=1.25)}

# Options added after SCENE_VERSION 1 appear in SequenceInfo.extra only when they differ from
# their default, so a default scene's manifest and source fingerprint stay as they were.
_V1_FIELDS = frozenset((
    "name", "seed", "width", "height", "num_frames", "hfov_deg", "fx", "fy", "cx", "cy", "fps", "speed",
    "room_size", "depth_noise_std", "clearance", "antialias", "cache_frames"))

# Kinect v1 depth model (Khoshelham & Elberink 2012, Sensors 12(2):1437): depth from disparity
# d = f b / z with f = 580 px, b = 7.5 cm; disparity noise 0.061 px (std 1.4 mm at 1 m),
# disparity quantised to 1/8 px.
KINECT_FB = 580.0 * 0.075
KINECT_DISPARITY_STD = 1.4e-3 * KINECT_FB
KINECT_DISPARITY_STEP = 1.0 / 8.0
EDGE_JUMP = 0.04  # SyntheticConfig.edge_dropout: relative inverse-depth jump that counts as an edge

# Auto exposure (SyntheticConfig.exposure = "auto"): AR(1) drift of log gain and bias, steps.
EXPOSURE_GAIN = (0.6, 1.4)
EXPOSURE_BIAS = 0.08
_EXPOSURE_RHO, _EXPOSURE_LOG_STD, _EXPOSURE_BIAS_STD, _EXPOSURE_STEP_P = 0.97, 0.03, 0.006, 0.02


def _exposure_sequence(entropy: list[int], n: int) -> np.ndarray:
    """Per-frame (gain, bias) [n, 2] of the auto-exposure model; frame i does not depend on n."""
    rng = np.random.default_rng(entropy + [8])
    lo, hi = math.log(EXPOSURE_GAIN[0]), math.log(EXPOSURE_GAIN[1])
    la, b = float(rng.uniform(math.log(0.8), math.log(1.25))), float(rng.uniform(-0.03, 0.03))
    centre = 0.5 * (lo + hi)
    out = np.empty((n, 2))
    for i in range(n):
        if i:
            draw = rng.normal(size=2)
            step = rng.random() < _EXPOSURE_STEP_P
            jump = rng.uniform(0.15, 0.35) * rng.choice([-1.0, 1.0])
            la = centre + _EXPOSURE_RHO * (la - centre) + _EXPOSURE_LOG_STD * draw[0] + (jump if step else 0.0)
            # a step moves the bias too, by up to half its range, in the gain's direction
            b = _EXPOSURE_RHO * b + _EXPOSURE_BIAS_STD * draw[1] + (0.5 * EXPOSURE_BIAS * jump / 0.35 if step else 0.0)
            la = min(max(la, lo), hi)
            b = min(max(b, -EXPOSURE_BIAS), EXPOSURE_BIAS)
        out[i] = (math.exp(la), b)
    return out


# Layouts are drawn until one passes the overlap and clearance tests. About 1 draw in 90
# passes (scenes room/office/lab x seeds 0-7: 5-238 draws, mean ~90; the former cap of 50
# failed most seeds), so the cap is generous; draws are cheap (box tests only), and a seed
# that passed under the old cap gives the same scene.
_LAYOUT_DRAWS = 2000


def scene_seed(name: str, seed: int = 0) -> list[int]:
    """The entropy for ``numpy.random.default_rng``: [crc32(name), seed] (stable everywhere)."""
    return [zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF, int(seed) & 0xFFFFFFFF]


class SyntheticSource:
    """FrameSource of the procedural room (see the package docstring and :mod:`.geometry` for the scene).

    ``SyntheticSource(SyntheticConfig(...))``, ``SyntheticSource("synthetic/room", width=160)``
    or :func:`open_synthetic`. Frames are raycast on demand (~100 ms of CPU each at 320x240,
    our measurement) and kept in a small LRU cache; the same index always gives identical
    arrays, and each call returns fresh copies.
    """

    def __init__(self, config: SyntheticConfig | str | os.PathLike | None = None, **options: Any):
        from gsffkit.config import from_dict, to_dict

        if isinstance(config, SyntheticConfig):
            cfg = from_dict(SyntheticConfig, {**to_dict(config), **options}) if options else config
        else:
            data = dict(options)
            if config is not None:
                spec = str(config)
                name = spec[len("synthetic/"):] if spec.startswith("synthetic/") else spec
                data.setdefault("name", name.strip("/") or "room")
            cfg = from_dict(SyntheticConfig, data)  # SyntheticConfig checks its values
        self.config = cfg
        t0 = time.perf_counter()
        L, W, H = (float(v) for v in cfg.room_size)
        rng = np.random.default_rng(scene_seed(cfg.name, cfg.seed))
        fx = cfg.fx if cfg.fx is not None else (cfg.width / 2.0) / math.tan(math.radians(cfg.hfov_deg) / 2.0)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else cfg.width / 2.0
        cy = cfg.cy if cfg.cy is not None else cfg.height / 2.0
        self.intrinsics = Intrinsics(float(fx), float(fy), float(cx), float(cy), cfg.width, cfg.height)

        palette = (_PALETTE * rng.uniform(0.92, 1.08, size=_PALETTE.shape)).astype(np.float32)
        palette[0] = 0.0
        lattices = tuple(_Lattice.make(rng) for _ in range(3))
        salt = int(rng.integers(0, 2**62))
        light = np.array([-0.45, 0.30, 0.84])
        strength = _texture_strength(cfg.texture)
        self._tex = _Texture(_weaken_palette(palette, strength), lattices, salt,
                             (light / np.linalg.norm(light)).astype(np.float32), strength)
        entropy = scene_seed(cfg.name, cfg.seed)
        if cfg.layout != "room":
            L, W, H = (v * f for v, f in zip((L, W, H), LAYOUT_BOX[cfg.layout]))
        self.room_box = (L, W, H)  # metres: room_size times the layout's factor
        self._path = _PATHS[cfg.layout]
        n_loop = int(math.ceil(LOOP_FRAMES / cfg.speed))
        horizon = 1.5 * cfg.speed * max(cfg.rotation_speed, 1.0) * max(cfg.num_frames, n_loop) + 10.0
        self._handheld = _Handheld.make(entropy, horizon) if cfg.motion == "handheld" else None
        self._exposure = _exposure_sequence(entropy, cfg.num_frames) if cfg.exposure == "auto" else None
        self._hole_lattices = tuple(_Lattice.make(np.random.default_rng(entropy + [9, k])) for k in range(2)) \
            if cfg.depth_holes > 0 else None
        self._traj = _TrajParams(
            phases=tuple(float(v) for v in rng.uniform(0.0, 2.0 * np.pi, size=6)),
            # x (m), y (m), z (m), yaw sweep, pitch sweep, roll (rad)
            amps=tuple(float(v) for v in np.array([0.10, 0.28, 0.07, math.radians(11.0), math.radians(11.0),
                                                   math.radians(2.0)]) * rng.uniform(0.9, 1.1, size=6)),
        )
        self._poses = np.stack([self._pose_at(i) for i in range(cfg.num_frames)])
        self._build_scene(L, W, H, rng)
        defaults = to_dict(SyntheticConfig())
        extra = {k: v for k, v in to_dict(cfg).items() if k in _V1_FIELDS or v != defaults[k]}
        if self._exposure is not None:
            extra["exposure"] = self._exposure.tolist()
        self._cache: OrderedDict[int, SyntheticView] = OrderedDict()
        self.info = SequenceInfo(
            dataset="synthetic", name=cfg.name, num_frames=cfg.num_frames, intrinsics=self.intrinsics,
            has_pose=True, has_labels=True, depth_scale=DEPTH_SCALE, source_path=f"synthetic/{cfg.name}",
            num_classes=len(CLASS_NAMES), class_names=CLASS_NAMES, label_mapping="raw", extra=extra,
            depth_noise="quadratic" if cfg.depth_noise == "kinect" else "constant" if cfg.depth_noise_std > 0
            else "none",
        )
        log.debug("synthetic/%s: %d triangles, %d objects, %d frames, built in %.2f s", cfg.name,
                  len(self._tri_class), len(self.objects), cfg.num_frames, time.perf_counter() - t0)

    # -- construction -----------------------------------------------------------------------

    def _pose_at(self, index: float) -> np.ndarray:
        cfg = self.config
        t = 2.0 * math.pi * cfg.speed * index / LOOP_FRAMES
        L, W, H = self.room_box
        if cfg.motion == "smooth" and cfg.rotation_speed == 1.0 and cfg.layout != "corridor":
            return _pose(t, L, W, H, self._traj)  # SCENE_VERSION 1's path, bit for bit
        tau = cfg.speed * index  # frame time at speed 1
        tau_rot = tau * cfg.rotation_speed
        d_pos = d_rot = (0.0, 0.0, 0.0)
        hh = self._handheld
        if hh is not None:
            d_pos, d_rot = hh.position(tau), hh.rotation(tau_rot)
            tau, tau_rot = hh.time(tau), hh.time(tau_rot)
        scale = 2.0 * math.pi / LOOP_FRAMES
        return _pose_variant(scale * tau, scale * tau_rot, L, W, H, self._traj, self._path, d_pos, d_rot)

    def _build_scene(self, L, W, H, rng) -> None:
        import open3d as o3d

        cfg = self.config
        # dense samples of the camera path (4 per frame over one loop or the sequence)
        n_loop = int(math.ceil(LOOP_FRAMES / cfg.speed))
        samples = np.stack([self._pose_at(k / 4.0)[:3, 3] for k in range(4 * max(cfg.num_frames, n_loop) + 1)])
        walls, floor, ceiling = _room(L, W, H)
        room = ([_Group(f"wall_{i}", _C["wall"], [w], False, check_overlap=False) for i, w in enumerate(walls)]
                + [_Group("floor", _C["floor"], [floor], False, check_overlap=False),
                   _Group("ceiling", _C["ceiling"], [ceiling], False, check_overlap=False)])
        make = _LAYOUTS[cfg.layout]
        for attempt in range(_LAYOUT_DRAWS):
            groups = room + make(L, W, H, rng)
            problem = self._layout_problem(groups, samples, L, W, H)
            if problem is None and cfg.layout == "cluttered":
                groups += _clutter(groups, samples, L, W, H, cfg.clearance, rng)
            if problem is None:
                break
            log.debug("synthetic/%s: layout attempt %d rejected: %s", cfg.name, attempt, problem)
        else:
            raise DatasetError(f"synthetic scene: no valid layout after {_LAYOUT_DRAWS} draws ({problem})"
                               f"{where(path='synthetic/' + cfg.name, param='room_size/clearance')}")
        self._set_mesh(groups)
        sc = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self._vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self._triangles.astype(np.int32))
        sc.add_triangles(mesh)
        self._scene = sc
        dist = sc.compute_distance(o3d.core.Tensor(samples.astype(np.float32))).numpy()
        if float(dist.min()) < cfg.clearance:  # guaranteed by the AABB test; kept as a check
            raise DatasetError(f"synthetic scene: camera path comes {dist.min():.3f} m from a surface"
                               f"{where(path='synthetic/' + cfg.name, param='clearance')}")
        self.min_clearance = float(dist.min())

    def _layout_problem(self, groups: list[_Group], samples: np.ndarray, L, W, H) -> str | None:
        boxes = []
        for g in groups:
            v = np.concatenate([p.vertices for p in g.parts])
            lo, hi = v.min(0), v.max(0)
            if g.check_overlap:
                if (lo < -1e-9).any() or (hi > np.array([L, W, H]) + 1e-9).any():
                    return f"{g.name} leaves the room"
                boxes.append((g.name, lo, hi))
            # distance from the path samples to this group's AABB bounds the true distance
            d = np.linalg.norm(np.maximum(np.maximum(lo - samples, samples - hi), 0.0), axis=1)
            if g.class_id not in (_C["wall"], _C["floor"], _C["ceiling"]) and d.min() < self.config.clearance:
                return f"{g.name} is {d.min():.2f} m from the camera path"
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (na, la, ha), (nb, lb, hb) = boxes[i], boxes[j]
                if (la < hb - 1e-6).all() and (lb < ha - 1e-6).all():
                    return f"{na} overlaps {nb}"
        # walls / floor / ceiling: planes of the room box
        lo_room = np.min(np.stack([samples.min(0), np.array([L, W, H]) - samples.max(0)]), 0).min()
        if lo_room < self.config.clearance:
            return f"camera path is {lo_room:.2f} m from the room box"
        return None

    def _set_mesh(self, groups: list[_Group]) -> None:
        verts, tris, tcls, tobj, tsmooth, tcentre = [], [], [], [], [], []
        objects = []
        base = 0
        for oi, g in enumerate(groups):
            nt = 0
            for p in g.parts:
                verts.append(p.vertices)
                tris.append(p.triangles + base)
                base += len(p.vertices)
                k = len(p.triangles)
                nt += k
                sm = np.full(k, p.smooth, dtype=np.int8)
                if p.cap_mask is not None:
                    sm[p.cap_mask] = _FLAT
                tsmooth.append(sm)
                tcentre.append(np.broadcast_to(np.asarray(p.centre, dtype=np.float64), (k, 3)))
                tcls.append(np.full(k, g.class_id, dtype=np.int32))
                tobj.append(np.full(k, oi, dtype=np.int32))
            v = np.concatenate([p.vertices for p in g.parts])
            objects.append(SceneObject(g.name, g.class_id, tuple(map(float, v.min(0))), tuple(map(float, v.max(0))), nt))
        self._vertices = np.concatenate(verts)
        self._triangles = np.concatenate(tris)
        self._tri_class = np.concatenate(tcls)
        self._tri_object = np.concatenate(tobj)
        self._tri_smooth = np.concatenate(tsmooth)
        self._tri_centre = np.ascontiguousarray(np.concatenate(tcentre))
        v0 = self._vertices[self._triangles[:, 0]]
        n = np.cross(self._vertices[self._triangles[:, 1]] - v0, self._vertices[self._triangles[:, 2]] - v0)
        self._tri_normal = n / np.linalg.norm(n, axis=1, keepdims=True)
        self._tri_table = np.ascontiguousarray(np.concatenate(
            [self._tri_normal, v0, self._tri_centre, self._tri_smooth[:, None], self._tri_class[:, None],
             self._tri_object[:, None]], 1))
        self.objects: tuple[SceneObject, ...] = tuple(objects)

    # -- FrameSource ------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.config.num_frames

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise SyntheticFrameIndexError(
                f"frame index {index} out of range for {n} frames{where(path=self.info.source_path, frame=int(index))}")
        view = self._cache.get(i)
        if view is None:
            view = self._render_frame(i)
            if self.config.cache_frames > 0:
                self._cache[i] = view
                while len(self._cache) > self.config.cache_frames:
                    self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(i)
        return Frame(
            index=i, timestamp=i / self.config.fps, rgb=view.rgb.copy(), depth=view.depth.copy(),
            intrinsics=self.intrinsics, cam_to_world=self._poses[i].copy(), labels=view.labels.copy(),
            pose_valid=True, source_name=f"{self.config.name}:{i:06d}",
        )

    # -- extras -----------------------------------------------------------------------------

    @property
    def poses(self) -> np.ndarray:
        """Ground-truth cam_to_world of every frame [N, 4, 4] float64 (a copy)."""
        return self._poses.copy()

    def trajectory(self):
        """The ground-truth :class:`gsffkit.trajectory.Trajectory` (timestamps index/fps)."""
        from gsffkit.trajectory import Trajectory

        return Trajectory(np.arange(len(self)) / self.config.fps, self._poses.copy())

    def mesh(self) -> SceneMesh:
        """The whole scene as one triangle mesh with per-triangle class ids (e.g. for eval)."""
        return SceneMesh(self._vertices.copy(), self._triangles.astype(np.int32),
                         self._tri_class.copy(), self._tri_object.copy())

    def render(self, cam_to_world: np.ndarray, intrinsics: Intrinsics | None = None) -> SyntheticView:
        """Render any view (novel-view ground truth); same texture and quantisation as frames,
        without the sensor model (exposure, depth noise, holes, edge dropout, max_depth)."""
        T = np.asarray(cam_to_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise DatasetError(f"render needs a finite 4x4 cam_to_world, got shape {T.shape}"
                               f"{where(path=self.info.source_path, param='cam_to_world')}")
        return self._render(T, intrinsics or self.intrinsics, None)

    # -- rendering --------------------------------------------------------------------------

    @property
    def exposure(self) -> np.ndarray:
        """Ground-truth exposure (gain a, bias b) of every frame [N, 2] float64: frame colour =
        clip(a c + b, 0, 1) of the fixed-exposure colour c, before quantisation (all (1, 0)
        unless ``exposure="auto"``)."""
        if self._exposure is None:
            return np.tile([1.0, 0.0], (len(self), 1))
        return self._exposure.copy()

    def _render_frame(self, i: int) -> SyntheticView:
        rng = None
        if self.config.depth_noise_std > 0:
            rng = np.random.default_rng(scene_seed(self.config.name, self.config.seed) + [i, 1])
        return self._render(self._poses[i], self.intrinsics, rng, frame=i)

    def _sensor_depth(self, i: int, t: np.ndarray) -> np.ndarray:
        """Kinect model (SyntheticConfig.depth_noise "kinect"): noise and 1/8-px quantisation in disparity."""
        rng = np.random.default_rng(scene_seed(self.config.name, self.config.seed) + [i, 3])
        disp = KINECT_FB / t + rng.normal(0.0, KINECT_DISPARITY_STD, size=len(t))
        disp = np.maximum(np.round(disp / KINECT_DISPARITY_STEP), 1.0) * KINECT_DISPARITY_STEP
        return KINECT_FB / disp

    def _invalid(self, i: int, o: np.ndarray, dirs: np.ndarray, idx: np.ndarray, t: np.ndarray,
                 shape: tuple[int, int]) -> np.ndarray | None:
        """Pixels whose depth the sensor model drops (holes, edge dropout) [H*W] bool, or None."""
        cfg = self.config
        npx = shape[0] * shape[1]
        bad = np.zeros(npx, dtype=bool)
        if cfg.depth_holes > 0 and len(idx):
            # blobs anchored on the surfaces (0.25 m value noise) with per-frame jitter (0.08 m)
            rng = np.random.default_rng(scene_seed(cfg.name, cfg.seed) + [i, 4])
            p = (o + t[:, None] * dirs[idx]).astype(np.float32)
            lat0, lat1 = self._hole_lattices
            jitter = p + rng.uniform(-50.0, 50.0, size=3).astype(np.float32)
            score = _value_noise(p, 0.25, lat0) + np.float32(0.3) * _value_noise(jitter, 0.08, lat1)
            k = int(round(cfg.depth_holes * len(idx)))
            if k:
                bad[idx[np.argsort(score, kind="stable")[len(idx) - k:]]] = True
        if cfg.edge_dropout:
            # a jump: the step in inverse depth between two neighbours departs from the steps
            # beside it by more than EDGE_JUMP of the inverse depth (on a plane inverse depth is
            # affine in the pixel coordinates, so slanted floors and walls never trigger it)
            w = np.zeros(npx)
            w[idx] = 1.0 / t
            w = w.reshape(shape)
            edge = np.zeros(shape, dtype=bool)
            for wt, et in ((w, edge), (w.T, edge.T)):
                d = wt[:, 1:] - wt[:, :-1]
                prev = np.concatenate([d[:, 1:2], d[:, :-1]], 1)  # at the borders: the one step beside
                nxt = np.concatenate([d[:, 1:], d[:, -2:-1]], 1)
                wa, wb = wt[:, :-1], wt[:, 1:]
                miss = (wa == 0) != (wb == 0)
                dev = np.minimum(np.abs(d - prev), np.abs(d - nxt))
                jump = (dev > EDGE_JUMP * np.maximum(wa, wb)) | miss
                far_a = (wa <= wb) & (wa > 0) | (wa == 0)
                et[:, :-1] |= jump & far_a  # the farther pixel of each jump (or the miss)
                et[:, 1:] |= jump & ~far_a
            grown = edge.copy()  # dilate by one pixel (3 x 3)
            grown[1:, :] |= edge[:-1, :]
            grown[:-1, :] |= edge[1:, :]
            grown2 = grown.copy()
            grown2[:, 1:] |= grown[:, :-1]
            grown2[:, :-1] |= grown[:, 1:]
            bad |= grown2.reshape(-1)
        return bad if bad.any() else None

    def _trace(self, o: np.ndarray, d: np.ndarray):
        """Cast rays from ``o`` along ``d`` [N, 3] (camera z of d = 1). Returns (idx of rays
        that hit, depth t [M] float64, colour [M, 3] float32 unquantised, class [M],
        object [M], shading normal [M, 3])."""
        import open3d as o3d

        rays = np.empty((len(d), 6), dtype=np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        prim = hit["primitive_ids"].numpy()
        idx = np.nonzero(prim != o3d.t.geometry.RaycastingScene.INVALID_ID)[0]
        tri = prim[idx].astype(np.int64)
        tab = np.take(self._tri_table, tri, axis=0)  # one gather: normal, v0, centre, smooth, class, object
        n, v0, c = tab[:, 0:3], tab[:, 3:6], tab[:, 6:9]
        sm = tab[:, 9]
        cls = tab[:, 10].astype(np.int64)
        obj = tab[:, 11].astype(np.int64)
        dd = d[idx]
        nd = np.einsum("ij,ij->i", n, dd)
        t_embree = hit["t_hit"].numpy()[idx].astype(np.float64)
        # depth in float64 from the hit triangle's plane (exact, ISA-independent), z = t
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", n, v0 - o) / nd
        grazing = ~np.isfinite(t) | (np.abs(nd) < 1e-9) | (np.abs(t - t_embree) > 1e-3)
        t[grazing] = t_embree[grazing]
        p = o + t[:, None] * dd
        # shading normal: flat, sphere or cylinder, always facing the camera ray
        ns = n.copy()
        sph = sm == _SPHERE
        if sph.any():
            ns[sph] = p[sph] - c[sph]
        cyl = sm == _CYLINDER
        if cyl.any():
            r = p[cyl] - c[cyl]
            r[:, 2] = 0.0
            ns[cyl] = r
        ns /= np.maximum(np.sqrt(np.einsum("ij,ij->i", ns, ns)), 1e-12)[:, None]
        flip = np.einsum("ij,ij->i", ns, dd) > 0
        ns[flip] = -ns[flip]
        # texture in float32 (IEEE-exact ops only, so still deterministic; 1.7x faster)
        col = _shade(p.astype(np.float32), ns.astype(np.float32), cls, c.astype(np.float32), self._tex)
        return idx, t, col, cls, obj, n

    def _render(self, T: np.ndarray, K: Intrinsics, noise_rng, frame: int | None = None) -> SyntheticView:
        """Raycast one view; ``frame`` (a frame index) applies the sensor model of that frame
        (exposure, Kinect noise, holes, edge dropout, max_depth), None renders ground truth."""
        W_img, H_img = K.width, K.height
        R, o = T[:3, :3], T[:3, 3]

        def directions(du: float, dv: float, rows=None, cols=None):
            # world direction through pixel (u + du, v + dv), scaled so its camera z is 1
            # (t = depth); broadcasting, not a BLAS matmul (which thrashes threads when busy)
            if rows is None:
                u = (np.arange(W_img, dtype=np.float64) + du - K.cx) / K.fx
                v = (np.arange(H_img, dtype=np.float64) + dv - K.cy) / K.fy
                return (R[:, 0] * u[None, :, None] + R[:, 1] * v[:, None, None] + R[:, 2]).reshape(-1, 3)
            u = (cols + du - K.cx) / K.fx
            v = (rows + dv - K.cy) / K.fy
            return R[:, 0] * u[:, None] + R[:, 1] * v[:, None] + R[:, 2]

        npx = W_img * H_img
        dirs = directions(0.5, 0.5)
        idx, t, col, cls, obj, n = self._trace(o, dirs)
        colour = np.zeros((npx, 3), dtype=np.float32)
        colour[idx] = col
        if self.config.antialias and len(idx):
            # 2x2 supersampling of the colour where the centre samples change surface (object or
            # face) within the 3x3 neighbourhood: a camera integrates over the pixel, and a
            # splatting map renders such edges as mixtures. Depth and labels stay centre samples.
            key = np.full(npx, -1, dtype=np.int64)
            key[idx] = obj
            nrm = np.zeros((npx, 3))
            nrm[idx] = n
            key2, nrm2 = key.reshape(H_img, W_img), nrm.reshape(H_img, W_img, 3)
            edge = np.zeros((H_img, W_img), dtype=bool)
            for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
                a = (slice(0, H_img - dy), slice(max(0, -dx), W_img - max(0, dx)))
                b = (slice(dy, H_img), slice(max(0, dx), W_img - max(0, -dx)))
                diff = (key2[a] != key2[b]) | (np.einsum("ijk,ijk->ij", nrm2[a], nrm2[b]) < 0.999)
                edge[a] |= diff
                edge[b] |= diff
            rows, cols = np.nonzero(edge)
            if len(rows):
                flat = rows * W_img + cols
                acc = np.zeros((len(rows), 3), dtype=np.float32)
                for du, dv in ((0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)):
                    sidx, _, scol, *_ = self._trace(o, directions(du, dv, rows.astype(np.float64), cols.astype(np.float64)))
                    acc[sidx] += scol  # a sub-ray that misses adds black (void)
                colour[flat] = acc * np.float32(0.25)
        cfg = self.config
        if frame is not None and self._exposure is not None:
            gain, bias = self._exposure[frame]
            colour = np.clip(colour * np.float32(gain) + np.float32(bias), 0.0, 1.0)
        rgb = np.round(colour * 255.0) / np.float32(255.0)
        z = t
        if noise_rng is not None:
            z = z + noise_rng.normal(0.0, self.config.depth_noise_std, size=len(z))
        if frame is not None and cfg.depth_noise == "kinect" and len(z):
            z = self._sensor_depth(frame, z)
        q = np.clip(np.round(z * DEPTH_SCALE), 0, 65535)
        depth = np.zeros(npx, dtype=np.float32)
        depth[idx] = (q / DEPTH_SCALE).astype(np.float32)
        if frame is not None:
            bad = self._invalid(frame, o, dirs, idx, t, (H_img, W_img))
            if bad is not None:
                depth[bad] = 0.0
            if cfg.max_depth is not None:
                depth[depth > cfg.max_depth] = 0.0
        labels = np.zeros(npx, dtype=np.int32)
        labels[idx] = cls
        return SyntheticView(rgb.astype(np.float32).reshape(H_img, W_img, 3), depth.reshape(H_img, W_img),
                             labels.reshape(H_img, W_img))

    def __repr__(self) -> str:
        c = self.config
        return f"SyntheticSource(name={c.name!r}, seed={c.seed}, {c.width}x{c.height}, {c.num_frames} frames)"


def open_synthetic(name: str = "room", **options: Any) -> SyntheticSource:
    """Open the synthetic scene ``name`` (``synthetic/<name>``); ``options`` are
    :class:`SyntheticConfig` fields (width, height, num_frames, seed, depth_noise_std, ...).
    Unknown options raise :class:`ConfigError` with a did-you-mean hint."""
    from gsffkit.config import from_dict

    if name.startswith("synthetic/"):
        name = name[len("synthetic/"):]
    if "name" in options:
        raise ConfigError(f"pass the scene name once, not also as an option{where(param='name')}")
    cfg = from_dict(SyntheticConfig, {"name": name.strip("/") or "room", **options})
    return SyntheticSource(cfg)


def detect_synthetic(path) -> bool:
    """True for specs like ``synthetic/room`` that are not an existing file or folder (used by
    the format registry)."""
    from pathlib import Path

    s = str(path).replace("\\", "/")
    return s.startswith("synthetic/") and len(s) > len("synthetic/") and not Path(path).exists()
