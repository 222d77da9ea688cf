"""A simple LiPo pack model for BATTERY_STATUS / SYS_STATUS telemetry and the arming check.

Open-circuit cell voltage is a piecewise-linear function of the state of charge (a typical LiPo discharge
curve), the terminal voltage sags by the current times the internal resistance, and the current follows the
collective thrust. Rotor power grows with thrust to the 3/2 (momentum theory), so the current does too:
``current = idle + (max - idle) * thrust_norm ** 1.5``. The defaults (4S, 5000 mAh, 45 A at full thrust,
~16 A at hover thrust 0.5) suit a ~1.5 kg quadrotor, the x500 class PX4's SITL flies.
"""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.px4.params import Params

# Typical LiPo open-circuit cell voltage against state of charge (fraction), resting, 25 degC.
_SOC_POINTS = np.array([0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0])
_CELL_OCV_V = np.array([3.27, 3.61, 3.69, 3.73, 3.77, 3.79, 3.82, 3.87, 3.92, 3.97, 4.10, 4.20])


class Battery:
    """A LiPo pack discharged by the motors.

    Args:
        cells: number of cells in series.
        capacity_mah: usable capacity, mAh.
        initial_soc: state of charge at boot, in [0, 1].
        internal_resistance_ohm_per_cell: cell internal resistance, ohm.
        idle_current_a: avionics draw with the motors stopped, A.
        max_current_a: current at full collective thrust, A.
    """

    def __init__(
        self,
        cells: int = 4,
        capacity_mah: float = 5000.0,
        initial_soc: float = 1.0,
        internal_resistance_ohm_per_cell: float = 0.004,
        idle_current_a: float = 0.5,
        max_current_a: float = 45.0,
    ) -> None:
        if cells < 1 or capacity_mah <= 0.0:
            raise ValueError("a battery needs at least one cell and a positive capacity")
        self._cells = int(cells)
        self._capacity_mah = float(capacity_mah)
        self._soc = min(max(float(initial_soc), 0.0), 1.0)
        self._r_cell_ohm = float(internal_resistance_ohm_per_cell)
        self._idle_current_a = float(idle_current_a)
        self._max_current_a = float(max_current_a)
        self._current_a = self._idle_current_a
        self._consumed_mah = 0.0

    @classmethod
    def from_params(cls, params: Params, initial_soc: float = 1.0) -> Battery:
        """Builds the pack PX4's BAT1_N_CELLS and BAT1_CAPACITY describe."""
        capacity = params["BAT1_CAPACITY"]
        return cls(
            cells=int(params["BAT1_N_CELLS"]),
            capacity_mah=capacity if capacity > 0.0 else 5000.0,
            initial_soc=initial_soc,
        )

    def update(self, dt_s: float, collective_thrust_norm: float) -> None:
        """Discharges the pack for ``dt_s`` seconds at the current the thrust draws.

        Args:
            dt_s: time step, s (non-positive or non-finite steps are ignored).
            collective_thrust_norm: normalized collective thrust in [0, 1] (0 when disarmed).
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            return
        thrust = collective_thrust_norm if math.isfinite(collective_thrust_norm) else 0.0
        thrust = min(max(thrust, 0.0), 1.0)
        self._current_a = self._idle_current_a + (self._max_current_a - self._idle_current_a) * thrust**1.5
        used_mah = self._current_a * dt_s / 3.6  # A * s -> mAh
        self._consumed_mah += used_mah
        self._soc = max(0.0, self._soc - used_mah / self._capacity_mah)

    @property
    def cells(self) -> int:
        """Number of cells in series."""
        return self._cells

    @property
    def remaining_frac(self) -> float:
        """State of charge in [0, 1]."""
        return self._soc

    @property
    def current_a(self) -> float:
        """Current drawn at the last update, A."""
        return self._current_a

    @property
    def consumed_mah(self) -> float:
        """Charge drawn since boot, mAh."""
        return self._consumed_mah

    @property
    def cell_voltages_v(self) -> list[float]:
        """Terminal voltage of each cell under the present load, V (the cells are balanced)."""
        ocv = float(np.interp(self._soc, _SOC_POINTS, _CELL_OCV_V))
        return [ocv - self._current_a * self._r_cell_ohm] * self._cells

    @property
    def voltage_v(self) -> float:
        """Pack terminal voltage under the present load, V."""
        return float(sum(self.cell_voltages_v))
