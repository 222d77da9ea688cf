"""Vehicle state at the control tick, and the recent pose history that registers LiDAR columns.

Time bases. Everything the estimator returns is on ONE clock: this computer's ``time.monotonic()`` (the
control loop's clock). Producers stamp their data with their own clocks, and each gets a
``ClockOffsetEstimator`` that learns ``local = remote + offset`` from (remote stamp, local receive time)
pairs:

* the autopilot: ``time_boot_ms`` / ``time_usec`` (seconds since the autopilot booted) of every
  ATTITUDE_QUATERNION, LOCAL_POSITION_NED and ODOMETRY sample against the sample's ``received_monotonic_s``;
* the LiDAR: the last column timestamp of each complete scan (ns of the sensor clock) against the scan's
  ``received_monotonic_s`` (the scan is received when its last packet arrives). On a real OS1 that clock is
  the sensor's internal oscillator or PTP time, unrelated to the autopilot's, so it gets its own estimator
  (``lidar_clock="own"``, the default). In this project's SITL the simulated LiDAR stamps columns with sim
  time since boot, the same clock as the simulated autopilot's ``time_boot_ms``; ``lidar_clock="autopilot"``
  then reuses the autopilot offset, which 50 Hz attitude messages estimate more tightly than 10 Hz scans.

The offset is the minimum of ``local_receive - remote`` over a sliding window: transport delay is never
negative, so the least-delayed sample bounds the offset best, and delay spikes (scheduling, bursts) are
ignored. A remote clock that jumps backwards (reboot) resets the estimator. The estimate assumes both clocks
run at the same rate (crystal drift of 1e-4 moves the offset by 0.2 ms over a 2 s window); a simulator that
does not run in real time breaks that assumption.

Model. Position and velocity come from LOCAL_POSITION_NED (or ODOMETRY; one source, so the same PX4 estimate
is not fused twice) at ~30 Hz, with latency. A filterpy ``KalmanFilter`` with a constant-acceleration
(white-jerk) model per world axis is updated at each measurement's own (mapped) time and extrapolated, without
being changed, to the tick time (50 Hz). Attitude is the newest ATTITUDE_QUATERNION propagated with its body
rates to the tick time.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import numpy.typing as npt
from filterpy.kalman import KalmanFilter

from onboard import frames
from onboard.messages import AttitudeSample, LidarScan, PositionSample

__all__ = [
    "ClockOffsetEstimator",
    "EstimatedState",
    "EstimatorConfig",
    "EstimatorStats",
    "StateEstimator",
    "quat_slerp",
]

FloatArray = npt.NDArray[np.float64]

_NS_TO_S: Final = 1e-9
_IDENTITY_QUAT: Final = (1.0, 0.0, 0.0, 0.0)
# Entries kept per history, beyond which the oldest are dropped whatever their age (bounds memory and time if
# a producer streams far faster than expected).
_MAX_HISTORY_ENTRIES: Final = 1024


def quat_slerp(q0: npt.ArrayLike, q1: npt.ArrayLike, u: npt.ArrayLike) -> FloatArray:
    """Spherical linear interpolation between unit quaternions, vectorised.

    Args:
        q0: (N, 4) or (4,) start quaternions (w, x, y, z).
        q1: (N, 4) or (4,) end quaternions.
        u: (N,) or scalar fraction in [0, 1] (0 gives q0, 1 gives q1).

    Returns:
        (N, 4) (or (4,) for scalar inputs) unit quaternions along the shorter arc.
    """
    a = np.atleast_2d(np.asarray(q0, dtype=np.float64))
    b = np.atleast_2d(np.asarray(q1, dtype=np.float64)).copy()
    t = np.atleast_1d(np.asarray(u, dtype=np.float64))
    dot = np.einsum("ij,ij->i", a, b)
    # q and -q are the same rotation; interpolate along the shorter of the two arcs.
    b[dot < 0.0] *= -1.0
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    out = w0[:, None] * a + w1[:, None] * b
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    scalar = np.ndim(q0) == 1 and np.ndim(q1) == 1 and np.ndim(u) == 0
    return out[0] if scalar else out


def _quat_propagate(q_enu_flu: FloatArray, rates_flu_rad_s: FloatArray, dt_s: float) -> FloatArray:
    """Rotates an attitude by constant body rates for dt: q * exp(omega dt / 2), body rates on the right."""
    rot = rates_flu_rad_s * dt_s
    angle = float(np.linalg.norm(rot))
    if angle < 1e-12:
        return q_enu_flu.copy()
    half = 0.5 * angle
    dq = np.array([math.cos(half), *((math.sin(half) / angle) * rot)])
    return frames.quat_normalize(frames.quat_multiply(q_enu_flu, dq))


def _quat_propagate_many(q_enu_flu: FloatArray, rates_flu_rad_s: FloatArray, dt_s: FloatArray) -> FloatArray:
    """``_quat_propagate`` of one attitude for many (N,) durations; returns (N, 4)."""
    rot = dt_s[:, None] * rates_flu_rad_s[None, :]
    angle = np.linalg.norm(rot, axis=1)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as the angle -> 0; the guard only avoids 0/0.
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    dq = np.concatenate((np.cos(half)[:, None], scale[:, None] * rot), axis=1)
    w0, x0, y0, z0 = q_enu_flu
    w, x, y, z = dq.T
    out = np.stack(
        (
            w0 * w - x0 * x - y0 * y - z0 * z,
            w0 * x + x0 * w + y0 * z - z0 * y,
            w0 * y - x0 * z + y0 * w + z0 * x,
            w0 * z + x0 * y - y0 * x + z0 * w,
        ),
        axis=1,
    )
    return np.asarray(out / np.linalg.norm(out, axis=1, keepdims=True), dtype=np.float64)


class ClockOffsetEstimator:
    """Learns ``local = remote + offset`` from (remote stamp, local receive time) pairs (min-delay filter)."""

    def __init__(self, window_s: float = 2.0, backwards_reset_s: float = 1.0) -> None:
        """Creates an estimator with no samples.

        Args:
            window_s: Samples older than this (local time) no longer bound the offset, so the estimate can
                follow slow drift and an increase of the true offset within one window.
            backwards_reset_s: A remote stamp this much older than the newest one means the remote clock
                restarted; everything learnt is discarded.
        """
        if window_s <= 0.0:
            raise ValueError("window_s must be > 0")
        self._window_s = window_s
        self._backwards_reset_s = backwards_reset_s
        # Monotone deque of (local_s, offset_s) with increasing offsets: the front is the window minimum.
        self._local: deque[float] = deque()
        self._offset: deque[float] = deque()
        self._newest_remote_s = -math.inf
        self.resets = 0

    @property
    def valid(self) -> bool:
        """True once at least one sample was seen."""
        return bool(self._offset)

    @property
    def offset_s(self) -> float:
        """Current offset (local - remote, seconds); NaN before the first sample."""
        return self._offset[0] if self._offset else math.nan

    def update(self, remote_s: float, local_s: float) -> None:
        """Adds one pair; non-finite values are ignored.

        Args:
            remote_s: The producer's timestamp in seconds.
            local_s: Local monotonic time the message was received.
        """
        if not (math.isfinite(remote_s) and math.isfinite(local_s)):
            return
        if remote_s < self._newest_remote_s - self._backwards_reset_s:
            self._local.clear()
            self._offset.clear()
            self.resets += 1
            self._newest_remote_s = -math.inf
        self._newest_remote_s = max(self._newest_remote_s, remote_s)
        offset = local_s - remote_s
        # Entries with a larger offset than the new one can never be the minimum again (they expire first).
        while self._offset and self._offset[-1] >= offset:
            self._offset.pop()
            self._local.pop()
        self._offset.append(offset)
        self._local.append(local_s)
        while self._local[0] < local_s - self._window_s and len(self._local) > 1:
            self._local.popleft()
            self._offset.popleft()

    def to_local(self, remote_s: float | FloatArray) -> float | FloatArray:
        """Maps remote stamps to local time (NaN before the first sample)."""
        return remote_s + self.offset_s


class _TimeSeries:
    """Time-ordered samples of fixed width in a compacting array buffer, pruned by age."""

    def __init__(self, width: int, history_s: float) -> None:
        self._history_s = history_s
        self._t = np.empty(2 * _MAX_HISTORY_ENTRIES)
        self._v = np.empty((2 * _MAX_HISTORY_ENTRIES, width))
        self._start = 0
        self._n = 0

    def clear(self) -> None:
        self._start = 0
        self._n = 0

    @property
    def times(self) -> FloatArray:
        return self._t[self._start : self._start + self._n]

    @property
    def values(self) -> FloatArray:
        return self._v[self._start : self._start + self._n]

    def append(self, t: float, value: FloatArray) -> None:
        if self._n == _MAX_HISTORY_ENTRIES:
            self._start += 1
            self._n -= 1
        end = self._start + self._n
        if end == self._t.shape[0]:
            # Move the live block to the front: amortised O(1) per append, and the views stay contiguous.
            self._t[: self._n] = self._t[self._start : end]
            self._v[: self._n] = self._v[self._start : end]
            self._start, end = 0, self._n
        self._t[end] = t
        self._v[end] = value
        self._n += 1
        cutoff = t - self._history_s
        drop = int(np.searchsorted(self.times, cutoff, side="left"))
        drop = min(drop, self._n - 2) if self._n >= 2 else 0
        if drop > 0:
            self._start += drop
            self._n -= drop


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator parameters.

    Attributes:
        position_sigma_m: Standard deviation of a position measurement, per axis.
        velocity_sigma_m_s: Standard deviation of a velocity measurement, per axis.
        jerk_psd_m2_s5: Power spectral density of the white jerk driving the constant-acceleration model.
        initial_accel_sigma_m_s2: Prior standard deviation of the acceleration at (re)initialisation.
        stale_after_s: The estimate is invalid once the newest position (or attitude) is older than this.
        max_attitude_extrapolation_s: Body-rate propagation of the attitude is capped at this horizon.
        reinit_gap_s: A position measurement this long after the previous one re-initialises the filter
            instead of extrapolating across the gap.
        reset_nis: Normalised innovation squared (6 degrees of freedom) above which a measurement is taken
            as a jump of the autopilot's estimate (EKF reset) and the filter re-initialised on it.
        position_source: ``PositionSample.source`` to fuse (``"LOCAL_POSITION_NED"`` or ``"ODOMETRY"``).
        history_s: Length of the pose history for ``pose_at``.
        clock_window_s: Window of the autopilot clock-offset estimator.
        lidar_clock: ``"own"`` (a real sensor: the LiDAR clock gets its own offset estimator) or
            ``"autopilot"`` (SITL: LiDAR timestamps are the autopilot's boot clock).
        lidar_clock_window_s: Window of the LiDAR clock-offset estimator (scans come at only 10 Hz).
    """

    position_sigma_m: float = 0.05
    velocity_sigma_m_s: float = 0.1
    jerk_psd_m2_s5: float = 10.0
    initial_accel_sigma_m_s2: float = 5.0
    stale_after_s: float = 0.2
    max_attitude_extrapolation_s: float = 0.1
    reinit_gap_s: float = 0.5
    reset_nis: float = 1000.0
    position_source: str = "LOCAL_POSITION_NED"
    history_s: float = 2.0
    clock_window_s: float = 2.0
    lidar_clock: Literal["own", "autopilot"] = "own"
    lidar_clock_window_s: float = 5.0

    def __post_init__(self) -> None:
        """Rejects values that would make the filter meaningless."""
        positive = {
            "position_sigma_m": self.position_sigma_m,
            "velocity_sigma_m_s": self.velocity_sigma_m_s,
            "jerk_psd_m2_s5": self.jerk_psd_m2_s5,
            "initial_accel_sigma_m_s2": self.initial_accel_sigma_m_s2,
            "stale_after_s": self.stale_after_s,
            "reinit_gap_s": self.reinit_gap_s,
            "reset_nis": self.reset_nis,
            "history_s": self.history_s,
            "clock_window_s": self.clock_window_s,
            "lidar_clock_window_s": self.lidar_clock_window_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (
            math.isfinite(self.max_attitude_extrapolation_s) and self.max_attitude_extrapolation_s >= 0.0
        ):
            raise ValueError("max_attitude_extrapolation_s must be finite and >= 0")
        if self.lidar_clock not in ("own", "autopilot"):
            raise ValueError(f"lidar_clock must be 'own' or 'autopilot', got {self.lidar_clock!r}")


@dataclass(frozen=True, slots=True, eq=False)
class EstimatedState:
    """The state predicted at a control tick (local monotonic time).

    Attributes:
        position_enu_m: (3,) position, ENU.
        velocity_enu_m_s: (3,) velocity, ENU.
        quat_enu_flu: (4,) attitude (w, x, y, z), FLU -> ENU, propagated to the tick.
        rates_flu_rad_s: (3,) newest body rates.
        age_s: Tick time minus the (mapped) time of the newest fused position measurement (inf if none).
        valid: Initialised, position and attitude no older than ``stale_after_s``, all numbers finite.
    """

    position_enu_m: FloatArray
    velocity_enu_m_s: FloatArray
    quat_enu_flu: FloatArray
    rates_flu_rad_s: FloatArray
    age_s: float
    valid: bool


@dataclass
class EstimatorStats:
    """Counters of the estimator.

    Attributes:
        position_updates: Position/velocity measurements fused.
        attitude_updates: Attitude samples accepted.
        non_finite: Samples rejected for NaN/inf.
        out_of_order: Samples older than one already used (they would rewind the filter).
        other_source: Position samples of the stream not configured (``position_source``).
        resets: Filter re-initialisations after the first (the sum of the next three).
        reset_gaps: ... because the measurement came more than ``reinit_gap_s`` after the previous one.
        reset_time_steps: ... because its mapped time lies before the filter's (the clock offset estimate
            moved back, e.g. while a simulator catches up after a stall) or the autopilot clock restarted.
        reset_jumps: ... because its innovation exceeded ``reset_nis`` (the autopilot's estimate jumped).
    """

    position_updates: int = 0
    attitude_updates: int = 0
    non_finite: int = 0
    out_of_order: int = 0
    other_source: int = 0
    resets: int = 0
    reset_gaps: int = 0
    reset_time_steps: int = 0
    reset_jumps: int = 0


class StateEstimator:
    """Fuses autopilot telemetry into the state at the control tick, and keeps a pose history."""

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        """Creates an estimator with no data (``predict`` returns ``valid=False`` until data arrives).

        Args:
            config: Parameters; defaults when omitted.
        """
        self.config = config if config is not None else EstimatorConfig()
        cfg = self.config
        self.stats = EstimatorStats()
        self.autopilot_clock = ClockOffsetEstimator(cfg.clock_window_s)
        self.lidar_clock = (
            self.autopilot_clock
            if cfg.lidar_clock == "autopilot"
            else ClockOffsetEstimator(cfg.lidar_clock_window_s)
        )
        self._kf = KalmanFilter(dim_x=9, dim_z=6)
        h = np.zeros((6, 9))
        for axis in range(3):
            h[axis, 3 * axis] = 1.0  # position of this axis
            h[3 + axis, 3 * axis + 1] = 1.0  # velocity of this axis
        self._kf.H = h
        self._kf.R = np.diag([cfg.position_sigma_m**2] * 3 + [cfg.velocity_sigma_m_s**2] * 3)
        self._filter_time_s: float | None = None  # local time the filter state refers to
        self._last_position_remote_s = -math.inf
        self._attitude: tuple[float, FloatArray, FloatArray] | None = None  # local time, q, rates
        self._last_attitude_remote_s = -math.inf
        self._position_history = _TimeSeries(3, cfg.history_s)
        self._attitude_history = _TimeSeries(7, cfg.history_s)  # q (4) and rates (3)

    # ------------------------------------------------------------------------------------------ inputs

    def add_samples(
        self, attitude: Iterable[AttitudeSample] = (), position: Iterable[PositionSample] = ()
    ) -> None:
        """Adds the samples of one ``AutopilotLink.poll()`` (attitude first: its clock pairs are denser).

        Args:
            attitude: Attitude samples, oldest first.
            position: Position samples, oldest first.
        """
        for a in attitude:
            self.add_attitude(a)
        for p in position:
            self.add_position(p)

    def add_attitude(self, sample: AttitudeSample) -> bool:
        """Adds an attitude sample.

        Args:
            sample: From ATTITUDE_QUATERNION (already ENU/FLU).

        Returns:
            True if accepted; False if non-finite or older than the newest attitude (counted).
        """
        if not (
            math.isfinite(sample.time_s)
            and np.all(np.isfinite(sample.quat_enu_flu))
            and np.all(np.isfinite(sample.rates_flu_rad_s))
        ):
            self.stats.non_finite += 1
            return False
        resets_before = self.autopilot_clock.resets
        self.autopilot_clock.update(sample.time_s, sample.received_monotonic_s)
        clock_restarted = self.autopilot_clock.resets != resets_before
        if sample.time_s <= self._last_attitude_remote_s and not clock_restarted:
            self.stats.out_of_order += 1
            return False
        self._last_attitude_remote_s = sample.time_s
        t_local = float(self.autopilot_clock.to_local(sample.time_s))
        q = frames.quat_normalize(sample.quat_enu_flu)
        rates = np.array(sample.rates_flu_rad_s, dtype=np.float64)
        times = self._attitude_history.times
        if clock_restarted or (times.shape[0] and t_local <= times[-1]):
            # A restarted clock, or an offset estimate that moved back by more than the sample spacing:
            # the history would no longer be time-ordered, so it starts again.
            self._attitude_history.clear()
        self._attitude = (t_local, q, rates)
        self._attitude_history.append(t_local, np.concatenate((q, rates)))
        self.stats.attitude_updates += 1
        return True

    def add_position(self, sample: PositionSample) -> bool:
        """Fuses a position/velocity measurement at its own (mapped) time.

        Args:
            sample: From LOCAL_POSITION_NED or ODOMETRY (already ENU).

        Returns:
            True if fused; False if non-finite, of another source, or out of order (counted).
        """
        if sample.source != self.config.position_source:
            self.stats.other_source += 1
            return False
        z = np.concatenate((sample.position_enu_m, sample.velocity_enu_m_s)).astype(np.float64)
        if not (math.isfinite(sample.time_s) and np.all(np.isfinite(z))):
            self.stats.non_finite += 1
            return False
        resets_before = self.autopilot_clock.resets
        self.autopilot_clock.update(sample.time_s, sample.received_monotonic_s)
        clock_restarted = self.autopilot_clock.resets != resets_before
        if sample.time_s <= self._last_position_remote_s and not clock_restarted:
            self.stats.out_of_order += 1
            return False
        self._last_position_remote_s = sample.time_s
        t_local = float(self.autopilot_clock.to_local(sample.time_s))
        if self._filter_time_s is None:
            self._initialise(z, t_local)
        elif clock_restarted or t_local < self._filter_time_s:
            self.stats.resets += 1
            self.stats.reset_time_steps += 1
            self._initialise(z, t_local)
        elif t_local - self._filter_time_s > self.config.reinit_gap_s:
            # Extrapolating a constant acceleration across a long gap is worse than starting again.
            self.stats.resets += 1
            self.stats.reset_gaps += 1
            self._initialise(z, t_local)
        else:
            self._update(z, t_local, t_local - self._filter_time_s)
        self.stats.position_updates += 1
        self._position_history.append(t_local, self._kf.x[0::3, 0].copy())
        return True

    def observe_lidar_scan(self, scan: LidarScan) -> None:
        """Feeds a scan's clock pair (last column stamp, receive time) to the LiDAR clock estimator.

        With ``lidar_clock="autopilot"`` nothing is learnt from scans (the autopilot messages define the
        offset). The pair carries the time the last packet spent on the wire and in the receiver; the min
        filter removes it up to its smallest value.

        Args:
            scan: A complete scan from ``LidarReceiver``.
        """
        if self.config.lidar_clock == "autopilot" or scan.timestamps_ns.shape[0] == 0:
            return
        self.lidar_clock.update(float(scan.timestamps_ns.max()) * _NS_TO_S, scan.received_monotonic_s)

    def lidar_time_to_local(self, timestamps_ns: npt.ArrayLike) -> FloatArray:
        """Maps LiDAR timestamps (ns, sensor clock) to local monotonic seconds (NaN before any offset).

        Args:
            timestamps_ns: Column or pixel timestamps.

        Returns:
            float64 local times, same shape.
        """
        ts = np.asarray(timestamps_ns, dtype=np.float64) * _NS_TO_S
        return np.asarray(self.lidar_clock.to_local(ts), dtype=np.float64)

    # ------------------------------------------------------------------------------------------ filter

    def _f_q(self, dt: float) -> tuple[FloatArray, FloatArray]:
        """Transition and process noise of the white-jerk model, state order [p, v, a] per axis.

        Q is ``filterpy.common.Q_continuous_white_noise(3, dt, q, block_size=3)``, written out because that
        function (scipy ``block_diag``) costs ~0.4 ms, most of a measurement update.
        """
        f1 = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        dt2 = dt * dt
        dt3 = dt2 * dt
        q1 = self.config.jerk_psd_m2_s5 * np.array(
            [
                [dt2 * dt3 / 20.0, dt2 * dt2 / 8.0, dt3 / 6.0],
                [dt2 * dt2 / 8.0, dt3 / 3.0, dt2 / 2.0],
                [dt3 / 6.0, dt2 / 2.0, dt],
            ]
        )
        f = np.zeros((9, 9))
        q = np.zeros((9, 9))
        for axis in range(3):
            block = slice(3 * axis, 3 * axis + 3)
            f[block, block] = f1
            q[block, block] = q1
        return f, q

    def _initialise(self, z: FloatArray, t_local: float) -> None:
        cfg = self.config
        x = np.zeros((9, 1))
        x[0::3, 0] = z[:3]
        x[1::3, 0] = z[3:]
        self._kf.x = x
        self._kf.P = np.kron(
            np.eye(3),
            np.diag([cfg.position_sigma_m**2, cfg.velocity_sigma_m_s**2, cfg.initial_accel_sigma_m_s2**2]),
        )
        self._filter_time_s = t_local
        self._position_history.clear()

    def _update(self, z: FloatArray, t_local: float, dt: float) -> None:
        kf = self._kf
        if dt > 0.0:
            f, q = self._f_q(dt)
            kf.predict(F=f, Q=q)
        innovation = z.reshape(6, 1) - kf.H @ kf.x
        s = kf.H @ kf.P @ kf.H.T + kf.R
        nis = float((innovation.T @ np.linalg.solve(s, innovation))[0, 0])
        if not math.isfinite(nis) or nis > self.config.reset_nis:
            self.stats.resets += 1
            self.stats.reset_jumps += 1
            self._initialise(z, t_local)
            return
        kf.update(z.reshape(6, 1))
        self._filter_time_s = t_local

    def _extrapolate(self, t_local: float) -> FloatArray:
        """Filter state (9,) at ``t_local`` without changing the filter."""
        positions, velocities = self._extrapolate_many(np.array([t_local]))
        x = np.zeros(9)
        x[0::3], x[1::3], x[2::3] = positions[0], velocities[0], self._kf.x[2::3, 0]
        return x

    def _extrapolate_many(self, t_local: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Positions and velocities (N, 3) at (N,) local times, constant acceleration, filter unchanged."""
        assert self._filter_time_s is not None
        dt = (t_local - self._filter_time_s)[:, None]
        x = self._kf.x[:, 0]
        p, v, a = x[0::3][None, :], x[1::3][None, :], x[2::3][None, :]
        return p + v * dt + 0.5 * a * dt * dt, v + a * dt

    # ------------------------------------------------------------------------------------------ outputs

    def predict(self, tick_time_s: float) -> EstimatedState:
        """Predicts the state at a control tick. Never raises; check ``valid``.

        Args:
            tick_time_s: Local monotonic time of the tick.

        Returns:
            Position and velocity extrapolated (constant acceleration) from the newest fused measurement and
            the attitude propagated with the newest body rates; zeros/identity and ``valid=False`` before
            the first samples.
        """
        cfg = self.config
        if self._filter_time_s is None or self._attitude is None or not math.isfinite(tick_time_s):
            return EstimatedState(
                position_enu_m=np.zeros(3),
                velocity_enu_m_s=np.zeros(3),
                quat_enu_flu=np.array(_IDENTITY_QUAT),
                rates_flu_rad_s=np.zeros(3),
                age_s=math.inf,
                valid=False,
            )
        age_s = tick_time_s - self._position_history.times[-1]
        # Extrapolate at most up to the staleness limit: beyond it the state is invalid anyway, and a
        # constant-acceleration extrapolation grows quadratically.
        horizon = min(tick_time_s, self._filter_time_s + cfg.stale_after_s)
        x = self._extrapolate(horizon)
        t_att, q, rates = self._attitude
        att_dt = min(max(tick_time_s - t_att, 0.0), cfg.max_attitude_extrapolation_s)
        q_tick = _quat_propagate(q, rates, att_dt)
        position, velocity = x[0::3].copy(), x[1::3].copy()
        finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(q_tick)))
        valid = (
            finite
            and age_s <= cfg.stale_after_s
            and tick_time_s - t_att <= cfg.stale_after_s
            and age_s >= -cfg.stale_after_s
        )
        return EstimatedState(
            position_enu_m=position,
            velocity_enu_m_s=velocity,
            quat_enu_flu=q_tick,
            rates_flu_rad_s=rates.copy(),
            age_s=float(age_s),
            valid=valid,
        )

    def pose_at(self, time_s: float) -> tuple[FloatArray, FloatArray] | None:
        """The pose at a local time within the history (e.g. a LiDAR column's mapped timestamp).

        Args:
            time_s: Local monotonic time.

        Returns:
            ``(position_enu_m (3,), quat_enu_flu (4,))``, or None if the time is older than the history or
            further ahead of the newest data than the extrapolation limits.
        """
        positions, quats, valid = self.poses_at(np.array([time_s]))
        if not valid[0]:
            return None
        return positions[0], quats[0]

    def poses_at(self, times_s: npt.ArrayLike) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        """Vectorised ``pose_at`` for many times (all columns or packets of a scan).

        Inside the history: position interpolated linearly between filtered positions, attitude slerped
        between ATTITUDE_QUATERNION samples. After the newest sample: position extrapolated with the filter
        (up to ``stale_after_s``), attitude propagated with the newest rates (up to
        ``max_attitude_extrapolation_s``).

        Args:
            times_s: (N,) local monotonic times.

        Returns:
            ``(positions_enu_m (N, 3), quats_enu_flu (N, 4), valid (N,))``; invalid rows are zeros / identity.
        """
        t = np.atleast_1d(np.asarray(times_s, dtype=np.float64))
        n = t.shape[0]
        positions = np.zeros((n, 3))
        quats = np.tile(np.array(_IDENTITY_QUAT), (n, 1))
        valid = np.zeros(n, dtype=bool)
        pt, pv = self._position_history.times, self._position_history.values
        at, av = self._attitude_history.times, self._attitude_history.values
        if pt.shape[0] == 0 or at.shape[0] == 0 or self._filter_time_s is None:
            return positions, quats, valid
        cfg = self.config
        finite = np.isfinite(t)
        pos_ok = finite & (t >= pt[0]) & (t <= pt[-1] + cfg.stale_after_s)
        att_ok = finite & (t >= at[0]) & (t <= at[-1] + cfg.max_attitude_extrapolation_s)
        valid = pos_ok & att_ok

        # Position: interpolate inside, extrapolate with the filter after the newest entry.
        inside = valid & (t <= pt[-1])
        if pt.shape[0] == 1:
            positions[inside] = pv[0]
        elif np.any(inside):
            for axis in range(3):
                positions[inside, axis] = np.interp(t[inside], pt, pv[:, axis])
        ahead = valid & (t > pt[-1])
        if np.any(ahead):
            positions[ahead] = self._extrapolate_many(t[ahead])[0]

        # Attitude: slerp between the bracketing samples, propagate with rates after the newest.
        inside = valid & (t <= at[-1])
        if np.any(inside):
            ti = t[inside]
            hi = np.clip(np.searchsorted(at, ti, side="left"), 1, max(at.shape[0] - 1, 1))
            if at.shape[0] == 1:
                quats[inside] = av[0, :4]
            else:
                lo = hi - 1
                span = at[hi] - at[lo]
                u = np.clip((ti - at[lo]) / np.where(span > 0.0, span, 1.0), 0.0, 1.0)
                quats[inside] = quat_slerp(av[lo, :4], av[hi, :4], u)
        ahead = valid & (t > at[-1])
        if np.any(ahead):
            quats[ahead] = _quat_propagate_many(av[-1, :4], av[-1, 4:], t[ahead] - at[-1])
        positions[~valid] = 0.0
        quats[~valid] = _IDENTITY_QUAT
        return positions, quats, valid
