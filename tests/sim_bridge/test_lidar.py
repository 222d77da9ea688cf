"""Tests of the simulated Ouster OS1: metadata, packets decoded by ouster-sdk, geometry, timing and noise.

The expected values come from the scene written here (a wall face at a known y, a sphere of known centre and
radius, the floor at z = 0, open sky) and from ouster-sdk decoding the packets, never from the simulator's own
intermediate numbers.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt
import ouster.sdk.core as core
import pytest

from sim_bridge.lidar import (
    CasterName,
    LidarConfig,
    LidarUdpSender,
    SimLidarFrame,
    SimulatedOusterLidar,
    make_sensor_info,
    metadata_json,
    write_metadata,
)

WALL_Y_M = 3.0  # the wall's face towards the sensor
WALL_TOP_M = 2.0
BALL_CENTRE_ENU_M = np.array([-3.0, -2.0, 1.0])
BALL_RADIUS_M = 0.5
SENSOR_HEIGHT_M = 1.05  # body at 1 m, site 5 cm above it
STEP_NS = 1_000_000

_SCENE_XML = f"""
<mujoco model="lidar_test">
  <option timestep="0.001" gravity="0 0 0"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <geom name="wall" type="box" pos="0 {WALL_Y_M + 0.1} {WALL_TOP_M / 2}" size="20 0.1 {WALL_TOP_M / 2}"/>
    <geom name="ball" type="sphere" pos="{BALL_CENTRE_ENU_M[0]} {BALL_CENTRE_ENU_M[1]} {BALL_CENTRE_ENU_M[2]}"
          size="{BALL_RADIUS_M}"/>
    <body name="vehicle" pos="0 0 1">
      <freejoint/>
      <geom name="hull" type="box" size="0.1 0.1 0.03" mass="1" contype="0" conaffinity="0"/>
      <site name="lidar" pos="0 0 0.05"/>
    </body>
  </worldbody>
