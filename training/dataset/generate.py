"""Occupancy samples from privileged, collision-free flights through randomised worlds (thesis 3.6.1).

One *episode*: build a world (kind drawn from the configured mix, layout seed from the split's seed range),
spawn the vehicle hovering at a random free point with a random heading that stays fixed for the whole
episode, and fly it along random straight segments between free waypoints. Each segment keeps
``path_margin_m`` of clearance along its whole length (``World.segment_is_free``, privileged geometry), and
is flown with PX4-style position + velocity setpoints under a trapezoidal speed profile (cruise speed drawn
per episode, zero speed at every waypoint), so the vehicle follows the checked line closely rather than
cutting corners. Every completed LiDAR frame is integrated into the episode's ``onboard`` ``LocalTsdf`` (the
very code that flies; recentred on the vehicle position at mid-frame, the frame's mid-packet sensor pose) and
the binarised grid after integration is one sample.

Warm-up: the first ``warmup_frames`` frames of an episode are integrated but not kept. The grid starts all
unknown; after one scan the only observed voxels are those within the sensor's +-22.5 deg vertical field of
view, and on the vehicle the grid is never this empty after take-off. A few scans at flight speed fill the
near field the CVAE is trained to encode.

Collisions: the path check makes them unexpected, but the simulator reports any contact; on one, the
episode ends and every sample from frames completed after the last collision-free step is dropped and the
episode is counted in ``collisions`` (a sample taken while touching an obstacle would teach the encoder
geometry the vehicle never sees).

Object labels (the splits that store the observed mask, ``observed_splits``): the world's geometry is known
exactly, so every sample also gets an object-id grid and an object-class grid, uint8 (Z, Y, X) like the
occupancy. A voxel is labelled when it is occupied in the binarised grid (the only voxels any recall scores;
free voxels stay 0 without being evaluated) and its centre lies inside a primitive of
``World.obstacle_primitives()`` (floor, walls, ceiling, obstacles) or within ``label_tolerance_m`` of its
surface: id = 1 + the index of the nearest such primitive by signed distance (the deepest inside, where
solids overlap; the first on an exact tie), class = ``training.cvae.metrics.obstacle_class`` of it; 0
elsewhere. The centres are the TSDF's own, ``(origin_index + (i, j, k) + 0.5) * voxel_size_m`` with the grid's
origin at the moment the sample is taken (``LocalTsdf.voxel_centers_enu_m``, axes (z, y, x)). Only
primitives whose bounding box (grown by the tolerance) meets the grid are evaluated, and each only at the
occupied voxels inside that box (:class:`ObjectLabeller`).

Label tolerance (default 0.2 m, one voxel edge): a voxel the surface passes through has its centre at most
half the voxel diagonal (0.173 m) away, and the binarisation marks voxels up to the occupancy threshold
(0.1 m) in front of a measured surface as occupied, give or take the range noise (about 3 cm) and the
projective TSDF's nearest-pixel sampling at silhouettes. 0.2 m covers these with a little to spare and stays
well short of the next voxel centre out. Occupied voxels farther from every surface are mostly the TSDF's
solid band behind obstacles thinner than the 0.8 m truncation, free in the world, so rightly unlabelled. How
many voxels the tolerance labels, and what the labels cost per sample, are measured in
``docs/results/perception_obstacle_recall.md`` ("Object labels").

Determinism: a shard is a pure function of (split, shard index, config): its random stream is seeded with
``SeedSequence([config.seed, split id, shard index])``, and episode ``e`` of shard ``s`` flies the world
seed ``seeds_for(split, 1, offset=s * max_episodes_per_shard + e)``, so shards never share a layout and a
regenerated shard is bit-identical to the lost one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from configflags import flag
from onboard.frames import quat_rotate
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.perception.tsdf import LocalTsdf, TsdfConfig
from sim_bridge.lidar import LidarConfig, SimLidarFrame
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.state import PositionSetpoint
from sim_bridge.worlds import (
    SEED_RANGES,
    Box,
    Cylinder,
    Floor,
    Primitive,
    Sphere,
    World,
    make_world,
    seeds_for,
)
from training.cvae.metrics import (
    MEDIUM_BELOW_M,
    NO_OBJECT,
    THIN_BELOW_M,
    WALL_HALF_LENGTH_M,
    ObstacleClass,
    obstacle_class,
)
from training.dataset.packing import pack_grids
from training.dataset.store import compress_label_grid, pack_label_streams

SPLIT_IDS: dict[str, int] = {"train": 0, "val": 1, "test": 2}
"""Stable integer per split for seeding (dict order of SEED_RANGES must not matter)."""

LABEL_TOLERANCE_M = 0.2
"""Default ``GenerationConfig.label_tolerance_m``; the module docstring gives the reasons."""

MAX_LABELLED_PRIMITIVES = 254
"""Ids are uint8 with 0 for "none": a world with more primitives is refused rather than ids clipped (the
corridor, the largest world, has at most 46)."""

OBJECT_LABEL_VERSION = 1
"""Version of the labelling rule; bump it when the rule or :func:`object_label_identity` changes."""


def object_label_identity() -> dict[str, Any]:
    """The labelling rule's part of a dataset's identity (stored labels are only comparable under one rule)."""
    return {
        "version": OBJECT_LABEL_VERSION,
        "classes": {c.name: int(c) for c in ObstacleClass},
        "thin_below_m": THIN_BELOW_M,
        "medium_below_m": MEDIUM_BELOW_M,
        "wall_half_length_m": WALL_HALF_LENGTH_M,
        "id": "1 + index in World.obstacle_primitives(), 0 none; only occupied voxels are labelled",
        "encoding": "per-sample zlib of the C-order uint8 (z, y, x) grid behind an int64 offset table",
    }


def parse_world_mix(text: str) -> dict[str, float]:
    """Parses ``corridor=0.7,room=0.3`` (a kind without ``=`` weighs 1)."""
    mix: dict[str, float] = {}
    for part in text.split(","):
        name, _, weight = part.partition("=")
        mix[name.strip()] = float(weight) if weight else 1.0
    return mix


def _world_mix_pairs(text: str) -> tuple[tuple[str, float], ...]:
    """``--world-mix``: the (kind, weight) pairs of :func:`parse_world_mix`."""
    return tuple((k, float(v)) for k, v in parse_world_mix(text).items())


def _float_range(text: str) -> tuple[float, float]:
    """A ``LO,HI`` flag value."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2:
        raise ValueError(f"expected LO,HI, got {text!r}")
    return float(parts[0]), float(parts[1])


