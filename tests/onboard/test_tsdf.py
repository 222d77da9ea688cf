"""LocalTsdf against analytic scenes and against the plain TsdfReference.

Range images are computed here by ray-plane and ray-cylinder intersection of the SDK rays, and expectations
come from the scene geometry (where the wall is, which side the sensor is on), never from the code under test.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import ouster.sdk.core as core
import pytest

from onboard.perception import GRID_AXES, LidarGeometry, LocalTsdf, TsdfConfig, binarize
from onboard.perception.tsdf_reference import TsdfReference

VOXEL = 0.2
TRUNC = 0.8


# ---------------------------------------------------------------------- sensors and poses


def _info(uniform: bool) -> core.SensorInfo:
    info = core.SensorInfo.from_default(core.LidarMode("512x10"))
    if not uniform:
        return info
    meta = json.loads(info.to_json_string())
    meta["beam_intrinsics"]["beam_altitude_angles"] = list(np.linspace(22.5, -22.5, 64))
    meta["beam_intrinsics"]["beam_azimuth_angles"] = [0.0] * 64
    return core.SensorInfo(json.dumps(meta))


@pytest.fixture(scope="module")
def sim_info() -> core.SensorInfo:
    return _info(uniform=True)


@pytest.fixture(scope="module")
def sim_geom(sim_info: core.SensorInfo) -> LidarGeometry:
    return LidarGeometry.from_sensor_info(sim_info)


@pytest.fixture(scope="module")
def os1_geom() -> LidarGeometry:
    return LidarGeometry.from_sensor_info(_info(uniform=False))


def _rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> world rotation R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _rpy_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(w, x, y, z) of the same rotation, composed from axis rotations (independent of the matrix above)."""
    qx = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    qy = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    return _quat_mul(qz, _quat_mul(qy, qx))


IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])


# ---------------------------------------------------------------------- analytic scenes


@dataclass(frozen=True)
class Plane:
    """Surface n . p = offset (world)."""

    normal: tuple[float, float, float]
    offset: float


@dataclass(frozen=True)
class Cylinder:
    """Infinite vertical cylinder."""

    cx: float
    cy: float
    radius: float


def _cast_rays(origins: np.ndarray, dirs: np.ndarray, surfaces: Sequence[Plane | Cylinder]) -> np.ndarray:
    """Nearest positive hit distance along each world ray (0 = no hit)."""
    best = np.full(origins.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for s in surfaces:
            if isinstance(s, Plane):
                n = np.asarray(s.normal)
                t = (s.offset - origins @ n) / (dirs @ n)
            else:
                ox, oy = origins[:, 0] - s.cx, origins[:, 1] - s.cy
                a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
                b = 2 * (ox * dirs[:, 0] + oy * dirs[:, 1])
                c = ox**2 + oy**2 - s.radius**2
                disc = b * b - 4 * a * c
                t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a), np.inf)
            best = np.where((t > 1e-9) & (t < best), t, best)
    best[~np.isfinite(best)] = 0.0
    return best


def _cast(
    geom: LidarGeometry,
    pos: np.ndarray,
    rot: np.ndarray,
    surfaces: Sequence[Plane | Cylinder],
    column: int | None = None,
) -> np.ndarray:
    """Range image (float32, m, 0 = no return) of the scene from the SDK rays (one column if given)."""
    cols = slice(None) if column is None else slice(column, column + 1)
    origins = geom.ray_origins_sensor_m[:, cols].reshape(-1, 3) @ rot.T + pos
    dirs = geom.ray_directions_sensor[:, cols].reshape(-1, 3) @ rot.T
    # The SDK ray parameter is the range: point = origin + range * direction with a unit direction.
    return _cast_rays(origins, dirs, surfaces).reshape(geom.rows, -1).astype(np.float32)


def _centres(tsdf: LocalTsdf | TsdfReference) -> np.ndarray:
    """(nz, ny, nx, 3) world voxel centres from the layout contract, computed here independently."""
    nx, ny, nz = tsdf.config.grid_shape_xyz
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    idx = np.stack([i, j, k], axis=-1) + np.asarray(tsdf.origin_index)
    return (idx + 0.5) * tsdf.config.voxel_size_m


