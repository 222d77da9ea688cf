"""What PX4's estimator would report in a GPS-denied flight: ground truth plus noise and latency.

Local position in a mine or tunnel comes from VIO or LiDAR odometry, not GNSS: it drifts slowly and arrives
late. Position error is therefore a first-order Gauss-Markov process (slow, correlated), velocity and
attitude errors are white, and the whole estimate is delayed by a fixed latency.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from sim_bridge.state import VehicleState


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Noise and latency of the simulated state estimate (all standard deviations are 1-sigma)."""

    latency_s: float = 0.01
    position_noise_m: float = 0.01
    position_noise_correlation_s: float = 2.0
    velocity_noise_m_s: float = 0.01
    attitude_noise_rad: float = math.radians(0.1)
    gyro_noise_rad_s: float = 0.003
    accel_noise_m_s2: float = 0.02

    def __post_init__(self) -> None:
        for name in ("latency_s", "position_noise_m", "velocity_noise_m_s", "attitude_noise_rad",
                     "gyro_noise_rad_s", "accel_noise_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"EstimatorConfig.{name} must be finite and >= 0, got {value}")
        if self.position_noise_correlation_s <= 0:
            raise ValueError("position_noise_correlation_s must be positive")

    @classmethod
    def perfect(cls) -> EstimatorConfig:
        """Returns a configuration with no noise and no latency (ground truth)."""
        return cls(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)


class Estimator:
    """Delays and corrupts ground-truth states pushed at a fixed rate."""

    def __init__(self, config: EstimatorConfig, update_dt_s: float, rng: np.random.Generator) -> None:
        self._cfg = config
        self._dt = update_dt_s
        self._rng = rng
        self._delay_steps = round(config.latency_s / update_dt_s)
        self._history: deque[VehicleState] = deque(maxlen=self._delay_steps + 1)
        self._pos_err = np.zeros(3)
        self.latest = VehicleState()

    def reset(self, state: VehicleState) -> None:
        """Forgets the history; the estimate starts at ``state`` (no initial error)."""
        self._history.clear()
        self._pos_err[:] = 0.0
        self.latest = state.copy()

    def push(self, truth: VehicleState) -> VehicleState:
        """Records the true state at this update and returns the estimate valid now."""
        self._history.append(truth.copy())
        delayed = self._history[0]
        cfg = self._cfg
        est = delayed.copy()
        est.time_s = truth.time_s
        if cfg.position_noise_m > 0.0:
            a = math.exp(-self._dt / cfg.position_noise_correlation_s)
            self._pos_err = a * self._pos_err + math.sqrt(1.0 - a * a) * cfg.position_noise_m * self._rng.standard_normal(3)
            est.position_enu_m += self._pos_err
        if cfg.velocity_noise_m_s > 0.0:
            est.velocity_enu_m_s += cfg.velocity_noise_m_s * self._rng.standard_normal(3)
        if cfg.attitude_noise_rad > 0.0:
            half = 0.5 * cfg.attitude_noise_rad * self._rng.standard_normal(3)
            dq = np.array([1.0, half[0], half[1], half[2]])
            q = _qmul(est.quat_enu_flu, dq)
            est.quat_enu_flu = q / np.linalg.norm(q)
        # Rates and specific force come from the IMU, which is not delayed like the fused estimate.
        est.angular_velocity_flu_rad_s = truth.angular_velocity_flu_rad_s + self.gyro_noise()
        if cfg.accel_noise_m_s2 > 0.0:
            est.specific_force_flu_m_s2 = truth.specific_force_flu_m_s2 + cfg.accel_noise_m_s2 * self._rng.standard_normal(3)
        self.latest = est
        return est

    def gyro_noise(self) -> np.ndarray:
        """Returns one sample of gyro noise (rad/s, FLU)."""
        if self._cfg.gyro_noise_rad_s == 0.0:
            return np.zeros(3)
        return self._cfg.gyro_noise_rad_s * self._rng.standard_normal(3)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])
