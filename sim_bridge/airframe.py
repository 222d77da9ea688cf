"""The simulated airframe: one typed config with units, and the quadrotor MJCF built from it.

A 0.4 x 0.4 x 0.11 m X quadrotor carrying an OS1-class LiDAR (thesis 4.6.1), 1.3 kg. Rotor numbering and spin
directions follow PX4's quad-X (motor 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW),
index 0..3 here. Each rotor is a MuJoCo site actuator whose gear applies thrust along the rotor axis and the
drag reaction torque about it; MuJoCo's first-order ``filter`` actuator dynamics is the motor lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

GRAVITY_M_S2 = 9.81
VEHICLE_BODY = "quadrotor"
LIDAR_SITE = "lidar"
IMU_SITE = "imu"
ROTOR_NAMES = ("rotor_fr", "rotor_rl", "rotor_fl", "rotor_rr")


@dataclass(frozen=True, slots=True)
class AirframeConfig:
    """Physical parameters of the simulated quadrotor (SI units)."""

    mass_kg: float = 1.3
    # Principal moments of a 1.3 kg frame with battery and a 0.4 kg LiDAR on top.
    inertia_kg_m2: tuple[float, float, float] = (0.012, 0.012, 0.021)
    # Rotor centres sit on the diagonals: a 0.2 m arm at 45 deg gives the 0.4 m span of thesis 4.6.1.
    arm_length_m: float = 0.2
    rotor_radius_m: float = 0.0635
    body_size_m: tuple[float, float, float] = (0.4, 0.4, 0.11)
    # Max thrust per rotor. 2:1 thrust-to-weight, so that the collective 0.5 (PX4's MPC_THR_HOVER default)
    # hovers with a linear thrust model (THR_MDL_FAC = 0).
    max_thrust_per_rotor_n: float = 1.3 * GRAVITY_M_S2 / 2.0
    # Rotor drag torque per newton of thrust.
    yaw_torque_coeff_m: float = 0.016
    motor_time_constant_s: float = 0.03
    # Linear aerodynamic drag on the translational velocity and a small rotational damping.
    linear_drag_n_per_m_s: float = 0.25
    angular_drag_nm_per_rad_s: float = 0.002
    lidar_offset_flu_m: tuple[float, float, float] = (0.0, 0.0, 0.09)

    def __post_init__(self) -> None:
        if self.mass_kg <= 0 or min(self.inertia_kg_m2) <= 0:
            raise ValueError(f"mass and inertia must be positive: {self.mass_kg}, {self.inertia_kg_m2}")
        if self.max_thrust_per_rotor_n * 4 <= self.mass_kg * GRAVITY_M_S2:
            raise ValueError("the rotors cannot lift the airframe: 4 * max_thrust_per_rotor_n <= m g")
        if self.motor_time_constant_s <= 0:
            raise ValueError("motor_time_constant_s must be positive")

    @property
    def hover_thrust_norm(self) -> float:
        """Returns the collective normalized thrust that exactly balances gravity."""
        return self.mass_kg * GRAVITY_M_S2 / (4.0 * self.max_thrust_per_rotor_n)

    def rotor_positions_flu_m(self) -> npt.NDArray[np.float64]:
        """Returns the (4, 3) rotor centres in the body FLU frame, in PX4 motor order."""
        d = self.arm_length_m / math.sqrt(2.0)
        h = self.body_size_m[2] / 2.0
        # front-right, rear-left, front-left, rear-right (FLU: y is left).
        return np.array([[d, -d, h], [-d, d, h], [d, d, h], [-d, -d, h]])

    def rotor_spin_ccw(self) -> tuple[bool, bool, bool, bool]:
        """Returns, per rotor, whether it spins counter-clockwise seen from above (PX4 quad-X)."""
        return (True, True, False, False)


def quadrotor_mjcf_body(cfg: AirframeConfig, pos_enu_m: tuple[float, float, float]) -> str:
    """Returns the ``<body>`` element of the vehicle (free joint, collision box, sites)."""
    hx, hy, hz = (s / 2.0 for s in cfg.body_size_m)
    ixx, iyy, izz = cfg.inertia_kg_m2
    sites = []
    for name, (x, y, z) in zip(ROTOR_NAMES, cfg.rotor_positions_flu_m(), strict=True):
        sites.append(
            f'<site name="{name}" pos="{x:.4f} {y:.4f} {z:.4f}" type="cylinder" '
            f'size="{cfg.rotor_radius_m:.4f} 0.005" rgba="0.2 0.2 0.2 0.6"/>'
        )
    lx, ly, lz = cfg.lidar_offset_flu_m
    return f"""
    <body name="{VEHICLE_BODY}" pos="{pos_enu_m[0]} {pos_enu_m[1]} {pos_enu_m[2]}">
      <freejoint name="{VEHICLE_BODY}_root"/>
      <inertial pos="0 0 0" mass="{cfg.mass_kg}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="{VEHICLE_BODY}_hull" type="box" size="{hx} {hy} {hz}" rgba="0.8 0.3 0.1 1"
            contype="1" conaffinity="1" mass="0" friction="0.8 0.01 0.001"/>
      <site name="{IMU_SITE}" pos="0 0 0"/>
      <site name="{LIDAR_SITE}" pos="{lx} {ly} {lz}" size="0.03"/>
      {"".join(sites)}
    </body>"""


def quadrotor_mjcf_actuators(cfg: AirframeConfig) -> str:
    """Returns the ``<actuator>`` element: four lagged rotor actuators with ctrl in [0, 1]."""
    rows = []
    for name, ccw in zip(ROTOR_NAMES, cfg.rotor_spin_ccw(), strict=True):
        # A CCW rotor's drag turns the body clockwise seen from above: negative about FLU z.
        km = -cfg.yaw_torque_coeff_m if ccw else cfg.yaw_torque_coeff_m
        rows.append(
            f'<general name="{name}" site="{name}" gear="0 0 1 0 0 {km}" ctrllimited="true" ctrlrange="0 1" '
            f'dyntype="filter" dynprm="{cfg.motor_time_constant_s}" gaintype="fixed" '
            f'gainprm="{cfg.max_thrust_per_rotor_n}" biastype="none"/>'
        )
    return "<actuator>" + "".join(rows) + "</actuator>"


def build_mjcf(
    cfg: AirframeConfig,
    world_worldbody: str,
    spawn_enu_m: tuple[float, float, float],
    physics_dt_s: float,
) -> str:
    """Returns a complete MJCF: the world's geoms, the vehicle at ``spawn_enu_m`` and a ``hover`` keyframe."""
    hover = cfg.hover_thrust_norm
    x, y, z = spawn_enu_m
    return f"""<mujoco model="latentpilot_quadrotor">
  <compiler angle="radian"/>
  <option timestep="{physics_dt_s}" gravity="0 0 {-GRAVITY_M_S2}" integrator="implicitfast"/>
  <worldbody>
    {world_worldbody}
    {quadrotor_mjcf_body(cfg, spawn_enu_m)}
  </worldbody>
  {quadrotor_mjcf_actuators(cfg)}
  <keyframe>
    <key name="hover" qpos="{x} {y} {z} 1 0 0 0" ctrl="{hover} {hover} {hover} {hover}"
         act="{hover} {hover} {hover} {hover}"/>
  </keyframe>
</mujoco>"""
