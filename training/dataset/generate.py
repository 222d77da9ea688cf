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

from onboard.frames import quat_rotate
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.perception.tsdf import LocalTsdf, TsdfConfig
from sim_bridge.lidar import LidarConfig, SimLidarFrame
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.state import PositionSetpoint
from sim_bridge.worlds import SEED_RANGES, World, make_world, seeds_for
from training.dataset.packing import pack_grids

SPLIT_IDS: dict[str, int] = {"train": 0, "val": 1, "test": 2}
"""Stable integer per split for seeding (dict order of SEED_RANGES must not matter)."""


@dataclass(frozen=True)
class GenerationConfig:
    """How samples are generated; part of a dataset's identity (recorded in, and checked against, its manifest).

    Attributes:
        samples_per_shard: samples in every shard of the split.
        world_mix: (world kind, weight) pairs; each episode draws its kind with these weights.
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
            sample; the validation set needs it for the object recall (unknown space is not an obstacle).
    """

    samples_per_shard: int = 1000
    world_mix: tuple[tuple[str, float], ...] = (("corridor", 0.5), ("room", 0.5))
    seed: int = 0
    warmup_frames: int = 5
    max_frames_per_episode: int = 150
    cruise_speed_m_s: tuple[float, float] = (0.5, 2.0)
    accel_m_s2: float = 1.0
    path_margin_m: float = 0.5
    altitude_m: tuple[float, float] = (1.0, 2.5)
    waypoint_distance_m: tuple[float, float] = (2.0, 8.0)
    waypoint_tries: int = 200
    arrive_radius_m: float = 0.3
    control_dt_s: float = 0.02
    max_episodes_per_shard: int = 1000
    observed_splits: tuple[str, ...] = ("val",)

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
        world_seeds: layout seed of each episode that contributed samples, in order.
        world_kinds: its world kind.
        episode_samples: samples each of those episodes contributed.
        episodes: episodes flown (including any that contributed nothing).
        collisions: episodes ended by a collision.
        frames: LiDAR frames integrated (kept + warm-up + dropped).
        seconds: wall time of the generation.
        cpu_seconds: CPU time of the generating process (robust to other load on the machine).
    """

    split: str
    index: int
    occupancy: npt.NDArray[np.uint8]
    observed: npt.NDArray[np.uint8] | None
    world_seeds: list[int] = field(default_factory=list)
    world_kinds: list[str] = field(default_factory=list)
    episode_samples: list[int] = field(default_factory=list)
    episodes: int = 0
    collisions: int = 0
    frames: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0


@dataclass
class EpisodeResult:
    """What one episode produced.

    Attributes:
        grids: uint8 (n, Z, Y, X) binarised grids kept.
        observed: bool (n, Z, Y, X) observed masks.
        frames: frames integrated.
        collided: the simulator reported a contact.
        flown_m: path length flown by the vehicle.
    """

    grids: npt.NDArray[np.uint8]
    observed: npt.NDArray[np.bool_]
    frames: int
    collided: bool
    flown_m: float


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
            The kept grids and observed masks, and counters.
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
                    kept += 1
        return EpisodeResult(grids[:kept], observed[:kept], frames, collided, flown_m)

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
                if observed is not None:
                    observed[filled : filled + k] = ep.observed
                out.world_seeds.append(seed)
                out.world_kinds.append(kind)
                out.episode_samples.append(k)
                filled += k
                if progress is not None:
                    progress(k)
        out.occupancy = pack_grids(grids)
        out.observed = None if observed is None else pack_grids(observed)
        out.seconds = time.perf_counter() - t0
        out.cpu_seconds = time.process_time() - c0
        return out
