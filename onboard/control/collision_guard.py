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

PX4's guard stops where the command points straight at an obstacle, and an agent that keeps pushing there
hovers in front of it until its time runs out (about half of the guarded timeouts of the shipped agent). So
where the guard blocks most of a command while the vehicle is nearly stopped, it adds an acceleration along the
obstacle, towards the goal's side (or the agent's lean when the goal is straight behind), and keeps that side
until the block has been over for a while; the sum is projected like the agent's own command.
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
        slide_accel_m_s2: when the guard blocks most of a command while the vehicle is slow, it adds this much
            acceleration along the blocking obstacle, towards the goal's side, so that an agent pushing straight
            at an obstacle goes round it instead of hovering in front of it until its time runs out; 0 turns
            this off (PX4's behaviour: stop). The default, the agent's a_max, was picked on 100 validation
            episodes of the shipped agent: 87 % goals against 83 % with 0 and 85 % with 1.5 m/s^2.
        slide_release_ticks: the side chosen at the start of a block is kept until the guard has not blocked
            for this many ticks (so that it does not flip from tick to tick in front of a symmetric obstacle).
    """

    vehicle_radius_m: float = 0.21
    margin_m: float = 0.15
    brake_accel_m_s2: float = 2.0
    gain_1_s: float = 8.0
    reaction_time_s: float = 0.25
    range_m: float = 2.0
    slide_accel_m_s2: float = 3.0
    slide_release_ticks: int = 25

    def __post_init__(self) -> None:
        for name in ("vehicle_radius_m", "brake_accel_m_s2", "gain_1_s", "range_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"collision guard {name} must be positive, got {value}")
        for name in ("margin_m", "reaction_time_s", "slide_accel_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"collision guard {name} must be >= 0, got {value}")
        if self.slide_release_ticks < 1:
            raise ValueError(
                f"collision guard slide_release_ticks must be >= 1, got {self.slide_release_ticks}"
            )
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
        self.slide_ticks = 0
        self._slide_side = 0.0  # +1 / -1 along z x normal of the blocking obstacle, 0 before a block
        self._ticks_since_block = 0
        # The obstacle voxel whose constraint bound the last filtered command (None when nothing did): what a
        # flight recording shows as the guard's active constraint.
        self.last_blocking_point_enu_m: FloatArray | None = None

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
        """Forgets the obstacles (a reset TSDF) and any slide in progress."""
        self._points_enu_m = np.zeros((0, 3))
        self._slide_side = 0.0

    def filter(
        self,
        accel_enu_m_s2: FloatArray,
        position_enu_m: npt.ArrayLike,
        velocity_enu_m_s: npt.ArrayLike,
        accel_max_m_s2: float,
        goal_enu_m: npt.ArrayLike | None = None,
    ) -> tuple[FloatArray, bool]:
        """Returns the acceleration with what would close in on an obstacle too fast removed.

        Args:
            accel_enu_m_s2: the agent's acceleration, ENU, m/s^2.
            position_enu_m: vehicle position now, ENU, m.
            velocity_enu_m_s: vehicle velocity now, ENU, m/s.
            accel_max_m_s2: per-axis bound of the result (the agent's own limit, ``a_max * tanh`` per axis).
            goal_enu_m: the goal, which picks the side of a slide (``slide_accel_m_s2``); without it the
                agent's own lean picks it.

        Returns:
            The filtered acceleration (a new array) and whether the guard changed it.
        """
        a = np.array(accel_enu_m_s2, dtype=np.float64)
        self.last_blocking_point_enu_m = None
        # Counted on every tick, obstacles near or not, so that a slide's side is not carried to the next one.
        self._ticks_since_block += 1
        if self._ticks_since_block > self.config.slide_release_ticks:
            self._slide_side = 0.0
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
        raw = a.copy()
        blocking = _project(a, u, bound)
        changed = blocking >= 0
        if changed:
            self.last_blocking_point_enu_m = pts[near][blocking]
        if changed and cfg.slide_accel_m_s2 > 0.0:
            slide = self._slide(raw, a, u[blocking], p, v, goal_enu_m)
            if slide is not None:
                # The slide is added before a second projection, so it is bounded like the agent's command.
                a = raw + slide
                _project(a, u, bound)
                self.slide_ticks += 1
        if changed:
            np.clip(a, -accel_max_m_s2, accel_max_m_s2, out=a)
            self.active_ticks += 1
        return a, changed

    def _slide(
        self,
        raw: FloatArray,
        projected: FloatArray,
        normal: FloatArray,
        p: FloatArray,
        v: FloatArray,
        goal_enu_m: npt.ArrayLike | None,
    ) -> FloatArray | None:
        """The acceleration along the blocking obstacle, or None where the command is not blocked."""
        raw_norm = float(np.linalg.norm(raw))
        # Blocked: the agent asks for something, most of it was removed, and the vehicle is (nearly) stopped.
        if raw_norm < 0.5 or np.linalg.norm(raw - projected) < 0.5 * raw_norm or np.hypot(v[0], v[1]) > 0.5:
            return None
        tangent = np.array([-normal[1], normal[0], 0.0])  # horizontal, at right angles to the obstacle
        t_norm = float(np.linalg.norm(tangent))
        if t_norm < 1e-6:  # the obstacle is straight above or below: no side to go round by
            return None
        tangent /= t_norm
        self._ticks_since_block = 0
        if self._slide_side == 0.0:
            lean = float(raw @ tangent)
            if goal_enu_m is not None:
                to_goal = np.asarray(goal_enu_m, dtype=np.float64) - p
                if abs(float(to_goal @ tangent)) > 0.1 * float(np.linalg.norm(to_goal)):
                    lean = float(to_goal @ tangent)
            self._slide_side = 1.0 if lean >= 0.0 else -1.0
        return self._slide_side * self.config.slide_accel_m_s2 * tangent


def _project(a: FloatArray, u: FloatArray, bound: FloatArray) -> int:
    """Projects ``a`` in place onto ``u_i . a <= bound_i``, most violated first; the first one hit, or -1."""
    first = -1
    for _ in range(_MAX_PROJECTIONS):
        excess = u @ a - bound
        i = int(np.argmax(excess))
        if excess[i] <= 1e-9:
            break
        a -= excess[i] * u[i]
        if first < 0:
            first = i
    return first
