"""Tests of the onboard state estimator: latency-compensated prediction, staleness, pose history, clocks."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from onboard.estimation import (
    ClockOffsetEstimator,
    EstimatorConfig,
    StateEstimator,
    quat_slerp,
)
from onboard.messages import AttitudeSample, LidarScan, PositionSample

# The autopilot booted 1000 s after this computer's monotonic clock started counting.
CLOCK_OFFSET_S = 1000.0
VELOCITY_ENU_M_S = np.array([1.0, -0.5, 0.2])
START_ENU_M = np.array([2.0, 3.0, 1.5])


def _true_position(remote_s: float) -> np.ndarray:
    return START_ENU_M + VELOCITY_ENU_M_S * remote_s


def _quat_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.concatenate(([math.cos(angle_rad / 2)], math.sin(angle_rad / 2) * axis))


def _hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-12) -> bool:
    return bool(np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol))


def _attitude(
    remote_s: float, local_s: float, q: npt.ArrayLike | None = None, rates: npt.ArrayLike = (0.0, 0.0, 0.0)
) -> AttitudeSample:
    return AttitudeSample(
        time_s=remote_s,
        received_monotonic_s=local_s,
        quat_enu_flu=np.array([1.0, 0.0, 0.0, 0.0]) if q is None else np.asarray(q, dtype=float),
        rates_flu_rad_s=np.asarray(rates, dtype=float),
    )


def _position(
    remote_s: float,
    local_s: float,
    pos: npt.ArrayLike,
    vel: npt.ArrayLike,
    source: str = "LOCAL_POSITION_NED",
) -> PositionSample:
    return PositionSample(
        remote_s, local_s, np.asarray(pos, dtype=float), np.asarray(vel, dtype=float), source
    )


def test_prediction_at_50hz_beats_the_30hz_delayed_measurements() -> None:
    rng = np.random.default_rng(42)
    sigma_p, sigma_v = 0.05, 0.1
    est = StateEstimator(EstimatorConfig(position_sigma_m=sigma_p, velocity_sigma_m_s=sigma_v))
    # 30 Hz measurements and 50 Hz attitude, each delivered 2..17 ms after it was taken (transport + jitter).
    events: list[tuple[float, str, float]] = []
    for k in range(int(6.0 * 30)):
        t = 0.5 + k / 30.0
        events.append((t + CLOCK_OFFSET_S + 0.002 + 0.015 * rng.random(), "pos", t))
    for k in range(int(6.0 * 50)):
        t = 0.5 + k / 50.0
        events.append((t + CLOCK_OFFSET_S + 0.002 + 0.015 * rng.random(), "att", t))
    events.sort()

    errors, naive_errors, velocity_errors = [], [], []
    last_measured = None
    i = 0
    for k in range(int(5.5 * 50)):
        tick_local = CLOCK_OFFSET_S + 0.52 + k / 50.0
        while i < len(events) and events[i][0] <= tick_local:
            recv, kind, t = events[i]
            if kind == "pos":
                z_pos = _true_position(t) + rng.normal(0.0, sigma_p, 3)
                z_vel = VELOCITY_ENU_M_S + rng.normal(0.0, sigma_v, 3)
                assert est.add_position(_position(t, recv, z_pos, z_vel))
                last_measured = z_pos
            else:
                assert est.add_attitude(_attitude(t, recv))
            i += 1
        state = est.predict(tick_local)
        if tick_local - CLOCK_OFFSET_S < 1.5:  # let the filter converge for one second
            continue
        assert state.valid
        assert 0.0 <= state.age_s <= 0.06
        truth = _true_position(tick_local - CLOCK_OFFSET_S)
        errors.append(state.position_enu_m - truth)
        naive_errors.append(last_measured - truth)
        velocity_errors.append(state.velocity_enu_m_s - VELOCITY_ENU_M_S)

    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    naive_rms = np.sqrt(np.mean(np.square(naive_errors), axis=0))
    assert np.all(rms < sigma_p), rms
    assert np.all(rms < naive_rms), (rms, naive_rms)
    assert np.all(np.sqrt(np.mean(np.square(velocity_errors), axis=0)) < sigma_v)
    assert est.stats.position_updates > 150 and est.stats.resets == 0
    assert est.autopilot_clock.offset_s == pytest.approx(CLOCK_OFFSET_S + 0.002, abs=0.002)


def test_staleness_flag() -> None:
    est = StateEstimator()
    fresh = est.predict(5.0)
    assert not fresh.valid and math.isinf(fresh.age_s)
    assert np.all(np.isfinite(fresh.position_enu_m))
    for k in range(10):
        t = k * 0.033
        est.add_attitude(_attitude(t, t + 100.0))
        est.add_position(_position(t, t + 100.0, _true_position(t), VELOCITY_ENU_M_S))
    last_local = 9 * 0.033 + 100.0
    assert est.predict(last_local + 0.15).valid
    stale = est.predict(last_local + 0.25)
    assert not stale.valid and stale.age_s == pytest.approx(0.25)
    # The extrapolation stops at the staleness limit rather than running away.
    np.testing.assert_allclose(stale.position_enu_m, _true_position(9 * 0.033 + 0.2), atol=1e-6)
    # Position fresh but attitude stale: still invalid.
    est.add_position(_position(1.0, 101.0, _true_position(1.0), VELOCITY_ENU_M_S))
    assert not est.predict(101.01).valid


def test_nan_measurements_are_rejected() -> None:
    est = StateEstimator()
    est.add_attitude(_attitude(0.0, 50.0))
    assert est.add_position(_position(0.0, 50.0, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]))
    before = est.predict(50.01)
    assert not est.add_position(_position(0.02, 50.02, [math.nan, 2.0, 3.0], [0.0, 0.0, 0.0]))
    assert not est.add_position(_position(0.03, 50.03, [1.0, 2.0, 3.0], [0.0, math.inf, 0.0]))
    assert not est.add_position(_position(math.nan, 50.03, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]))
    assert not est.add_attitude(_attitude(0.02, 50.02, q=[math.nan, 0.0, 0.0, 1.0]))
    assert est.stats.non_finite == 4
    after = est.predict(50.01)
    np.testing.assert_array_equal(before.position_enu_m, after.position_enu_m)
    assert after.valid and np.all(np.isfinite(after.position_enu_m))


def test_out_of_order_other_source_and_jumps() -> None:
    est = StateEstimator()
    est.add_attitude(_attitude(0.0, 10.0))
    assert est.add_position(_position(1.0, 11.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    assert not est.add_position(_position(0.99, 11.01, [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    assert est.stats.out_of_order == 1
    assert not est.add_position(_position(1.02, 11.02, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], source="ODOMETRY"))
    assert est.stats.other_source == 1
    # The autopilot's estimate jumps 3 m (an EKF reset): followed at once instead of being averaged in.
    assert est.add_position(_position(1.033, 11.033, [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    assert est.stats.resets == 1
    est.add_attitude(_attitude(1.033, 11.033))
    np.testing.assert_allclose(est.predict(11.04).position_enu_m, [3.0, 0.0, 0.0], atol=1e-6)


def test_pose_at_interpolates_a_known_rotation_exactly() -> None:
    est = StateEstimator()
    q0 = _quat_axis_angle(np.array([0.3, -0.2, 1.0]), 0.7)
    axis_body = np.array([0.2, 0.5, -1.0])
    omega = 0.8  # rad/s about a fixed body axis: q(t) = q0 * exp(omega t axis / 2)
    rates = omega * axis_body / np.linalg.norm(axis_body)

    def q_true(t: float) -> np.ndarray:
        return _hamilton(q0, _quat_axis_angle(axis_body, omega * t))

    latency = 0.004
    for k in range(60):
        t = k * 0.02
        est.add_attitude(_attitude(t, t + CLOCK_OFFSET_S + latency, q_true(t), rates))
        if k % 2 == 0:  # noise-free straight-line positions at 25 Hz
            est.add_position(_position(t, t + CLOCK_OFFSET_S + latency, _true_position(t), VELOCITY_ENU_M_S))
    offset = CLOCK_OFFSET_S + latency
    assert est.autopilot_clock.offset_s == pytest.approx(offset, abs=1e-9)
    for t in (0.3, 0.3071, 0.5555, 1.07, 1.1):
        pose = est.pose_at(t + offset)
        assert pose is not None
        position, quat = pose
        assert _same_rotation(quat, q_true(t), atol=1e-9), (t, quat, q_true(t))
        np.testing.assert_allclose(position, _true_position(t), atol=1e-9)
    # After the newest sample: propagated with the body rates (exact for a constant rate).
    pose = est.pose_at(1.18 + 0.03 + offset)
    assert pose is not None and _same_rotation(pose[1], q_true(1.21), atol=1e-9)
    np.testing.assert_allclose(pose[0], _true_position(1.21), atol=1e-6)
    # Outside the history: no pose.
    assert est.pose_at(-1.0 + offset) is None
    assert est.pose_at(5.0 + offset) is None
    # The vectorised form gives the same answers.
    times = np.array([0.3, 0.5555, -1.0, 1.07]) + offset
    positions, quats, valid = est.poses_at(times)
    assert valid.tolist() == [True, True, False, True]
    assert _same_rotation(quats[3], q_true(1.07), atol=1e-9)
    np.testing.assert_allclose(positions[1], _true_position(0.5555), atol=1e-9)


def test_history_is_bounded_in_time() -> None:
    est = StateEstimator(EstimatorConfig(history_s=2.0))
    for k in range(500):  # 10 s at 50 Hz
        t = k * 0.02
        est.add_attitude(_attitude(t, t + 1.0))
        est.add_position(_position(t, t + 1.0, _true_position(t), VELOCITY_ENU_M_S))
    newest_local = 499 * 0.02 + 1.0
    assert est.pose_at(newest_local - 1.5) is not None
    assert est.pose_at(newest_local - 2.5) is None
    assert est._attitude_history.times.shape[0] <= 102
    assert est._position_history.times.shape[0] <= 102


def test_slerp_endpoints_and_shorter_arc() -> None:
    a = _quat_axis_angle(np.array([0.0, 0.0, 1.0]), 0.2)
    b = -_quat_axis_angle(np.array([0.0, 0.0, 1.0]), 0.6)  # same as +, opposite sign
    assert _same_rotation(quat_slerp(a, b, 0.0), a)
    assert _same_rotation(quat_slerp(a, b, 1.0), b)
    assert _same_rotation(quat_slerp(a, b, 0.5), _quat_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4))
    assert _same_rotation(quat_slerp(a, a, 0.3), a)


def test_clock_offset_estimator() -> None:
    rng = np.random.default_rng(0)
    clock = ClockOffsetEstimator(window_s=2.0)
    assert not clock.valid and math.isnan(clock.offset_s)
    for k in range(200):
        remote = 3.0 + k * 0.01
        clock.update(remote, remote + 50.0 + 0.001 + rng.exponential(0.01))
    assert clock.offset_s == pytest.approx(50.001, abs=0.001)
    assert clock.to_local(4.0) == pytest.approx(54.001, abs=0.001)
    clock.update(math.nan, 1.0)  # ignored
    # The autopilot reboots: its clock starts again near zero.
    clock.update(0.1, 60.0)
    assert clock.resets == 1 and clock.offset_s == pytest.approx(59.9)


def _scan(first_ns: int, received_s: float) -> LidarScan:
    ts = first_ns + np.arange(512, dtype=np.int64) * 195_312
    return LidarScan(1, ts, np.zeros((4, 512), dtype=np.float32), received_s)


def test_lidar_time_mapping() -> None:
    # A real sensor: its own clock (here: 5000 s of PTP time), learnt from the scans' receive times.
    est = StateEstimator()
    for k in range(20):
        first_ns = 5_000_000_000_000 + k * 100_000_000
        last_s = (first_ns + 511 * 195_312) * 1e-9
        est.observe_lidar_scan(_scan(first_ns, last_s - 4900.0 + 0.0005 + 0.002 * (k % 3)))
    local = est.lidar_time_to_local([5_000_500_000_000])
    assert local[0] == pytest.approx(5000.5 - 4900.0 + 0.0005, abs=1e-6)

    # SITL: LiDAR stamps are the autopilot's boot clock; the autopilot offset maps them.
    sitl = StateEstimator(EstimatorConfig(lidar_clock="autopilot"))
    sitl.add_attitude(_attitude(2.0, 2.0 + CLOCK_OFFSET_S + 0.001))
    sitl.observe_lidar_scan(_scan(1_900_000_000, 999.0))  # ignored in this mode
    np.testing.assert_allclose(
        sitl.lidar_time_to_local(np.array([2_100_000_000])), [2.1 + CLOCK_OFFSET_S + 0.001]
    )


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="stale_after_s"):
        EstimatorConfig(stale_after_s=0.0)
    with pytest.raises(ValueError, match="lidar_clock"):
        EstimatorConfig(lidar_clock="gps")  # type: ignore[arg-type]


def test_process_noise_matches_filterpy() -> None:
    from filterpy.common import Q_continuous_white_noise

    est = StateEstimator(EstimatorConfig(jerk_psd_m2_s5=7.0))
    for dt in (0.001, 0.02, 0.0333, 0.4):
        f, q = est._f_q(dt)
        np.testing.assert_allclose(q, Q_continuous_white_noise(3, dt, 7.0, block_size=3), rtol=1e-12, atol=0)
        np.testing.assert_allclose(
            f @ np.array([1, 2, 3, 0, 0, 0, 0, 0, 0.0]),
            [1 + 2 * dt + 1.5 * dt * dt, 2 + 3 * dt, 3, 0, 0, 0, 0, 0, 0],
        )
