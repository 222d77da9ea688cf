"""A collision guard on the agent's acceleration: PX4's Collision Prevention, in acceleration space, on the TSDF.

The learned agent sees the world only through a 50-number latent, which loses thin or small obstacles (the
encoder-caused collisions of the thesis's rule, 4.5.4). The TSDF it is computed from is still here, so every
control tick the guard checks the commanded acceleration against the *observed* occupied voxels near the vehicle
(unknown space is not an obstacle here: the guard would freeze the vehicle in front of every unscanned corner)
and removes the part that would close in on one faster than the vehicle can stop.

For an obstacle voxel at distance ``r`` in unit direction ``u`` the clearance is ``d = r - vehicle_radius -
voxel/2 - reaction_time * max(0, v . u)`` (where the vehicle will be once a new setpoint acts); the allowed
closing speed is the one from which a ``brake_accel`` deceleration stops ``margin`` short of it,
``v_allow = sqrt(2 brake_accel max(0, d - margin))``, and turns negative (move away) inside the margin. Each
voxel bounds the acceleration towards it, ``a . u <= gain (v_allow - v . u)``: a proportional speed controller
that is inactive while the vehicle is slow or far and brakes harder the more it is too fast. The acceleration
is projected onto these half-spaces (the most violated first, a few passes), which keeps its component along
the obstacle: the vehicle slides along a wall instead of stopping at it, as PX4's guard does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Projections per tick; one or two constraints are active in practice (a wall, a corner).
_MAX_PROJECTIONS = 6


@dataclass(frozen=True, slots=True)
class CollisionGuardConfig:
    """Settings of the guard.

    Attributes:
        vehicle_radius_m: radius of a sphere around the body centre that holds the airframe (the simulated
            vehicle spans 0.41 m between rotor tips: 0.21 m).
        margin_m: clearance the guard keeps between that sphere and the nearest observed obstacle voxel.
        brake_accel_m_s2: deceleration the allowed closing speed is computed for; below the agent's limit, so
            the brake is within reach when the guard takes over.
        gain_1_s: how fast a closing speed above the allowed one is removed.
        reaction_time_s: how long a new acceleration setpoint takes to act (attitude loop, motors); the
            clearance is taken where the vehicle will be by then.
        range_m: obstacles farther from the vehicle centre than this are ignored (cost per tick).
    """

    vehicle_radius_m: float = 0.21
    margin_m: float = 0.15
    brake_accel_m_s2: float = 2.0
    gain_1_s: float = 8.0
    reaction_time_s: float = 0.25
    range_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("vehicle_radius_m", "brake_accel_m_s2", "gain_1_s", "range_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"collision guard {name} must be positive, got {value}")
        for name in ("margin_m", "reaction_time_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"collision guard {name} must be >= 0, got {value}")
        if self.range_m <= self.vehicle_radius_m + self.margin_m:
            raise ValueError("collision guard range_m must exceed vehicle_radius_m + margin_m")


class CollisionGuard:
    """Keeps the observed obstacles of the latest scan and filters each tick's acceleration against them.

    Args:
        config: the guard's settings.
        voxel_size_m: edge of a TSDF voxel (a voxel centre is up to half of it from the surface).
    """

    def __init__(self, config: CollisionGuardConfig, voxel_size_m: float) -> None:
        self.config = config
        self._surface_offset_m = config.vehicle_radius_m + 0.5 * voxel_size_m
        self._points_enu_m: FloatArray = np.zeros((0, 3))
        self.active_ticks = 0

    @property
    def obstacle_count(self) -> int:
        """Observed obstacle voxels within range at the last scan."""
        return int(self._points_enu_m.shape[0])

    def update(self, occupied_centres_enu_m: FloatArray, vehicle_position_enu_m: npt.ArrayLike) -> None:
        """Replaces the obstacle set with the observed occupied voxel centres of a new scan.

        Args:
            occupied_centres_enu_m: (N, 3) centres of the voxels the TSDF observed as occupied, ENU, m.
            vehicle_position_enu_m: where the vehicle was at the scan; voxels farther than ``range_m`` plus the
                distance it can cover before the next scan (0.5 m) are dropped.
        """
        pts = np.asarray(occupied_centres_enu_m, dtype=np.float64).reshape(-1, 3)
        p = np.asarray(vehicle_position_enu_m, dtype=np.float64)
        keep = np.sum((pts - p) ** 2, axis=1) <= (self.config.range_m + 0.5) ** 2
        self._points_enu_m = pts[keep]

    def clear(self) -> None:
        """Forgets the obstacles (a reset TSDF)."""
        self._points_enu_m = np.zeros((0, 3))

    def filter(
        self,
        accel_enu_m_s2: FloatArray,
        position_enu_m: npt.ArrayLike,
        velocity_enu_m_s: npt.ArrayLike,
        accel_max_m_s2: float,
    ) -> tuple[FloatArray, bool]:
        """Returns the acceleration with what would close in on an obstacle too fast removed.

        Args:
            accel_enu_m_s2: the agent's acceleration, ENU, m/s^2.
            position_enu_m: vehicle position now, ENU, m.
            velocity_enu_m_s: vehicle velocity now, ENU, m/s.
            accel_max_m_s2: per-axis bound of the result (the agent's own limit, ``a_max * tanh`` per axis).

        Returns:
            The filtered acceleration (a new array) and whether the guard changed it.
        """
        a = np.array(accel_enu_m_s2, dtype=np.float64)
        pts = self._points_enu_m
        p = np.asarray(position_enu_m, dtype=np.float64)
        v = np.asarray(velocity_enu_m_s, dtype=np.float64)
        if pts.shape[0] == 0 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return a, False
        cfg = self.config
        rel = pts - p
        dist = np.sqrt(np.sum(rel * rel, axis=1))
        near = (dist <= cfg.range_m) & (dist > 1e-6)
        if not np.any(near):
            return a, False
        u = rel[near] / dist[near, None]
        closing_m_s = u @ v
        # Where the vehicle will be once a new setpoint has taken effect (the attitude loop needs time to tilt).
        clearance = (
            dist[near]
            - self._surface_offset_m
            - cfg.margin_m
            - np.maximum(closing_m_s, 0.0) * cfg.reaction_time_s
        )
        v_allow = np.where(
            clearance >= 0.0,
            np.sqrt(2.0 * cfg.brake_accel_m_s2 * np.maximum(clearance, 0.0)),
            cfg.gain_1_s * clearance,  # inside the margin: recede at a speed proportional to the intrusion
        )
        bound = cfg.gain_1_s * (v_allow - closing_m_s)
        changed = False
        for _ in range(_MAX_PROJECTIONS):
            excess = u @ a - bound
            i = int(np.argmax(excess))
            if excess[i] <= 1e-9:
                break
            a -= excess[i] * u[i]
            changed = True
        if changed:
            np.clip(a, -accel_max_m_s2, accel_max_m_s2, out=a)
            self.active_ticks += 1
        return a, changed