def _lidar_view(
    info: core.SensorInfo, pos: np.ndarray, rot: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Elevation (rad) and distance (m) of world points as seen from the lidar origin."""
    t_ls = np.asarray(info.lidar_to_sensor_transform)[:3, 3] * 1e-3
    lidar_world = pos + rot @ t_ls
    rel_sensor = (points - lidar_world) @ rot  # row-vector form of rot^T (p - o)
    dist = np.linalg.norm(rel_sensor, axis=-1)
    # lidar z == sensor z (the lidar -> sensor rotation is about z)
    return np.arcsin(np.clip(rel_sensor[..., 2] / np.maximum(dist, 1e-12), -1, 1)), dist


def _assert_same(fast: LocalTsdf, ref: TsdfReference) -> None:
    np.testing.assert_allclose(fast.distances_m(), ref.distances_m(), rtol=0, atol=1e-4)
    np.testing.assert_array_equal(fast.weights(), ref.weights())
    np.testing.assert_array_equal(fast.occupancy(), ref.occupancy())


# ---------------------------------------------------------------------- config and layout


def test_default_config_matches_the_thesis_grid() -> None:
    cfg = TsdfConfig()
    assert cfg.grid_shape_xyz == (64, 64, 16)
    assert cfg.grid_shape_zyx == (16, 64, 64)
    assert cfg.voxel_size_m == pytest.approx(0.2)
    assert cfg.truncation_m == pytest.approx(0.8) and cfg.truncation_voxels == pytest.approx(4.0)
    assert cfg.dropoff_epsilon == pytest.approx(cfg.voxel_size_m)
    assert cfg.occupancy_threshold_m == pytest.approx(0.1)
    assert cfg.space_carving
    assert GRID_AXES == ("z", "y", "x")
    tsdf = LocalTsdf()
    assert tsdf.distances_m().shape == (16, 64, 64) and tsdf.weights().shape == (16, 64, 64)
    assert tsdf.occupancy().dtype == np.uint8


@pytest.mark.parametrize(
    "kwargs",
    [
        {"grid_shape_xyz": (64, 64)},
        {"grid_shape_xyz": (64, 0, 16)},
        {"grid_shape_xyz": (64.0, 64, 16)},
        {"voxel_size_m": 0.0},
        {"voxel_size_m": float("nan")},
        {"truncation_m": -1.0},
        {"truncation_m": 0.25},  # below threshold + one voxel
        {"dropoff_epsilon_m": 0.8},
        {"max_weight": 0.0},
        {"measurement_weight": 200.0},
        {"min_range_m": 30.0},
        {"min_range_m": -0.1},
        {"occupancy_threshold_m": float("inf")},
    ],
)
def test_config_rejects_inconsistent_values(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        TsdfConfig(**kwargs)


def test_views_are_read_only() -> None:
    tsdf = LocalTsdf()
    with pytest.raises(ValueError):
        tsdf.distances_m()[0, 0, 0] = 1.0
    with pytest.raises(ValueError):
        tsdf.weights()[0, 0, 0] = 1.0


def test_recenter_puts_the_vehicle_in_the_central_voxels() -> None:
    tsdf = LocalTsdf()
    for p in ([0.0, 0.0, 0.0], [0.31, -0.29, 0.11], [-12.345, 7.77, 3.05], [100.0999, -0.0999, -2.0]):
        tsdf.recenter(p)
        centre = (np.asarray(tsdf.origin_index) + np.array([32, 32, 8])) * VOXEL
        assert np.all(np.abs(np.asarray(p) - centre) <= VOXEL / 2 + 1e-9)


# ---------------------------------------------------------------------- analytic scenes


def _wall_voxel_checks(
    tsdf: LocalTsdf,
    info: core.SensorInfo,
    pos: np.ndarray,
    rot: np.ndarray,
    wall_x: float,
    fov_half_rad: float,
) -> None:
    """Free in front of the wall x = wall_x, occupied at it, unknown beyond the band behind it."""
    centres = _centres(tsdf)
    elev, dist = _lidar_view(info, pos, rot, centres)
    d, w = tsdf.distances_m(), tsdf.weights()
    occ = tsdf.occupancy()
    x = centres[..., 0]
    lidar_world = pos + rot @ (np.asarray(info.lidar_to_sensor_transform)[:3, 3] * 1e-3)
    rel = centres - lidar_world
    # Angle between the line of sight and the wall normal (+x); small = head-on.
    incidence = np.arccos(np.clip(rel[..., 0] / np.maximum(dist, 1e-12), -1, 1))
    in_fov = (np.abs(elev) < fov_half_rad - math.radians(1.0)) & (dist > 0.5) & (rel[..., 0] > 0.2)

    free = in_fov & (x < wall_x - TRUNC - 0.05)
    assert free.sum() > 500
    np.testing.assert_allclose(d[free], TRUNC, atol=1e-6)
    assert np.all(w[free] >= 1.0) and np.all(occ[free] == 0)

    # The voxel layer whose centres are 0.05 m in front of the wall, seen nearly head-on.
    head_on = in_fov & (incidence < math.radians(30)) & (dist < 5.0)
    front = head_on & np.isclose(x, wall_x - 0.05)
    behind = head_on & np.isclose(x, wall_x + 0.15)
    assert front.sum() > 20 and behind.sum() > 20
    assert np.all(occ[front] == 1) and np.all(occ[behind] == 1)
    # Projective distance along the line of sight: 0.05 / cos(incidence) in front, -0.15 / cos behind, up to the
    # half-pixel offset between the voxel centre and its nearest ray.
    np.testing.assert_allclose(d[front], 0.05 / np.cos(incidence[front]), atol=0.03)
    np.testing.assert_allclose(d[behind], -0.15 / np.cos(incidence[behind]), atol=0.03)
    # Two voxels further in front the distance is above the threshold: free.
    assert np.all(occ[head_on & np.isclose(x, wall_x - 0.45)] == 0)

    far_behind = in_fov & (x > wall_x + TRUNC + 0.1)
    assert far_behind.sum() > 100
    assert np.all(w[far_behind] == 0) and np.all(occ[far_behind] == 1)

    # Outside the vertical field of view nothing is observed on a first scan (unknown = occupied).
    above = (elev > fov_half_rad + math.radians(1.0)) & (dist > 0.5)
    assert above.sum() > 100 and np.all(w[above] == 0)


def test_wall_ahead_level_sensor(sim_info: core.SensorInfo, sim_geom: LidarGeometry) -> None:
    pos = np.array([0.05, 0.07, 0.02])
    wall_x = 2.95  # centres are at 0.1 + 0.2 n: the 2.9 layer is 5 cm in front, the 3.1 layer 15 cm behind
    rng_img = _cast(sim_geom, pos, np.eye(3), [Plane((1.0, 0.0, 0.0), wall_x)])
    tsdf = LocalTsdf()
    tsdf.recenter(pos)
    assert tsdf.integrate(rng_img, sim_geom, pos, IDENTITY_Q) > 0
    _wall_voxel_checks(tsdf, sim_info, pos, np.eye(3), wall_x, math.radians(22.5))


def test_wall_seen_rolled_and_pitched_lands_at_the_same_world_position(
    sim_info: core.SensorInfo, sim_geom: LidarGeometry
) -> None:
    pos = np.array([0.05, 0.07, 0.02])
    wall_x = 2.95
    rot = _rpy_to_matrix(math.radians(15), math.radians(-10), math.radians(25))
    quat = _rpy_to_quat(math.radians(15), math.radians(-10), math.radians(25))
    rng_img = _cast(sim_geom, pos, rot, [Plane((1.0, 0.0, 0.0), wall_x)])
    tsdf = LocalTsdf()
    tsdf.recenter(pos)
    tsdf.integrate(rng_img, sim_geom, pos, quat)
    _wall_voxel_checks(tsdf, sim_info, pos, rot, wall_x, math.radians(22.5))


def test_wall_with_the_real_os1_beam_table() -> None:
    info = _info(uniform=False)
    geom = LidarGeometry.from_sensor_info(info)
    pos = np.array([0.05, 0.07, 0.02])
    rng_img = _cast(geom, pos, np.eye(3), [Plane((1.0, 0.0, 0.0), 2.95)])
    tsdf = LocalTsdf()
    tsdf.recenter(pos)
    tsdf.integrate(rng_img, geom, pos, IDENTITY_Q)
    _wall_voxel_checks(tsdf, info, pos, np.eye(3), 2.95, math.radians(16.611))


def test_pillar_in_a_room(sim_info: core.SensorInfo, sim_geom: LidarGeometry) -> None:
    pos = np.array([0.05, 0.05, 0.0])
    pillar = Cylinder(2.5, 0.5, 0.5)
    room = [
        Plane((1.0, 0.0, 0.0), 6.05),
        Plane((1.0, 0.0, 0.0), -6.05),
        Plane((0.0, 1.0, 0.0), 6.05),
        Plane((0.0, 1.0, 0.0), -6.05),
        Plane((0.0, 0.0, 1.0), -2.5),
        Plane((0.0, 0.0, 1.0), 3.0),
    ]
    rng_img = _cast(sim_geom, pos, np.eye(3), [pillar, *room])
    assert np.all(rng_img > 0)  # closed room: every ray returns
    tsdf = LocalTsdf()
    tsdf.recenter(pos)
    tsdf.integrate(rng_img, sim_geom, pos, IDENTITY_Q)
    centres = _centres(tsdf)
    elev, dist = _lidar_view(sim_info, pos, np.eye(3), centres)
    in_fov = (np.abs(elev) < math.radians(21.0)) & (dist > 0.5)
    occ, w = tsdf.occupancy(), tsdf.weights()
    x, y = centres[..., 0], centres[..., 1]
    to_axis = np.hypot(x - pillar.cx, y - pillar.cy)
    # Direction from the sensor to the pillar axis, and each voxel's position across / along that line.
    u = np.array([pillar.cx - pos[0], pillar.cy - pos[1]]) / math.hypot(
        pillar.cx - pos[0], pillar.cy - pos[1]
    )
    along = (x - pos[0]) * u[0] + (y - pos[1]) * u[1]
    across = np.abs(-(x - pos[0]) * u[1] + (y - pos[1]) * u[0])
    axis_dist = math.hypot(pillar.cx - pos[0], pillar.cy - pos[1])

    # Facing surface: voxel centres at most 5 cm outside (or up to 15 cm inside) the cylinder, on the sensor
    # side, near the line of sight: their projective distance is below the 0.1 m threshold.
    facing = (
        in_fov & (to_axis - pillar.radius < 0.05) & (to_axis - pillar.radius > -0.15) & (along < axis_dist)
        & (across < 0.25)
    )  # fmt: skip
    assert facing.sum() > 5 and np.all(occ[facing] == 1)
    # Between sensor and pillar: free.
    between = in_fov & (across < 0.3) & (along > 0.6) & (along < axis_dist - pillar.radius - TRUNC - 0.1)
    assert between.sum() > 10 and np.all(occ[between] == 0)
    # Shadow: well behind the pillar's facing surface, but in front of the room wall: never observed.
    shadow = in_fov & (across < 0.2) & (along > axis_dist - pillar.radius + TRUNC + 0.15) & (x < 5.0)
    assert shadow.sum() > 10 and np.all(w[shadow] == 0) and np.all(occ[shadow] == 1)
    # Beside the pillar the line of sight reaches the room wall: free.
    beside = (
        in_fov & (to_axis > pillar.radius + 0.6) & (across > 1.2) & (x > 1.5) & (x < 4.0) & (np.abs(y) < 3.0)
    )
    assert beside.sum() > 10 and np.all(occ[beside] == 0)


def test_corner(sim_info: core.SensorInfo, sim_geom: LidarGeometry) -> None:
    pos = np.array([0.05, 0.05, 0.0])
    walls = [Plane((1.0, 0.0, 0.0), 2.95), Plane((0.0, 1.0, 0.0), 2.95)]
    rng_img = _cast(sim_geom, pos, np.eye(3), walls)
    tsdf = LocalTsdf()
    tsdf.recenter(pos)
    tsdf.integrate(rng_img, sim_geom, pos, IDENTITY_Q)
    centres = _centres(tsdf)
    elev, dist = _lidar_view(sim_info, pos, np.eye(3), centres)
    in_fov = (np.abs(elev) < math.radians(21.0)) & (dist > 0.5)
    occ, w = tsdf.occupancy(), tsdf.weights()
    x, y = centres[..., 0], centres[..., 1]
    near_z = np.abs(centres[..., 2] - pos[2]) < 0.5
    corner = in_fov & near_z & np.isclose(x, 2.9) & np.isclose(y, 2.9)
    assert corner.sum() >= 2 and np.all(occ[corner] == 1)
    # Along each wall, in the quadrant the sensor looks into.
    on_x_wall = in_fov & near_z & np.isclose(x, 2.9) & (y > 0.5) & (y < 2.5)
    on_y_wall = in_fov & near_z & np.isclose(y, 2.9) & (x > 0.5) & (x < 2.5)
    assert on_x_wall.sum() > 10 and np.all(occ[on_x_wall] == 1)
    assert on_y_wall.sum() > 10 and np.all(occ[on_y_wall] == 1)
    inside = in_fov & near_z & (x > 0.5) & (x < 1.9) & (y > 0.5) & (y < 1.9)
    assert inside.sum() > 10 and np.all(occ[inside] == 0)
    outside = in_fov & (x > 3.9) & (y > 3.9)
    assert np.all(w[outside] == 0)


def test_moving_vehicle_keeps_world_fixed_content(sim_info: core.SensorInfo, sim_geom: LidarGeometry) -> None:
    wall = [Plane((1.0, 0.0, 0.0), 2.95), Plane((0.0, 1.0, 0.0), -3.95)]
    fast, ref = LocalTsdf(), TsdfReference()
    pos_a = np.array([0.05, 0.05, 0.05])
    for t in (fast, ref):
        t.recenter(pos_a)
    rng_a = _cast(sim_geom, pos_a, np.eye(3), wall)
    fast.integrate(rng_a, sim_geom, pos_a, IDENTITY_Q)
    ref.integrate(rng_a, sim_geom, pos_a, IDENTITY_Q)
    _assert_same(fast, ref)

    before_d, before_w = fast.distances_m().copy(), fast.weights().copy()
    before_origin = np.asarray(fast.origin_index)
    # Cross voxel boundaries on all three axes: +0.42 m east, -0.33 m north, +0.24 m up. The grid follows the
    # nearest voxel corner: x 0.05 -> 0.47 is corner 0 -> 2, y 0.05 -> -0.28 is 0 -> -1, z 0.05 -> 0.29 is 0 -> 1.
    pos_b = pos_a + np.array([0.42, -0.33, 0.24])
    delta = fast.recenter(pos_b)
    assert ref.recenter(pos_b) == delta
    assert delta == (2, -1, 1)
    after_d, after_w = fast.distances_m(), fast.weights()
    nz, ny, nx = after_d.shape
    di, dj, dk = delta
    # The world voxel at new index (i, j, k) was at old index (i + di, j + dj, k + dk).
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    src_i, src_j, src_k = i + di, j + dj, k + dk
    kept = (src_i >= 0) & (src_i < nx) & (src_j >= 0) & (src_j < ny) & (src_k >= 0) & (src_k < nz)
    np.testing.assert_array_equal(after_d[kept], before_d[src_k[kept], src_j[kept], src_i[kept]])
    np.testing.assert_array_equal(after_w[kept], before_w[src_k[kept], src_j[kept], src_i[kept]])
    assert np.all(after_w[~kept] == 0) and np.all(after_d[~kept] == 0)
    assert (~kept).sum() == 64 * 64 * 16 - 62 * 63 * 15
    np.testing.assert_array_equal(np.asarray(fast.origin_index), before_origin + np.array(delta))
    _assert_same(fast, ref)

    # A second scan from the new position: the walls are still where the world has them.
    rng_b = _cast(sim_geom, pos_b, np.eye(3), wall)
    fast.integrate(rng_b, sim_geom, pos_b, IDENTITY_Q)
    ref.integrate(rng_b, sim_geom, pos_b, IDENTITY_Q)
    _assert_same(fast, ref)
    centres = _centres(fast)
    elev, dist = _lidar_view(sim_info, pos_b, np.eye(3), centres)
    seen = (np.abs(elev) < math.radians(20)) & (dist > 0.5) & (dist < 4.0)
    x, y = centres[..., 0], centres[..., 1]
    occ = fast.occupancy()
    assert np.all(occ[seen & np.isclose(x, 2.9) & (np.abs(y - pos_b[1]) < 1.0)] == 1)
    assert np.all(occ[seen & np.isclose(x, 1.9) & (np.abs(y - pos_b[1]) < 1.0)] == 0)
    assert np.all(occ[seen & np.isclose(y, -3.9) & (np.abs(x - pos_b[0]) < 1.0)] == 1)


# ---------------------------------------------------------------------- fast versus reference


def test_full_grid_room_scene_matches_reference(sim_geom: LidarGeometry) -> None:
    pos = np.array([0.3, -0.2, 0.1])
    quat = _rpy_to_quat(0.1, -0.05, 0.7)
    scene: list[Plane | Cylinder] = [Cylinder(2.0, 1.0, 0.8), Cylinder(-1.5, -2.5, 0.5), Plane((1.0, 0.0, 0.0), 4.0),
             Plane((1.0, 0.0, 0.0), -4.0), Plane((0.0, 1.0, 0.0), 5.5), Plane((0.0, 0.0, 1.0), -1.2)]  # fmt: skip
    rng_img = _cast(sim_geom, pos, _rpy_to_matrix(0.1, -0.05, 0.7), scene)
    fast, ref = LocalTsdf(), TsdfReference()
    fast.recenter(pos)
    ref.recenter(pos)
    assert fast.integrate(rng_img, sim_geom, pos, quat) == ref.integrate(rng_img, sim_geom, pos, quat)
    _assert_same(fast, ref)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba's thread pool has one thread here")
def test_threaded_integration_equals_single_threaded(sim_geom: LidarGeometry) -> None:
    scene: list[Plane | Cylinder] = [Cylinder(1.5, 0.5, 0.6), Plane((1.0, 0.0, 0.0), 3.0),
             Plane((0.0, 1.0, 0.0), -4.5), Plane((0.0, 0.0, 1.0), -1.0)]  # fmt: skip
    serial, threaded = LocalTsdf(threads=1), LocalTsdf(threads=2)
    assert (serial.threads, threaded.threads) == (1, 2)
    for n in range(4):
        # A flight across voxel boundaries with some yaw and tilt, so recentring and the projection both vary.
        pos = np.array([0.1 + 0.3 * n, -0.2 * n, 0.1])
        rot = _rpy_to_matrix(0.05 * n, -0.03 * n, 0.4 * n)
        quat = _rpy_to_quat(0.05 * n, -0.03 * n, 0.4 * n)
        rng_img = _cast(sim_geom, pos, rot, scene)
        assert serial.recenter(pos) == threaded.recenter(pos)
        updated = serial.integrate(rng_img, sim_geom, pos, quat)
        assert updated > 10_000
        assert threaded.integrate(rng_img, sim_geom, pos, quat) == updated
        # Each voxel is fused by one thread in the same order of operations: the grids are identical.
        np.testing.assert_array_equal(threaded.distances_m(), serial.distances_m())
        np.testing.assert_array_equal(threaded.weights(), serial.weights())


@pytest.mark.parametrize("threads", [0, -1, 10_000])
def test_bad_thread_count_is_refused(threads: int) -> None:
    with pytest.raises(ValueError, match="threads"):
        LocalTsdf(threads=threads)


SMALL = (20, 18, 10)


@pytest.mark.parametrize(
    ("seed", "overrides"),
    [
        (0, {}),
        (1, {"space_carving": False}),
        (2, {"use_weight_dropoff": False}),
        (3, {"clear_no_return": True}),
        (4, {"max_weight": 2.5, "measurement_weight": 1.0}),
        (5, {"dropoff_epsilon_m": 0.0, "max_range_m": 3.0, "min_range_m": 1.0}),
        (6, {"voxel_size_m": 0.35, "truncation_m": 1.0}),
    ],
)
@pytest.mark.parametrize("sensor", ["sim", "os1"])
def test_random_scans_match_reference(
    seed: int, overrides: dict, sensor: str, sim_geom: LidarGeometry, os1_geom: LidarGeometry
) -> None:
    geom = sim_geom if sensor == "sim" else os1_geom
    rng = np.random.default_rng(seed)
    cfg = TsdfConfig(grid_shape_xyz=SMALL, **overrides)
    fast, ref = LocalTsdf(cfg), TsdfReference(cfg)
    for scan in range(3):
        pos = rng.uniform(-0.5, 0.5, 3)
        roll, pitch = rng.uniform(-0.6, 0.6, 2)
        quat = _rpy_to_quat(roll, pitch, rng.uniform(-math.pi, math.pi))
        ranges = rng.uniform(0.1, 6.0, (geom.rows, geom.columns)).astype(np.float32)
        ranges[rng.random(ranges.shape) < 0.1] = 0.0
        ranges[rng.random(ranges.shape) < 0.02] = np.nan
        ranges[rng.random(ranges.shape) < 0.02] = 50.0
        if scan:
            assert fast.recenter(pos) == ref.recenter(pos)
        assert fast.integrate(ranges, geom, pos, quat) == ref.integrate(ranges, geom, pos, quat)
        _assert_same(fast, ref)
    assert np.any(fast.weights() > 0)


def test_per_column_poses_match_reference_and_deskew_a_moving_scan(
    sim_info: core.SensorInfo, sim_geom: LidarGeometry
) -> None:
    # During one revolution the sensor moves 0.5 m towards the wall and yaws 20 deg about a 90 deg heading, so
    # the columns that see the wall were measured about a quarter of a scan away from the mid-scan pose.
    wall_x = 2.95
    n_cols = sim_geom.columns
    frac = (np.arange(n_cols) + 0.5) / n_cols
    col_pos = np.stack([0.05 + 0.5 * (frac - 0.5), np.full(n_cols, 0.07), np.full(n_cols, 0.02)], axis=1)
    yaw = math.pi / 2 + np.radians(20.0) * (frac - 0.5)
    col_quat = np.stack([_rpy_to_quat(0.0, 0.0, a) for a in yaw])
    rng_img = np.zeros((sim_geom.rows, n_cols), dtype=np.float32)
    for c in range(n_cols):
        rot_c = _rpy_to_matrix(0.0, 0.0, yaw[c])
        rng_img[:, c] = _cast(sim_geom, col_pos[c], rot_c, [Plane((1.0, 0.0, 0.0), wall_x)], column=c)[:, 0]
    mid = n_cols // 2
    nominal_pos, nominal_quat = 0.5 * (col_pos[mid - 1] + col_pos[mid]), _rpy_to_quat(0.0, 0.0, math.pi / 2)
    fast, ref, skewed = LocalTsdf(), TsdfReference(), LocalTsdf()
    for t in (fast, ref, skewed):
        t.recenter(nominal_pos)
    fast.integrate(rng_img, sim_geom, nominal_pos, nominal_quat, col_pos, col_quat)
    ref.integrate(rng_img, sim_geom, nominal_pos, nominal_quat, col_pos, col_quat)
    skewed.integrate(rng_img, sim_geom, nominal_pos, nominal_quat)
    _assert_same(fast, ref)

    centres = _centres(fast)
    elev, dist = _lidar_view(sim_info, nominal_pos, np.eye(3), centres)
    x, y = centres[..., 0], centres[..., 1]
    band = (np.abs(elev) < math.radians(18)) & (np.abs(y - 0.07) < 1.0) & (dist < 4.0)
    front, clear = band & np.isclose(x, wall_x - 0.05), band & np.isclose(x, wall_x - 0.45)
    assert front.sum() > 20 and clear.sum() > 20
    occ = fast.occupancy()
    assert np.all(occ[front] == 1) and np.all(occ[clear] == 0)
    # The layer 5 cm in front of the wall is in front of it (positive distance), as in a static scan.
    assert np.all(fast.distances_m()[front] > 0.0)
    assert np.all(fast.weights()[band & (x > wall_x + TRUNC + 0.2)] == 0)
    # Without de-skew the same scan puts the wall ~0.125 m too close (the columns that see it were measured
    # a quarter scan after mid-scan), so that layer ends up behind the apparent wall.
    assert np.median(skewed.distances_m()[front]) < 0.0


def test_invalid_inputs_are_rejected(sim_geom: LidarGeometry) -> None:
    tsdf = LocalTsdf(TsdfConfig(grid_shape_xyz=SMALL))
    good = np.ones((sim_geom.rows, sim_geom.columns), dtype=np.float32)
    with pytest.raises(ValueError):
        tsdf.integrate(good[:, :10], sim_geom, np.zeros(3), IDENTITY_Q)
    with pytest.raises(ValueError):
        tsdf.integrate(good, sim_geom, np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError):
        tsdf.integrate(good, sim_geom, np.array([np.nan, 0, 0]), IDENTITY_Q)
    with pytest.raises(ValueError):
        tsdf.integrate(good, sim_geom, np.zeros(3), IDENTITY_Q, np.zeros((sim_geom.columns, 3)), None)
    with pytest.raises(ValueError):
        tsdf.recenter([0.0, np.inf, 0.0])
    assert np.all(tsdf.weights() == 0)


def test_float64_and_strided_range_images_are_accepted(sim_geom: LidarGeometry) -> None:
    ranges = np.random.default_rng(0).uniform(0.5, 5.0, (sim_geom.rows, 2 * sim_geom.columns))
    a, b = LocalTsdf(TsdfConfig(grid_shape_xyz=SMALL)), LocalTsdf(TsdfConfig(grid_shape_xyz=SMALL))
    strided = ranges[:, ::2]
    a.integrate(strided, sim_geom, np.zeros(3), IDENTITY_Q)
    b.integrate(np.ascontiguousarray(strided, dtype=np.float32), sim_geom, np.zeros(3), IDENTITY_Q)
    np.testing.assert_array_equal(a.distances_m(), b.distances_m())


# ---------------------------------------------------------------------- occupancy


def test_binarize_follows_the_thesis_rule() -> None:
    d = np.array([[[-0.8, 0.0, 0.0999, 0.1, 0.5, np.nan, 0.5]]], dtype=np.float32)
    w = np.array([[[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0]]], dtype=np.float32)
    # below threshold -> 1 (surface, behind it), at/above -> 0, NaN -> 1 (never free), weight 0 -> 1.
    assert binarize(d, w).tolist() == [[[1, 1, 1, 0, 0, 1, 1]]]
    out = np.empty_like(d, dtype=np.uint8)
    assert binarize(d, w, 0.6, out=out) is out and out.tolist() == [[[1, 1, 1, 1, 1, 1, 1]]]
    with pytest.raises(ValueError):
        binarize(d, w[..., :3])
    with pytest.raises(ValueError):
        binarize(d, w, out=np.empty(d.shape, dtype=np.float32))