_RANGE = flag(parse=_float_range, metavar="LO,HI")


@dataclass(frozen=True)
class GenerationConfig:
    """How samples are generated; part of a dataset's identity (recorded in, and checked against, its manifest).

    Attributes:
        samples_per_shard: samples in every shard of the split.
        world_mix: (world kind, weight) pairs; each episode draws its kind with these weights (on the command
            line KIND=WEIGHT,..., e.g. corridor=0.5,room=0.5).
        seed: base seed of the flights (the layouts come from the split's seed range, see the module docstring).
        warmup_frames: frames integrated but not kept at the start of an episode (the grid is mostly unknown).
        max_frames_per_episode: frames after which an episode ends and a new world is built (the thesis
            reshuffled the corridor every few runs; short episodes give more layouts per sample).
        cruise_speed_m_s: range of the per-episode cruise speed.
        accel_m_s2: acceleration of the trapezoidal speed profile.
        path_margin_m: clearance every flown segment keeps from every surface.
        altitude_m: range of the spawn and waypoint altitudes.
        waypoint_distance_m: range of segment lengths.
        waypoint_tries: candidate waypoints drawn before an episode gives up on finding a free segment.
        arrive_radius_m: the next segment starts once the vehicle is this close to the waypoint.
        control_dt_s: setpoint period (50 Hz: smooth tracking; the LiDAR completes a frame every 0.1 s).
        max_episodes_per_shard: layout seeds reserved per shard (bounds the split's seed range use).
        observed_splits: splits whose shards also store the observed mask (weight > 0), 8 KiB more per
            sample, and the object-id and object-class grids (a few KiB compressed); the validation set
            needs them for the object recalls (unknown space is not an obstacle).
        label_tolerance_m: an occupied voxel whose centre is this close to a primitive's surface (or inside
            it) carries its label (see the module docstring for the default).
    """

    samples_per_shard: int = 1000
    world_mix: tuple[tuple[str, float], ...] = field(
        default=(("corridor", 0.5), ("room", 0.5)),
        metadata=flag(
            parse=_world_mix_pairs,
            show=lambda pairs: ",".join(f"{k}={w:g}" for k, w in pairs),
            metavar="KIND=WEIGHT,...",
        ),
    )
    seed: int = field(default=0, metadata=flag(name="--data-seed"))
    warmup_frames: int = 5
    max_frames_per_episode: int = 150
    cruise_speed_m_s: tuple[float, float] = field(default=(0.5, 2.0), metadata=_RANGE)
    accel_m_s2: float = 1.0
    path_margin_m: float = 0.5
    altitude_m: tuple[float, float] = field(default=(1.0, 2.5), metadata=_RANGE)
    waypoint_distance_m: tuple[float, float] = field(default=(2.0, 8.0), metadata=_RANGE)
    waypoint_tries: int = 200
    arrive_radius_m: float = 0.3
    control_dt_s: float = 0.02
    max_episodes_per_shard: int = 1000
    observed_splits: tuple[str, ...] = ("val",)
    label_tolerance_m: float = LABEL_TOLERANCE_M

    def __post_init__(self) -> None:
        if self.samples_per_shard < 1:
            raise ValueError("samples_per_shard must be >= 1")
        if (
            not self.world_mix
            or any(w < 0 for _, w in self.world_mix)
            or sum(w for _, w in self.world_mix) <= 0
        ):
            raise ValueError(
                f"world_mix needs non-negative weights with a positive sum, got {self.world_mix}"
            )
        if self.warmup_frames < 0 or self.max_frames_per_episode <= self.warmup_frames:
            raise ValueError("need 0 <= warmup_frames < max_frames_per_episode")
        lo, hi = self.cruise_speed_m_s
        if not 0 < lo <= hi:
            raise ValueError(f"cruise_speed_m_s must be 0 < lo <= hi, got {self.cruise_speed_m_s}")
        if not (math.isfinite(self.label_tolerance_m) and self.label_tolerance_m >= 0.0):
            raise ValueError(f"label_tolerance_m must be finite and >= 0, got {self.label_tolerance_m}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (tuples become lists, the mix a mapping)."""
        d = asdict(self)
        d["world_mix"] = {k: float(w) for k, w in self.world_mix}
        return d

    @staticmethod
    def from_dict(data: Mapping[str, Any]) -> GenerationConfig:
        """Inverse of :meth:`to_dict`."""
        d = dict(data)
        d["world_mix"] = tuple((str(k), float(w)) for k, w in dict(d["world_mix"]).items())
        for name in ("cruise_speed_m_s", "altitude_m", "waypoint_distance_m"):
            d[name] = tuple(float(v) for v in d[name])
        d["observed_splits"] = tuple(d["observed_splits"])
        return GenerationConfig(**d)


@dataclass
class ShardData:
    """A generated shard, before it is written.

    Attributes:
        split: "train", "val" or "test".
        index: shard index within the split.
        occupancy: packed grids, uint8 (samples, 8192).
        observed: packed observed masks (same shape), or None when the split does not store them.
        object_ids: object-id grids (``store.pack_label_streams`` layout), with the observed masks only.
        object_classes: object-class grids, same layout, with ``object_ids``.
        origin_index: int64 (samples, 3): the TSDF grid's origin (voxel index along x, y, z) of each sample.
        world_seeds: layout seed of each episode that contributed samples, in order.
        world_kinds: its world kind.
        episode_samples: samples each of those episodes contributed.
        episodes: episodes flown (including any that contributed nothing).
        collisions: episodes ended by a collision.
        frames: LiDAR frames integrated (kept + warm-up + dropped).
        seconds: wall time of the generation.
        cpu_seconds: CPU time of the generating process (robust to other load on the machine).
        label_cpu_seconds: the part of ``cpu_seconds`` spent labelling and compressing the labels.
    """

    split: str
    index: int
    occupancy: npt.NDArray[np.uint8]
    observed: npt.NDArray[np.uint8] | None
    object_ids: npt.NDArray[np.uint8] | None = None
    object_classes: npt.NDArray[np.uint8] | None = None
    origin_index: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    world_seeds: list[int] = field(default_factory=list)
    world_kinds: list[str] = field(default_factory=list)
    episode_samples: list[int] = field(default_factory=list)
    episodes: int = 0
    collisions: int = 0
    frames: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    label_cpu_seconds: float = 0.0


@dataclass
class EpisodeResult:
    """What one episode produced.

    Attributes:
        grids: uint8 (n, Z, Y, X) binarised grids kept.
        observed: bool (n, Z, Y, X) observed masks.
        frames: frames integrated.
        collided: the simulator reported a contact.
        flown_m: path length flown by the vehicle.
        origin_index: int64 (n, 3): the grid origin (``LocalTsdf.origin_index``) when each grid was taken.
    """

    grids: npt.NDArray[np.uint8]
    observed: npt.NDArray[np.bool_]
    frames: int
    collided: bool
    flown_m: float
    origin_index: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 3), np.int64))


