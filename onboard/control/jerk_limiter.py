"""Optional jerk limiting of the commanded acceleration stream, with Ruckig (off by default).

The policy is memoryless (thesis 4.5.1) and may jump between accelerations from one tick to the next. A jump
in acceleration is a jump in attitude, which the attitude loop can only follow with a rate spike. This filter
makes the commanded acceleration a jerk-limited (and snap-limited) signal that still reaches each target in
minimum time.

Formulation: the acceleration is the *velocity* of a Ruckig problem in its velocity control interface. Ruckig
then limits that quantity's derivative (``max_acceleration`` = our jerk limit) and second derivative
(``max_jerk`` = our snap limit) and drives it time-optimally to the target with zero derivative at the end
(our jerk returns to zero once the target is reached: no overshoot-and-ring as with a plain first-order
filter). Ruckig's position is unused. Treating the acceleration as Ruckig's *position* would work too, but
adds one order more than needed and another limit to tune.

All three axes share one problem with phase synchronization, so a step between two accelerations is followed
along a straight line in acceleration space whenever Ruckig can do so (the direction of the command is
preserved), falling back to per-axis time synchronization otherwise. Limits are per axis.

A last per-axis clamp of the step to ``max_jerk * dt`` makes the jerk bound exact despite floating-point
round-off, and a clamp to ``+-max_accel`` bounds the output; Ruckig errors (which should not happen with valid
limits) fall back to that plain rate limit, so ``step`` always returns a bounded, finite value.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import ruckig

FloatArray = npt.NDArray[np.float64]

_NDOF = 3
# Ruckig's (unused) position integrates our acceleration; keep it small so float resolution stays fine.
_POSITION_RESET = 1e4


class JerkLimiter:
    """Per-axis jerk limiter for a 3D acceleration command.

    Args:
        max_jerk_m_s3: jerk limit per axis; ``None`` disables the limiter (``step`` is the identity).
        max_accel_m_s2: output acceleration bound per axis (targets are clamped to it).
        dt_s: the control period; ``step`` must be called once per period.
        max_snap_m_s4: snap limit per axis (how fast the jerk itself may change). Default: the jerk may go
            from zero to its limit in two periods, which smooths without adding noticeable lag.
        initial_accel_m_s2: the output before the first step (default zero: hover).
    """

    def __init__(
        self,
        max_jerk_m_s3: float | None,
        max_accel_m_s2: float,
        dt_s: float,
        *,
        max_snap_m_s4: float | None = None,
        initial_accel_m_s2: npt.ArrayLike | None = None,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"JerkLimiter: dt_s must be > 0, got {dt_s}")
        if not (math.isfinite(max_accel_m_s2) and max_accel_m_s2 > 0.0):
            raise ValueError(f"JerkLimiter: max_accel_m_s2 must be > 0, got {max_accel_m_s2}")
        if max_jerk_m_s3 is not None and not (math.isfinite(max_jerk_m_s3) and max_jerk_m_s3 > 0.0):
            raise ValueError(
                f"JerkLimiter: max_jerk_m_s3 must be > 0 or None (disabled), got {max_jerk_m_s3}"
            )
        if max_snap_m_s4 is None:
            max_snap_m_s4 = math.inf if max_jerk_m_s3 is None else max_jerk_m_s3 / (2.0 * dt_s)
        if not (max_snap_m_s4 > 0.0 and not math.isnan(max_snap_m_s4)):
            raise ValueError(f"JerkLimiter: max_snap_m_s4 must be > 0, got {max_snap_m_s4}")

        self._enabled = max_jerk_m_s3 is not None
        self._max_jerk = math.inf if max_jerk_m_s3 is None else float(max_jerk_m_s3)
        self._max_accel = float(max_accel_m_s2)
        self._max_snap = float(max_snap_m_s4)
        self._dt = float(dt_s)
        self._otg = ruckig.Ruckig(_NDOF, self._dt)
        self._inp = ruckig.InputParameter(_NDOF)
        self._out = ruckig.OutputParameter(_NDOF)
        self._inp.control_interface = ruckig.ControlInterface.Velocity
        self._inp.synchronization = ruckig.Synchronization.Phase
        self._inp.max_velocity = [math.inf] * _NDOF  # unused by the velocity interface
        self._inp.max_acceleration = [self._max_jerk] * _NDOF
        self._inp.max_jerk = [self._max_snap] * _NDOF
        self._inp.target_acceleration = [0.0] * _NDOF
        self._accel = np.zeros(_NDOF)
        self.fallback_count = 0
        """How many steps Ruckig failed and the plain rate limit was used (should stay 0)."""
        self.reset(np.zeros(_NDOF) if initial_accel_m_s2 is None else initial_accel_m_s2)

    @property
    def enabled(self) -> bool:
        """Whether the limiter changes its input at all."""
        return self._enabled

    @property
    def accel_m_s2(self) -> FloatArray:
        """The last output (a copy)."""
        return self._accel.copy()

    def reset(self, accel_m_s2: npt.ArrayLike) -> None:
        """Restarts from a known acceleration with zero jerk (e.g. on entering offboard, or after a failsafe).

        Args:
            accel_m_s2: (3,) finite acceleration, ENU; clamped to the bound.

        Raises:
            ValueError: on a wrong shape or non-finite value.
        """
        accel = self._checked(accel_m_s2, "accel_m_s2")
        self._accel = np.clip(accel, -self._max_accel, self._max_accel)
        self._inp.current_position = [0.0] * _NDOF
        self._inp.current_velocity = self._accel.tolist()
        self._inp.current_acceleration = [0.0] * _NDOF

    def step(self, accel_target_m_s2: npt.ArrayLike) -> FloatArray:
        """Advances one control period toward the target and returns the limited acceleration.

        Args:
            accel_target_m_s2: (3,) finite target acceleration, ENU.

        Returns:
            (3,) acceleration whose change per axis since the last step is at most ``max_jerk * dt``. The
            identity (a copy of the target) when the limiter is disabled.

        Raises:
            ValueError: on a wrong shape or non-finite target (the caller should have handled it: the limiter
                cannot invent a safe value).
        """
        target = self._checked(accel_target_m_s2, "accel_target_m_s2")
        if not self._enabled:
            self._accel = target.copy()
            return target
        target = np.clip(target, -self._max_accel, self._max_accel)
        self._inp.target_velocity = target.tolist()
        try:
            result = self._otg.update(self._inp, self._out)
        except (RuntimeError, ValueError):
            result = ruckig.Result.Error
        max_step = self._max_jerk * self._dt
        if result in (ruckig.Result.Working, ruckig.Result.Finished):
            proposed = np.asarray(self._out.new_velocity, dtype=np.float64)
            jerk_state = list(self._out.new_acceleration)
        else:
            self.fallback_count += 1
            proposed = target
            jerk_state = [0.0] * _NDOF
        new_accel = self._accel + np.clip(proposed - self._accel, -max_step, max_step)
        new_accel = np.clip(new_accel, -self._max_accel, self._max_accel)
        if not bool(np.all(np.isfinite(new_accel))):
            # Cannot happen with finite inputs and the clamps above; belt and braces for the flight loop.
            self.fallback_count += 1
            new_accel = self._accel + np.clip(target - self._accel, -max_step, max_step)
            jerk_state = [0.0] * _NDOF
        # The exactness clamp only shaves round-off (< 1e-9); that still counts as following Ruckig's plan.
        ruckig_followed = result in (ruckig.Result.Working, ruckig.Result.Finished) and bool(
            np.max(np.abs(new_accel - proposed)) < 1e-9
        )
        self._accel = new_accel
        if ruckig_followed:
            # Hand Ruckig its own state back unchanged: with an unchanged target it then keeps following the
            # trajectory it already planned instead of re-planning from a mid-course state every tick (which
            # would lose the phase synchronisation).
            self._out.pass_to_input(self._inp)
            if abs(self._inp.current_position[0]) > _POSITION_RESET:
                self._inp.current_position = [0.0] * _NDOF
        else:
            self._inp.current_position = [0.0] * _NDOF
            self._inp.current_velocity = new_accel.tolist()
            self._inp.current_acceleration = jerk_state
        return new_accel.copy()

    @staticmethod
    def _checked(value: npt.ArrayLike, name: str) -> FloatArray:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if arr.shape != (_NDOF,):
            raise ValueError(f"JerkLimiter: {name} must have shape (3,), got {np.shape(value)}")
        if not bool(np.all(np.isfinite(arr))):
            raise ValueError(f"JerkLimiter: {name} must be finite, got {arr.tolist()}")
        return arr
