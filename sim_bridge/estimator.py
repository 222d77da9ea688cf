"""What PX4's estimator would report in a GPS-denied flight: ground truth plus noise and latency.

Local position in a mine or tunnel comes from VIO or LiDAR odometry, not GNSS: it drifts slowly and arrives
late. Position error is therefore a first-order Gauss-Markov process (slow, correlated), velocity and
attitude errors are white, and the whole estimate is delayed by a fixed latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.frames import quat_multiply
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
        for name in (
            "latency_s",
            "position_noise_m",
            "velocity_noise_m_s",
            "attitude_noise_rad",
            "gyro_noise_rad_s",
            "accel_noise_m_s2",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"EstimatorConfig.{name} must be finite and >= 0, got {value}")
        if self.position_noise_correlation_s <= 0:
            raise ValueError("position_noise_correlation_s must be positive")

    @classmethod
    def perfect(cls) -> EstimatorConfig:
        """Returns a configuration with no noise and no latency (ground truth)."""
        return cls(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)


_BLOCK = 512


class Estimator:
    """Delays and corrupts ground-truth states pushed at a fixed rate.

    Noise is drawn in blocks and the history is a preallocated ring: this runs at the outer-loop rate
    (250 Hz) inside the simulator's hot loop.
    """

    def __init__(self, config: EstimatorConfig, update_dt_s: float, rng: np.random.Generator) -> None:
        self._cfg = config
        self._dt = update_dt_s
        self._rng = rng
        self._delay_steps = round(config.latency_s / update_dt_s)
        # Ring of (position 3, velocity 3, quaternion 4) rows.
        self._ring = np.zeros((self._delay_steps + 1, 10))
        self._count = 0
        self._pos_err = np.zeros(3)
        self._pos_decay = math.exp(-update_dt_s / config.position_noise_correlation_s)
        self._block_index = _BLOCK
        self._noise = np.zeros((_BLOCK, 12))
        self.latest = VehicleState()

    def reset(self, state: VehicleState) -> None:
        """Forgets the history; the estimate starts at ``state`` (no initial error)."""
        self._count = 0
        self._pos_err[:] = 0.0
        row = np.concatenate([state.position_enu_m, state.velocity_enu_m_s, state.quat_enu_flu])
        self._ring[:] = row
        self.latest = state.copy()

    def _next_noise(self) -> np.ndarray:
        if self._block_index >= _BLOCK:
            self._noise = self._rng.standard_normal((_BLOCK, 12))
            self._block_index = 0
        row = self._noise[self._block_index]
        self._block_index += 1
        return row

    def push(self, truth: VehicleState) -> VehicleState:
        """Records the true state at this update and returns the estimate valid now."""
        # Runs at 250 Hz in the simulator's hot loop: the arithmetic is the obvious array expressions', element
        # by element on Python floats (the same IEEE operations, in the same order), so that the estimate is
        # bit for bit what those expressions give, at a fraction of the small-array overhead.
        cfg = self._cfg
        n = self._ring.shape[0]
        slot = self._count % n
        row = self._ring[slot]
        row[0:3] = truth.position_enu_m
        row[3:6] = truth.velocity_enu_m_s
        row[6:10] = truth.quat_enu_flu
        self._count += 1
        # The oldest row in the ring is `latency` old once the ring has filled.
        delayed = (self._ring[self._count % n] if self._count >= n else self._ring[0]).tolist()
        noise = self._next_noise().tolist()
        a = self._pos_decay
        c = math.sqrt(1.0 - a * a) * cfg.position_noise_m
        e0, e1, e2 = self._pos_err.tolist()
        e0, e1, e2 = a * e0 + c * noise[0], a * e1 + c * noise[1], a * e2 + c * noise[2]
        self._pos_err = np.array([e0, e1, e2])
        position = np.array([delayed[0] + e0, delayed[1] + e1, delayed[2] + e2])
        sv = cfg.velocity_noise_m_s
        velocity = np.array(
            [delayed[3] + sv * noise[3], delayed[4] + sv * noise[4], delayed[5] + sv * noise[5]]
        )
        if cfg.attitude_noise_rad > 0.0:
            h = 0.5 * cfg.attitude_noise_rad
            q = quat_multiply(delayed[6:10], (1.0, h * noise[6], h * noise[7], h * noise[8]))
            q /= np.linalg.norm(q)
        else:
            q = np.array(delayed[6:10])
        # Rates and specific force come from the IMU, which is not delayed like the fused estimate.
        sg, sa = cfg.gyro_noise_rad_s, cfg.accel_noise_m_s2
        w0, w1, w2 = truth.angular_velocity_flu_rad_s.tolist()
        f0, f1, f2 = truth.specific_force_flu_m_s2.tolist()
        gyro = np.array([w0 + sg * noise[9], w1 + sg * noise[10], w2 + sg * noise[11]])
        accel = np.array([f0 + sa * noise[2], f1 + sa * noise[1], f2 + sa * noise[0]])
        self.latest = VehicleState(truth.time_s, position, velocity, q, gyro, accel)
        return self.latest

    def gyro_noise(self, n: int | None = None) -> np.ndarray:
        """Returns one (3,) sample, or ``n`` samples as (n, 3), of gyro noise (rad/s, FLU)."""
        shape = (3,) if n is None else (n, 3)
        if self._cfg.gyro_noise_rad_s == 0.0:
            return np.zeros(shape)
        return self._cfg.gyro_noise_rad_s * self._rng.standard_normal(shape)