def primitive_bounds(primitive: Primitive) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Axis-aligned bounding box (lower, upper corner; world ENU, m) of a primitive (the floor's is unbounded)."""
    if isinstance(primitive, Floor):
        return np.array([-np.inf, -np.inf, -np.inf]), np.array([np.inf, np.inf, primitive.height_m])
    centre = np.asarray(primitive.center_enu_m, dtype=np.float64)
    if isinstance(primitive, Box):
        hx, hy, hz = primitive.half_size_m
        c, s = abs(math.cos(primitive.yaw_rad)), abs(math.sin(primitive.yaw_rad))
        half = np.array([c * hx + s * hy, s * hx + c * hy, hz])
    elif isinstance(primitive, Cylinder):
        half = np.array([primitive.radius_m, primitive.radius_m, primitive.half_height_m])
    elif isinstance(primitive, Sphere):
        half = np.full(3, primitive.radius_m)
    else:
        raise TypeError(f"no bounds for {type(primitive).__name__}")
    return centre - half, centre + half


class ObjectLabeller:
    """Object-id and object-class grids of the samples of one world (privileged geometry; module docstring).

    Args:
        world: the layout the samples were taken in.
        tsdf: the grid's configuration (shape, voxel size).
        tolerance_m: label tolerance (``GenerationConfig.label_tolerance_m``).

    Raises:
        ValueError: the world has more than :data:`MAX_LABELLED_PRIMITIVES` primitives.
    """

    def __init__(self, world: World, tsdf: TsdfConfig, tolerance_m: float) -> None:
        self.primitives = world.obstacle_primitives()
        if len(self.primitives) > MAX_LABELLED_PRIMITIVES:
            raise ValueError(
                f"world {world.kind!r} seed {world.seed} has {len(self.primitives)} primitives; uint8 object "
                f"ids hold at most {MAX_LABELLED_PRIMITIVES}"
            )
        self.tolerance_m = float(tolerance_m)
        self.voxel_size_m = float(tsdf.voxel_size_m)
        self.grid_shape_zyx = tsdf.grid_shape_zyx
        self.class_of_id = np.array(
            [NO_OBJECT, *(int(obstacle_class(p)) for p in self.primitives)], dtype=np.uint8
        )
        bounds = [primitive_bounds(p) for p in self.primitives]
        # In voxel units, grown by the tolerance: a voxel whose centre is outside cannot be labelled by it.
        self._lo = (np.array([b[0] for b in bounds]) - self.tolerance_m) / self.voxel_size_m
        self._hi = (np.array([b[1] for b in bounds]) + self.tolerance_m) / self.voxel_size_m
        self._best = np.empty(math.prod(self.grid_shape_zyx), dtype=np.float64)

    def label(
        self,
        occupied: npt.NDArray[np.generic],
        origin_index: npt.ArrayLike,
        ids_out: npt.NDArray[np.uint8],
        classes_out: npt.NDArray[np.uint8],
    ) -> None:
        """Labels the occupied voxels of one grid.

        Args:
            occupied: (Z, Y, X), nonzero at the voxels to label (the binarised occupancy).
            origin_index: the grid's origin voxel index (i, j, k) along x, y, z (``LocalTsdf.origin_index``).
            ids_out: uint8 (Z, Y, X), receives the object ids.
            classes_out: uint8 (Z, Y, X), receives the object classes.

        Raises:
            ValueError: an output is not a C-contiguous uint8 array of the grid's shape.
        """
        nz, ny, nx = self.grid_shape_zyx
        for out in (ids_out, classes_out):
            if out.shape != self.grid_shape_zyx or out.dtype != np.uint8 or not out.flags.c_contiguous:
                raise ValueError(f"label outputs must be C-contiguous uint8 {self.grid_shape_zyx}")
        o = np.asarray(origin_index, dtype=np.int64).reshape(3)
        v = self.voxel_size_m
        ids = ids_out.reshape(-1)
        classes = classes_out.reshape(-1)
        ids.fill(NO_OBJECT)
        classes.fill(NO_OBJECT)
        best = self._best
        best.fill(np.inf)
        # The TSDF's own voxel centres (LocalTsdf.voxel_centers_enu_m: integer index, + 0.5, * v), per axis.
        centres = [((np.arange(n) + o[a]) + 0.5) * v for a, n in enumerate((nx, ny, nz))]
        # Voxel a along an axis has its centre at (a + o + 0.5) * v: the index range of each box's centres,
        # widened by a hair so that rounding can only add a candidate, never lose one.
        sizes = np.array([nx, ny, nz], dtype=np.float64)
        a0 = np.clip(np.ceil(self._lo - o - 0.5 - 1e-6), 0, sizes).astype(np.int64)
        a1 = np.clip(np.floor(self._hi - o - 0.5 + 1e-6) + 1, 0, sizes).astype(np.int64)
        for p in np.flatnonzero(np.all(a1 > a0, axis=1)):
            (i0, j0, k0), (i1, j1, k1) = a0[p], a1[p]
            kk, jj, ii = np.nonzero(occupied[k0:k1, j0:j1, i0:i1])
            if kk.size == 0:
                continue
            kk += k0
            jj += j0
            ii += i0
            pts = np.empty((kk.size, 3), dtype=np.float64)
            pts[:, 0] = centres[0][ii]
            pts[:, 1] = centres[1][jj]
            pts[:, 2] = centres[2][kk]
            sd = self.primitives[p].signed_distance(pts)
            flat = (kk * ny + jj) * nx + ii
            better = (sd <= self.tolerance_m) & (sd < best[flat])
            flat = flat[better]
            best[flat] = sd[better]
            # A later, nearer primitive overwrites both grids at the same voxels: they always agree.
            ids[flat] = p + 1
            classes[flat] = self.class_of_id[p + 1]


def shard_rng(config: GenerationConfig, split: str, index: int) -> np.random.Generator:
    """The random stream of shard ``index`` of ``split`` (independent of every other shard's)."""
    return np.random.default_rng(np.random.SeedSequence([config.seed, SPLIT_IDS[split], index]))


def world_seed(config: GenerationConfig, split: str, shard_index: int, episode: int) -> int:
    """Layout seed of an episode: inside the split's range, disjoint between shards."""
    if episode >= config.max_episodes_per_shard:
        raise RuntimeError(
            f"shard {split}/{shard_index} needed more than max_episodes_per_shard={config.max_episodes_per_shard} "
            "episodes; the flights end too early (check the world mix and waypoint settings)"
        )
    return seeds_for(split, 1, offset=shard_index * config.max_episodes_per_shard + episode)[0]


def _sample_free_point(
    world: World, rng: np.random.Generator, config: GenerationConfig, margin_m: float
) -> npt.NDArray[np.float64]:
    lo = np.asarray(world.interior_min_enu_m)
    hi = np.asarray(world.interior_max_enu_m)
    for _ in range(50):
        k = 256
        pts = np.column_stack(
            [
                rng.uniform(lo[0], hi[0], k),
                rng.uniform(lo[1], hi[1], k),
                rng.uniform(*config.altitude_m, size=k),
            ]
        )
        ok = np.flatnonzero(world.is_free(pts, margin_m))
        if len(ok):
            return np.asarray(pts[ok[0]], dtype=np.float64)
    raise RuntimeError(f"no free spawn point in world {world.kind!r} seed {world.seed}")


def _next_waypoint(
    world: World, start: npt.NDArray[np.float64], rng: np.random.Generator, config: GenerationConfig
) -> npt.NDArray[np.float64] | None:
    # Batched candidates: the point checks are vectorised, only the (rarer) segment checks loop.
    k = config.waypoint_tries
    heading = rng.uniform(0.0, 2.0 * math.pi, k)
    dist = rng.uniform(*config.waypoint_distance_m, size=k)
    cand = np.column_stack(
        [
            start[0] + dist * np.cos(heading),
            start[1] + dist * np.sin(heading),
            rng.uniform(*config.altitude_m, size=k),
        ]
    )
    for i in np.flatnonzero(world.is_free(cand, config.path_margin_m)):
        if world.segment_is_free(start, cand[i], config.path_margin_m):
            return np.asarray(cand[i], dtype=np.float64)
    return None


class _SegmentFlight:
    """Carrot along a straight segment with a trapezoidal speed profile, ending at rest on the waypoint."""

    def __init__(
        self, a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], cruise_m_s: float, accel_m_s2: float
    ):
        self.a = a
        self.b = b
        self.length_m = float(np.linalg.norm(b - a))
        self.direction = (b - a) / max(self.length_m, 1e-9)
        self.cruise_m_s = cruise_m_s
        self.accel_m_s2 = accel_m_s2
        self.s_m = 0.0
        self.v_m_s = 0.0

    @property
    def done(self) -> bool:
        return self.s_m >= self.length_m

    def advance(self, dt_s: float, yaw_enu_rad: float) -> PositionSetpoint:
        remaining = self.length_m - self.s_m
        v = min(
            self.cruise_m_s, self.v_m_s + self.accel_m_s2 * dt_s, math.sqrt(2.0 * self.accel_m_s2 * remaining)
        )
        self.s_m = min(self.length_m, self.s_m + v * dt_s)
        v_new = 0.0 if self.done else v
        # Acceleration feed-forward of the profile: without it the PX4 velocity loop lags the carrot by
        # tens of centimetres while braking into a waypoint next to a wall.
        accel = (v_new - self.v_m_s) / dt_s
        self.v_m_s = v_new
        return PositionSetpoint(
            position_enu_m=self.a + self.s_m * self.direction,
            velocity_enu_m_s=self.v_m_s * self.direction,
            accel_enu_m_s2=accel * self.direction,
            yaw_enu_rad=yaw_enu_rad,
        )