</mujoco>
"""

FloatArray = npt.NDArray[np.float64]

# Every test below runs against both ray casters: the analytic one must be indistinguishable from mj_multiRay.
_CASTER: list[CasterName] = ["mujoco"]


@pytest.fixture(autouse=True, params=["analytic", "mujoco"])
def caster(request: pytest.FixtureRequest) -> CasterName:
    _CASTER[0] = request.param
    return _CASTER[0]


def _make_lidar(*args: Any, **kwargs: Any) -> SimulatedOusterLidar:
    lidar = SimulatedOusterLidar(*args, caster=_CASTER[0], **kwargs)
    assert lidar.caster_name == _CASTER[0]
    return lidar


def _scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(_SCENE_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _quat_yaw(yaw_rad: float) -> FloatArray:
    return np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])


def _set_body_pose(
    model: mujoco.MjModel, data: mujoco.MjData, pos_enu_m: FloatArray, quat: FloatArray
) -> None:
    data.qpos[:3] = pos_enu_m
    data.qpos[3:7] = quat
    mujoco.mj_kinematics(model, data)


def _drive(
    lidar: SimulatedOusterLidar,
    steps: int,
    pose_at: Callable[[int], tuple[FloatArray, FloatArray]] | None = None,
    model: mujoco.MjModel | None = None,
    data: mujoco.MjData | None = None,
) -> list[bytes]:
    """Calls advance every 1 ms of sim time from t = 0, optionally moving the body kinematically first."""
    payloads: list[bytes] = []
    for i in range(steps):
        t_ns = i * STEP_NS
        if pose_at is not None:
            assert model is not None and data is not None
            _set_body_pose(model, data, *pose_at(t_ns))
        payloads += lidar.advance(t_ns)
    return payloads


def _decode(info: core.SensorInfo, payloads: list[bytes]) -> list[core.LidarFrame]:
    """Decodes raw UDP payloads as a client would: bytes -> LidarPacket -> FrameBatcher -> LidarFrame."""
    pf = core.PacketFormat(info)
    batcher = core.FrameBatcher(info)
    frame = core.LidarFrame(info)
    frames = []
    for payload in payloads:
        packet = core.LidarPacket(pf)
        assert packet.buf.size == len(payload)
        packet.buf[:] = np.frombuffer(payload, dtype=np.uint8)
        if batcher.batch(packet, frame):
            frames.append(core.LidarFrame(frame))
    return frames


def _world_points(
    info: core.SensorInfo, range_mm: npt.NDArray[np.uint32], pos: FloatArray, quat: FloatArray
) -> FloatArray:
    """XYZLut points of a staggered range image, moved into the world by the sensor pose."""
    points_sensor = core.XYZLut(info)(range_mm)
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, quat)
    return np.asarray(points_sensor @ rot.reshape(3, 3).T + pos)


def _static_lidar(
    config: LidarConfig, seed: int = 0, emit_packets: bool = True, yaw_rad: float = 0.0
) -> tuple[SimulatedOusterLidar, mujoco.MjModel, mujoco.MjData]:
    model, data = _scene()
    _set_body_pose(model, data, np.array([0.0, 0.0, 1.0]), _quat_yaw(yaw_rad))
    lidar = _make_lidar(model, data, config, rng=np.random.default_rng(seed), emit_packets=emit_packets)
    return lidar, model, data


# ------------------------------------------------------------------------------------------------ config


def test_config_defaults_match_the_thesis_sensor() -> None:
    cfg = LidarConfig()
    assert (cfg.beams, cfg.columns, cfg.rate_hz) == (64, 512, 10)
    assert cfg.packets_per_frame == 32
    assert cfg.frame_period_ns == 100_000_000
    altitudes = cfg.altitude_angles_deg()
    assert altitudes[0] == pytest.approx(22.5) and altitudes[-1] == pytest.approx(-22.5)
    assert np.allclose(np.diff(altitudes), -45.0 / 63.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"beams": 60},
        {"columns": 500},
        {"rate_hz": 15},
        {"columns_per_packet": 3},
        {"altitude_max_deg": -30.0},
        {"azimuth_offsets_deg": (1.0, 2.0, 3.0)},
        {"azimuth_offsets_deg": ()},
        {"max_range_m": 2000.0},
        {"min_range_m": -0.1},
        {"min_range_m": 200.0},
        {"range_noise_sigma_m": -0.01},
        {"range_noise_sigma_m": float("nan")},
        {"dropout_prob": 1.0},
        {"udp_profile": "RNG15_RFL8_NIR8"},
        {"udp_port_lidar": 0},
        {"initial_frame_id": 65536},
    ],
)
def test_config_rejects_impossible_values(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        LidarConfig(**kwargs)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- metadata


def test_metadata_round_trips_through_sensor_info(tmp_path: Path) -> None:
    info = make_sensor_info(LidarConfig())
    parsed = core.SensorInfo(metadata_json(info))
    assert parsed == info
    path = write_metadata(tmp_path / "os1.json", info)
    assert core.SensorInfo(path.read_text()) == info
    assert sorted(p.name for p in tmp_path.iterdir()) == ["os1.json"]  # no temporary file left behind
    # The simulator's default destination is out/, which a fresh clone does not have.
    nested = write_metadata(tmp_path / "out" / "demo" / "os1.json", info)
    assert core.SensorInfo(nested.read_text()) == info

    assert parsed.prod_line == "OS-1-64"
    assert (parsed.h, parsed.w) == (64, 512)
    assert parsed.format.udp_profile_lidar == core.UDPProfileLidar.LEGACY
    assert parsed.format.columns_per_packet == 16
    assert parsed.format.fps == 10
    assert parsed.config.udp_port_lidar == 7502
    altitudes = np.array(parsed.beam_altitude_angles)
    assert altitudes.max() == pytest.approx(22.5) and altitudes.min() == pytest.approx(-22.5)
    assert np.allclose(np.diff(altitudes), -45.0 / 63.0)
    expected_lidar_to_sensor = np.array(
        [[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 36.18], [0.0, 0.0, 0.0, 1.0]]
    )
    assert np.allclose(parsed.lidar_to_sensor_transform, expected_lidar_to_sensor)
    assert parsed.lidar_origin_to_beam_origin_mm == pytest.approx(15.806)
    assert parsed.beam_to_lidar_transform[0, 3] == pytest.approx(15.806)


def test_pixel_shift_matches_sdk_design_values_and_destaggers_azimuths() -> None:
    info = make_sensor_info(LidarConfig())
    sdk_default = core.SensorInfo.from_default(core.LidarMode("512x10"))
    # Same azimuth pattern as the SDK's OS-1-64 design values, so the same destagger shifts.
    assert list(info.format.pixel_shift_by_row) == list(sdk_default.format.pixel_shift_by_row)
    # After destaggering, all rows of a column look in the same direction (within half a column).
    directions = core.XYZLut(info)(np.full((64, 512), 10_000, dtype=np.uint32))
    azimuth = np.arctan2(core.destagger(info, directions[..., 1]), core.destagger(info, directions[..., 0]))
    spread = np.angle(np.exp(1j * (azimuth - azimuth[0:1, :])))
    assert np.abs(spread).max() < 0.5 * 2 * math.pi / 512


# ------------------------------------------------------------------------------------------ packets/wire


def test_packets_decode_with_ouster_sdk_into_the_simulated_ranges() -> None:
    lidar, _, _ = _static_lidar(LidarConfig())
    payloads = _drive(lidar, steps=301)  # frames 0, 1, 2 complete at 100, 200, 300 ms
    sim_frames = lidar.completed_frames()
    assert [f.frame_id for f in sim_frames] == [0, 1, 2]
    assert len(payloads) == 3 * 32
    assert all(len(p) == 12_608 for p in payloads)

    client_info = core.SensorInfo(lidar.metadata_json())  # a client knows only the metadata JSON
    pf = core.PacketFormat(client_info)
    assert pf.lidar_packet_size == 12_608
    decoded = _decode(client_info, payloads)
    # FrameBatcher hands a frame over when the next frame's packets arrive: frames 0 and 1 here.
    assert [f.frame_id for f in decoded] == [0, 1]
    for got, sim in zip(decoded, sim_frames, strict=False):
        assert got.complete()
        assert np.array_equal(got.field(core.ChanField.RANGE), sim.range_mm)
        assert np.array_equal(got.timestamp, sim.timestamps_ns)
        assert np.array_equal(got.measurement_id, np.arange(512))
        assert np.all(got.status == 0xFFFFFFFF)
        assert np.all(got.field(core.ChanField.REFLECTIVITY)[sim.range_mm > 0] > 0)
    # Column timestamps: 10 Hz, 512 columns, in sim-time ns.
    assert sim_frames[1].timestamps_ns[0] == 100_000_000
    assert np.allclose(np.diff(sim_frames[1].timestamps_ns.astype(np.float64)), 1e8 / 512, atol=1.0)
    # Every packet carries its frame id; packets of one frame are contiguous.
    ids = [pf.frame_id(np.frombuffer(p, dtype=np.uint8)) for p in payloads]
    assert ids == [0] * 32 + [1] * 32 + [2] * 32


def test_rng19_profile_packets_decode_too() -> None:
    lidar, _, _ = _static_lidar(LidarConfig(udp_profile="RNG19_RFL8_SIG16_NIR16"))
    payloads = _drive(lidar, steps=201)
    sim = lidar.completed_frames()[0]
    client_info = core.SensorInfo(lidar.metadata_json())
    assert all(len(p) == 12_544 for p in payloads)  # 32 B header + 16 x 780 B columns + 32 B footer
    pf = core.PacketFormat(client_info)
    assert pf.prod_sn(np.frombuffer(payloads[0], dtype=np.uint8)) == LidarConfig().serial_number
    decoded = _decode(client_info, payloads)[0]
    assert decoded.frame_id == sim.frame_id
    assert np.array_equal(decoded.field(core.ChanField.RANGE), sim.range_mm)
    assert np.array_equal(decoded.measurement_id, np.arange(512))


def test_packets_are_released_at_their_own_time() -> None:
    lidar, _, _ = _static_lidar(LidarConfig())
    released_at: list[int] = []
    for i in range(101):
        released_at += [i] * len(lidar.advance(i * STEP_NS))
    # Packet k ends at (k + 1) * 3.125 ms; the first call at or after that releases it.
    expected = [math.ceil((k + 1) * 3.125) for k in range(32)]
    assert released_at == expected


def test_destaggered_ranges_match_the_wire_image() -> None:
    lidar, _, _ = _static_lidar(LidarConfig(), emit_packets=False)
    _drive(lidar, steps=101)
    (frame,) = lidar.completed_frames()
    expected_m = core.destagger(lidar.info, frame.range_mm).astype(np.float64) / 1000.0
    assert frame.range_m_destaggered.dtype == np.float32
    assert np.allclose(frame.range_m_destaggered, expected_m, atol=1e-6)


# -------------------------------------------------------------------------------------------- geometry


def _decoded_world_points(yaw_rad: float, config: LidarConfig) -> tuple[FloatArray, SimLidarFrame]:
    lidar, _, _ = _static_lidar(config, yaw_rad=yaw_rad)
    payloads = _drive(lidar, steps=201)
    client_info = core.SensorInfo(lidar.metadata_json())
    decoded = _decode(client_info, payloads)[0]
    sim = lidar.completed_frames()[0]
    points = _world_points(
        client_info, decoded.field(core.ChanField.RANGE), sim.position_enu_m_first, sim.quat_enu_sensor_first
    )
    return points, sim


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0])
def test_xyzlut_points_land_on_the_known_surfaces(yaw_deg: float) -> None:
    sigma = 0.015
    points, sim = _decoded_world_points(math.radians(yaw_deg), LidarConfig(range_noise_sigma_m=sigma))
    assert np.allclose(sim.position_enu_m_first, [0.0, 0.0, SENSOR_HEIGHT_M])
    returned = sim.range_mm > 0
    pts = points[returned]

    on_wall = (pts[:, 1] > WALL_Y_M - 0.5) & (pts[:, 2] > 0.1) & (pts[:, 2] < WALL_TOP_M - 0.1)
    wall_residual = pts[on_wall, 1] - WALL_Y_M
    assert on_wall.sum() > 2000
    # The beam-origin offset (15.8 mm) must be in the ranges: an unbiased mean, and along each ray a Gaussian
    # spread of sigma (the noise is on range, so its component across the wall shrinks with the incidence).
    assert abs(wall_residual.mean()) < 0.002
    ray = pts[on_wall] - sim.position_enu_m_first
    cos_incidence = ray[:, 1] / np.linalg.norm(ray, axis=1)
    head_on = cos_incidence > 0.5
    assert head_on.sum() > 500
    assert (wall_residual[head_on] / cos_incidence[head_on]).std() == pytest.approx(sigma, rel=0.1)
    assert np.abs(wall_residual).max() < 6 * sigma + 0.002

    near_ball = (np.linalg.norm(pts - BALL_CENTRE_ENU_M, axis=1) < 1.0) & (pts[:, 2] > 0.1)
    ball_residual = np.linalg.norm(pts[near_ball] - BALL_CENTRE_ENU_M, axis=1) - BALL_RADIUS_M
    assert near_ball.sum() > 50
    assert abs(ball_residual.mean()) < 0.004
    assert np.abs(ball_residual).max() < 6 * sigma + 0.003

    on_floor = (pts[:, 2] < 0.5) & ~near_ball & (pts[:, 1] < WALL_Y_M - 0.5)
    assert on_floor.sum() > 2000
    assert np.abs(pts[on_floor, 2]).max() < 6 * sigma + 0.002


def test_no_return_and_out_of_range_pixels_are_zero() -> None:
    lidar, _, _ = _static_lidar(LidarConfig(dropout_prob=0.0, range_noise_sigma_m=0.0))
    _drive(lidar, steps=101)
    (frame,) = lidar.completed_frames()
    directions = core.XYZLut(lidar.info)(np.full((64, 512), 10_000, dtype=np.uint32))
    altitude_deg = np.degrees(np.arcsin(directions[..., 2] / np.linalg.norm(directions, axis=2)))
    away = directions[..., 1] < -0.5 * np.linalg.norm(directions[..., :2], axis=2)  # facing -y, wall behind
    clear_of_ball = (
        np.degrees(
            np.arccos(
                np.clip(
                    np.einsum("ijk,k->ij", directions, BALL_CENTRE_ENU_M - [0, 0, SENSOR_HEIGHT_M])
                    / np.linalg.norm(directions, axis=2)
                    / np.linalg.norm(BALL_CENTRE_ENU_M - [0, 0, SENSOR_HEIGHT_M]),
                    -1.0,
                    1.0,
                )
            )
        )
        > 20.0
    )
    sky = away & clear_of_ball & (altitude_deg > 1.0)
    assert sky.sum() > 1000 and np.all(frame.range_mm[sky] == 0)
    # The floor is beyond 120 m for beams just below the horizon: reported as no return.
    floor_distance_m = SENSOR_HEIGHT_M / np.sin(np.radians(np.maximum(-altitude_deg, 1e-3)))
    far_floor = away & clear_of_ball & (altitude_deg < 0) & (floor_distance_m > 125.0)
    near_floor = away & clear_of_ball & (altitude_deg < 0) & (floor_distance_m < 110.0)
    assert far_floor.sum() > 50 and np.all(frame.range_mm[far_floor] == 0)
    assert near_floor.sum() > 1000 and np.all(frame.range_mm[near_floor] > 0)


def test_returns_closer_than_min_range_are_zero() -> None:
    cfg = LidarConfig(min_range_m=0.3, dropout_prob=0.0, range_noise_sigma_m=0.0)
    model, data = _scene()
    sensor_y_m = WALL_Y_M - 0.2
    _set_body_pose(model, data, np.array([0.0, sensor_y_m, 1.0]), _quat_yaw(0.0))
    lidar = _make_lidar(model, data, cfg, rng=np.random.default_rng(0))
    _drive(lidar, steps=101)
    (frame,) = lidar.completed_frames()
    directions = core.XYZLut(lidar.info)(np.full((64, 512), 10_000, dtype=np.uint32))
    unit = directions / np.linalg.norm(directions, axis=2, keepdims=True)
    with np.errstate(divide="ignore"):
        wall_distance_m = np.where(unit[..., 1] > 0.05, 0.2 / unit[..., 1], np.inf)
    hits_wall_face = (wall_distance_m * unit[..., 2] + SENSOR_HEIGHT_M) < WALL_TOP_M - 0.05
    assert np.all(frame.range_mm[(wall_distance_m < 0.26) & hits_wall_face] == 0)
    too_near = (wall_distance_m > 0.34) & (wall_distance_m < 1.0) & hits_wall_face
    assert too_near.sum() > 100 and np.all(frame.range_mm[too_near] > 0)


def test_dropouts_happen_at_the_configured_rate() -> None:
    lidar, _, _ = _static_lidar(LidarConfig(dropout_prob=0.3), emit_packets=False)
    reference, _, _ = _static_lidar(LidarConfig(dropout_prob=0.0), emit_packets=False)
    _drive(lidar, steps=101)
    _drive(reference, steps=101)
    returned = reference.completed_frames()[0].range_mm > 0
    dropped = lidar.completed_frames()[0].range_mm[returned] == 0
    assert dropped.mean() == pytest.approx(0.3, abs=0.02)


# ------------------------------------------------------------------------------------------ timing


def test_rolling_shutter_columns_see_the_wall_at_their_own_time() -> None:
    """The body flies at 5 m/s towards the wall under mj_step: later columns see the wall nearer."""
    speed_m_s = 5.0
    model, data = _scene()
    data.qvel[1] = speed_m_s
    lidar = _make_lidar(model, data, LidarConfig(), rng=np.random.default_rng(3), update_kinematics=True)
    payloads: list[bytes] = []
    for _ in range(201):
        payloads += lidar.advance(round(data.time * 1e9))
        mujoco.mj_step(model, data)
    sim = lidar.completed_frames()[0]
    # Poses were sampled when each packet was cast: y = v * t.
    assert np.allclose(sim.packet_position_enu_m[:, 1], speed_m_s * sim.packet_time_ns * 1e-9, atol=1e-6)
    frame_ms = (sim.packet_time_ns - sim.packet_time_ns[0]) * 1e-6
    assert frame_ms[-1] == pytest.approx(96.875, abs=1.0)  # first and last packets' mid-times

    client_info = core.SensorInfo(lidar.metadata_json())
    decoded = _decode(client_info, payloads)[0]
    points_sensor = core.XYZLut(client_info)(decoded.field(core.ChanField.RANGE))
    t_col_s = np.broadcast_to(decoded.timestamp.astype(np.float64) * 1e-9, points_sensor.shape[:2])
    z_world = points_sensor[..., 2] + SENSOR_HEIGHT_M
    on_wall = (
        (decoded.field(core.ChanField.RANGE) > 0)
        & (points_sensor[..., 1] > 2.0)
        & (z_world > 0.1)
        & (z_world < WALL_TOP_M - 0.1)
    )
    assert on_wall.sum() > 2000
    # The sensor-frame distance to the wall shrinks with the column's timestamp at the flight speed.
    slope, _ = np.polyfit(t_col_s[on_wall], points_sensor[..., 1][on_wall], 1)
    assert slope == pytest.approx(-speed_m_s, rel=0.05)
    # Corrected by the pose at each column's time, every point lands on the wall.
    y_world = points_sensor[..., 1] + speed_m_s * t_col_s
    assert np.abs(y_world[on_wall] - WALL_Y_M).max() < 6 * 0.015 + 0.01


def test_late_calls_cast_overdue_packets_and_skip_missed_frames() -> None:
    lidar, _, _ = _static_lidar(LidarConfig(initial_frame_id=65534))
    assert lidar.advance(0) == []
    payloads = lidar.advance(350_000_000)
    # Frames 0 and 1 ended more than a frame ago: skipped. Frame 2 is cast late, frame 3 up to 350 ms.
    assert lidar.stats.frames_skipped == 2
    assert len(payloads) == 32 + 16
    frames = lidar.completed_frames()
    assert [f.frame_id for f in frames] == [0]  # 65534 + 2 wraps at 65536
    assert frames[0].timestamps_ns[0] == 200_000_000
    with pytest.raises(ValueError):
        lidar.advance(349_000_000)


def test_same_seed_same_scan_other_seed_other_noise() -> None:
    def run(seed: int, emit: bool) -> tuple[list[bytes], npt.NDArray[np.uint32]]:
        lidar, _, _ = _static_lidar(LidarConfig(), seed=seed, emit_packets=emit)
        payloads = _drive(lidar, steps=101)
        return payloads, lidar.completed_frames()[0].range_mm

    payloads_a, range_a = run(7, True)
    payloads_b, range_b = run(7, True)
    _, range_c = run(8, True)
    payloads_d, range_d = run(7, False)
    assert payloads_a == payloads_b and np.array_equal(range_a, range_b)
    assert not np.array_equal(range_a, range_c)
    # Skipping the packets changes nothing else.
    assert payloads_d == [] and np.array_equal(range_a, range_d)


def test_on_frame_callback_and_bounded_queue() -> None:
    got: list[int] = []
    model, data = _scene()
    lidar = _make_lidar(
        model,
        data,
        LidarConfig(),
        rng=np.random.default_rng(0),
        emit_packets=False,
        on_frame=lambda f: got.append(f.frame_id),
        max_queued_frames=2,
    )
    _drive(lidar, steps=401)
    assert got == [0, 1, 2, 3]
    assert [f.frame_id for f in lidar.completed_frames()] == [2, 3]
    assert lidar.stats.frames_dropped == 2


def test_unknown_site_or_body_is_rejected() -> None:
    model, data = _scene()
    with pytest.raises(ValueError, match="site"):
        _make_lidar(model, data, rng=np.random.default_rng(0), site_name="nope")
    with pytest.raises(ValueError, match="body"):
        _make_lidar(model, data, rng=np.random.default_rng(0), exclude_body="nope")


# ------------------------------------------------------------------------------------------------- UDP


@pytest.mark.network
def test_udp_sender_delivers_payloads_and_never_raises() -> None:
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    port = receiver.getsockname()[1]
    lidar, _, _ = _static_lidar(LidarConfig())
    payloads = _drive(lidar, steps=101)
    try:
        with LidarUdpSender("127.0.0.1", port) as sender:
            assert sender.send_all(payloads) == 32
            received = [receiver.recv(65536) for _ in range(32)]
            assert received == payloads
            assert sender.send(b"\0" * 70_000) is False  # larger than a UDP datagram: counted, not raised
            assert sender.errors == 1 and sender.sent == 32
        assert sender.send(payloads[0]) is False and sender.errors == 2  # after close
    finally:
        receiver.close()
