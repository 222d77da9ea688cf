"""Stuck recovery: when the vehicle stops getting closer to its goal, fly straight at the goal for a while.

On 120 validation episodes the shipped agent, guarded, times out in 18, and in 10 of those it hovers in one
spot (within 0.5 m over the last 30 % of the episode), 1.9-5.5 m from the goal: the agent's observation stops
changing (same latent, same relative goal, zero velocity), so its output stops changing either, a small dithering
push that the collision guard keeps from reaching the obstacle. Nothing in the learned loop leaves such a fixed point.

This monitor watches the distance to the goal (a straight-line measure: a route that must lead away from the
goal for longer than ``window_s`` is interrupted by it, so a mission through a winding corridor should give
waypoints along it, as a mission does). Where it has not shrunk by ``min_progress_m`` within
``window_s``, it replaces the agent's acceleration by a velocity controller towards the goal (``speed_m_s``)
until the vehicle is ``exit_progress_m`` closer than where recovery began, or ``duration_s`` has passed. It runs
before the collision guard, so the guard still bounds every command against the observed obstacles, and the
guard's slide takes the vehicle round an obstacle that lies on the straight line (a bug-style reactive
behaviour, the usual fallback of a learned local planner). The share of ticks it flies is counted, so that
what the learned policy does and what the fallback does are reported apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Within this distance of the goal the recovery's speed tapers off linearly, so that it settles on a goal (a
# mission's reach radius may be smaller than a metre) instead of flying through it at full speed.
_TAPER_M = 1.0


@dataclass(frozen=True, slots=True)
class ProgressRecoveryConfig:
    """Settings of the stuck recovery.

    Attributes:
        window_s: how long the vehicle may go without ``min_progress_m`` of progress before recovery starts.
        min_progress_m: the progress towards the goal that counts as not stuck.
        speed_m_s: speed towards the goal that recovery commands.
        gain_1_s: velocity-error gain of the recovery command (its acceleration is bounded by the agent's
            ``a_max`` per axis, as the agent's own is).
        duration_s: the longest one recovery lasts.
        exit_progress_m: recovery ends early once the vehicle is this much closer to the goal than at its start.

    The defaults were picked on 120 episodes of 40 validation layouts that no training run selected on
    (``latentpilot-evaluate ... --episodes 120 --layouts 40 --layout-offset 20 --sets val``), shipped agent
    and guard: goals 102 without the recovery; window 3 s / duration 3 s: 114; 3 s / 5 s: 115;
    2 s / 5 s: 117; 3 s / 5 s at 1.5 m/s: 114 (0 collisions in all five).
    """

    window_s: float = 2.0
    min_progress_m: float = 0.5
    speed_m_s: float = 1.0
    gain_1_s: float = 2.0
    duration_s: float = 5.0
    exit_progress_m: float = 1.0

    def __post_init__(self) -> None:
        for name in ("window_s", "min_progress_m", "speed_m_s", "gain_1_s", "duration_s", "exit_progress_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"progress recovery {name} must be positive, got {value}")


class ProgressRecovery:
    """Watches the progress towards the goal tick by tick and takes over the command while the vehicle is stuck.

    Args:
        config: the settings.
        control_dt_s: the control tick period (the monitor counts ticks, it reads no clock).
    """

    def __init__(self, config: ProgressRecoveryConfig, control_dt_s: float) -> None:
        if not (math.isfinite(control_dt_s) and control_dt_s > 0):
            raise ValueError(f"control_dt_s must be positive, got {control_dt_s}")
        self.config = config
        self._dt_s = control_dt_s
        self._goal_enu_m: FloatArray | None = None
        self._anchor_m = math.inf  # distance to the goal when progress was last made
        self._since_progress_s = 0.0
        # Time into the recovery in progress; None while the agent flies.
        self._recovering_s: float | None = None
        self._entry_m = math.inf
        self.recoveries = 0
        self.recovery_ticks = 0

    def reset(self) -> None:
        """Forgets the progress history (a new goal, a new flight)."""
        self._goal_enu_m = None
        self._anchor_m = math.inf
        self._since_progress_s = 0.0
        self._recovering_s = None

    def step(
        self,
        accel_enu_m_s2: FloatArray,
        position_enu_m: npt.ArrayLike,
        velocity_enu_m_s: npt.ArrayLike,
        goal_enu_m: npt.ArrayLike,
        accel_max_m_s2: float,
    ) -> tuple[FloatArray, bool]:
        """Returns the acceleration to fly this tick: the agent's, or the recovery's while stuck.

        Args:
            accel_enu_m_s2: the agent's acceleration, ENU, m/s^2.
            position_enu_m: vehicle position now, ENU, m.
            velocity_enu_m_s: vehicle velocity now, ENU, m/s.
            goal_enu_m: the goal now (a new goal restarts the progress history).
            accel_max_m_s2: per-axis bound of the recovery command.

        Returns:
            The acceleration (the input itself where the agent flies) and whether recovery flew it.
        """
        p = np.asarray(position_enu_m, dtype=np.float64)
        v = np.asarray(velocity_enu_m_s, dtype=np.float64)
        goal = np.asarray(goal_enu_m, dtype=np.float64)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(goal))):
            return accel_enu_m_s2, False
        if self._goal_enu_m is None or not np.array_equal(goal, self._goal_enu_m):
            self.reset()
            self._goal_enu_m = goal.copy()
        to_goal = goal - p
        dist_m = float(np.linalg.norm(to_goal))
        cfg = self.config
        if self._recovering_s is None:
            if dist_m <= self._anchor_m - cfg.min_progress_m or not math.isfinite(self._anchor_m):
                self._anchor_m = dist_m
                self._since_progress_s = 0.0
            else:
                self._since_progress_s += self._dt_s
            if self._since_progress_s < cfg.window_s:
                return accel_enu_m_s2, False
            self._recovering_s = 0.0
            self._entry_m = dist_m
            self.recoveries += 1
        elif dist_m <= self._entry_m - cfg.exit_progress_m or self._recovering_s >= cfg.duration_s:
            self._recovering_s = None
            self._anchor_m = dist_m
            self._since_progress_s = 0.0
            return accel_enu_m_s2, False
        self._recovering_s += self._dt_s
        self.recovery_ticks += 1
        direction = to_goal / dist_m if dist_m > 1e-6 else np.zeros(3)
        speed_m_s = cfg.speed_m_s * min(1.0, dist_m / _TAPER_M)
        accel = cfg.gain_1_s * (speed_m_s * direction - v)
        return np.clip(accel, -accel_max_m_s2, accel_max_m_s2), True