class ShardGenerator:
    """Flies episodes and turns LiDAR frames into samples; one per worker process, reused across shards.

    Args:
        lidar: the simulated sensor (default: the thesis OS1-64).
        tsdf: the TSDF grid (default: the contract's 64 x 64 x 16, 0.2 m).
    """

    def __init__(self, lidar: LidarConfig | None = None, tsdf: TsdfConfig | None = None) -> None:
        self.sim_config = SimConfig(lidar=lidar or LidarConfig(), emit_lidar_packets=False)
        self.sim = Simulator(self.sim_config)
        self.tsdf_config = tsdf or TsdfConfig()
        self._geometry: LidarGeometry | None = None
        # The sensor is mounted level: vehicle position = sensor position - R(q) @ offset (same q).
        self._sensor_offset_flu_m = np.asarray(self.sim_config.airframe.lidar_offset_flu_m, dtype=np.float64)

    def _integrate(self, tsdf: LocalTsdf, frame: SimLidarFrame) -> None:
        assert self._geometry is not None
        mid = frame.packet_position_enu_m.shape[0] // 2
        sensor_pos = frame.packet_position_enu_m[mid]
        sensor_quat = frame.packet_quat_enu_sensor[mid]
        tsdf.recenter(sensor_pos - quat_rotate(sensor_quat, self._sensor_offset_flu_m))
        tsdf.integrate(frame.range_m_destaggered, self._geometry, sensor_pos, sensor_quat)

    def fly_episode(
        self, world: World, rng: np.random.Generator, config: GenerationConfig, max_samples: int
    ) -> EpisodeResult:
        """Flies one episode and returns up to ``max_samples`` grids (after the warm-up frames).

        Args:
            world: the layout.
            rng: random stream (spawn, heading, speed, waypoints, simulator seed).
            config: generation settings.
            max_samples: stop once this many samples are kept.

        Returns:
            The kept grids, observed masks and grid origins, and counters.
        """
        spawn = _sample_free_point(world, rng, config, config.path_margin_m + 0.3)
        yaw = float(rng.uniform(-math.pi, math.pi))
        cruise = float(rng.uniform(*config.cruise_speed_m_s))
        sim = self.sim
        sim.reset(world, int(rng.integers(2**31)), spawn_enu_m=tuple(spawn), yaw_enu_rad=yaw, airborne=True)
        if self._geometry is None:
            assert sim.lidar is not None
            self._geometry = LidarGeometry.from_metadata_json(sim.lidar.metadata_json())
        tsdf = LocalTsdf(self.tsdf_config)
        tsdf.recenter(spawn)
        shape = self.tsdf_config.grid_shape_zyx
        grids = np.empty((max_samples, *shape), dtype=np.uint8)
        observed = np.empty((max_samples, *shape), dtype=bool)
        origins = np.empty((max_samples, 3), dtype=np.int64)
        kept = frames = 0
        collided = False
        flown_m = 0.0
        waypoint = spawn
        segment: _SegmentFlight | None = None
        hold = PositionSetpoint(position_enu_m=spawn, velocity_enu_m_s=np.zeros(3), yaw_enu_rad=yaw)
        sim.take_lidar_frames()  # nothing is due yet; keeps the frame stream aligned with this episode
        last_pos = sim.true_state.position_enu_m.copy()
        while kept < max_samples and frames < config.max_frames_per_episode:
            if segment is None or (
                segment.done
                and np.linalg.norm(sim.true_state.position_enu_m - waypoint) < config.arrive_radius_m
            ):
                nxt = _next_waypoint(world, waypoint, rng, config)
                if nxt is None:
                    break  # boxed in: end the episode rather than fly an unchecked segment
                segment = _SegmentFlight(waypoint, nxt, cruise, config.accel_m_s2)
                waypoint = nxt
            setpoint = hold if segment.done else segment.advance(config.control_dt_s, yaw)
            if not segment.done:
                hold = PositionSetpoint(
                    position_enu_m=setpoint.position_enu_m, velocity_enu_m_s=np.zeros(3), yaw_enu_rad=yaw
                )
            sim.step(setpoint, duration_s=config.control_dt_s)
            pos = sim.true_state.position_enu_m
            flown_m += float(np.linalg.norm(pos - last_pos))
            last_pos = pos.copy()
            new_frames = sim.take_lidar_frames()
            if sim.collisions:
                collided = True
                break  # frames completed in this step may already see the contact: dropped
            for frame in new_frames:
                self._integrate(tsdf, frame)
                frames += 1
                if frames > config.warmup_frames and kept < max_samples:
                    tsdf.occupancy(out=grids[kept])
                    np.greater(tsdf.weights(), 0.0, out=observed[kept])
                    origins[kept] = tsdf.origin_index
                    kept += 1
        return EpisodeResult(grids[:kept], observed[:kept], frames, collided, flown_m, origins[:kept].copy())

    def generate_shard(
        self,
        split: str,
        index: int,
        config: GenerationConfig,
        progress: Callable[[int], None] | None = None,
    ) -> ShardData:
        """Generates shard ``index`` of ``split`` (a pure function of its arguments; see the module docstring).

        Args:
            split: "train", "val" or "test".
            index: shard index.
            config: generation settings.
            progress: called with the number of new samples after each episode.

        Returns:
            The packed shard and its provenance.
        """
        if split not in SEED_RANGES:
            raise ValueError(f"unknown split {split!r}; known: {sorted(SEED_RANGES)}")
        t0, c0 = time.perf_counter(), time.process_time()
        rng = shard_rng(config, split, index)
        kinds = [k for k, _ in config.world_mix]
        weights = np.array([w for _, w in config.world_mix], dtype=float)
        weights /= weights.sum()
        n = config.samples_per_shard
        store_observed = split in config.observed_splits
        shape = self.tsdf_config.grid_shape_zyx
        grids = np.empty((n, *shape), dtype=np.uint8)
        observed = np.empty((n, *shape), dtype=np.uint8) if store_observed else None
        out = ShardData(split, index, np.empty((0, 0), np.uint8), None)
        out.origin_index = np.empty((n, 3), dtype=np.int64)
        # Labels go with the observed mask (the recalls they serve need it), compressed sample by sample as
        # they are made: uncompressed they would double the shard's memory.
        id_streams: list[bytes] = []
        class_streams: list[bytes] = []
        ids = np.empty(shape, dtype=np.uint8)
        classes = np.empty(shape, dtype=np.uint8)
        filled = 0
        while filled < n:
            kind = kinds[int(rng.choice(len(kinds), p=weights))]
            seed = world_seed(config, split, index, out.episodes)
            world = make_world(kind, seed)
            ep = self.fly_episode(world, rng, config, n - filled)
            out.episodes += 1
            out.frames += ep.frames
            out.collisions += int(ep.collided)
            k = len(ep.grids)
            if k:
                grids[filled : filled + k] = ep.grids
                out.origin_index[filled : filled + k] = ep.origin_index
                if observed is not None:
                    observed[filled : filled + k] = ep.observed
                    l0 = time.process_time()
                    labeller = ObjectLabeller(world, self.tsdf_config, config.label_tolerance_m)
                    for grid, origin in zip(ep.grids, ep.origin_index, strict=True):
                        labeller.label(grid, origin, ids, classes)
                        id_streams.append(compress_label_grid(ids))
                        class_streams.append(compress_label_grid(classes))
                    out.label_cpu_seconds += time.process_time() - l0
                out.world_seeds.append(seed)
                out.world_kinds.append(kind)
                out.episode_samples.append(k)
                filled += k
                if progress is not None:
                    progress(k)
        out.occupancy = pack_grids(grids)
        out.observed = None if observed is None else pack_grids(observed)
        if observed is not None:
            out.object_ids = pack_label_streams(id_streams)
            out.object_classes = pack_label_streams(class_streams)
        out.seconds = time.perf_counter() - t0
        out.cpu_seconds = time.process_time() - c0
        return out
