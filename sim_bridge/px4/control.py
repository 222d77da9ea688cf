"""The PX4 multicopter control cascade, in ENU/FLU, compiled with numba.

position/velocity (mc_pos_control) -> thrust vector + yaw -> attitude (mc_att_control, quaternion P with
reduced attitude and yaw weight) -> body rates (mc_rate_control, PID with D on the measured angular
acceleration) -> normalized torque + thrust -> control allocation with PX4's sequential desaturation
(airmode off) -> four motor commands in [0, 1].

The laws follow PX4's AttitudeControl.cpp, RateControl.cpp, PositionControl.cpp and
ControlAllocationSequentialDesaturation.cpp (reference: shared/reference/px4_mavlink.md section 7). They
are frame-agnostic vector laws; this module runs them in the project's ENU/FLU frames. The outer loops
(position, attitude) run at a divisor of the physics rate, as PX4's do at the estimator / IMU rate, and the
rate loop at the physics rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from sim_bridge.airframe import GRAVITY_M_S2, AirframeConfig
from sim_bridge.px4.gains import (
    AttitudeGains,
    AxisGroupPositionGains,
    AxisRateGains,
    PositionGains,
    PositionLimits,
    RateGains,
)
from sim_bridge.px4.params import Params
from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint, Setpoint, VehicleState

__all__ = [
    "MODE_ATTITUDE",
    "MODE_OFF",
    "MODE_POSITION",
    "MODE_RATES",
    "AttitudeGains",
    "AxisGroupPositionGains",
    "AxisRateGains",
    "ControlOutput",
    "MulticopterController",
    "PositionGains",
    "PositionLimits",
    "RateGains",
    "allocate",
    "apply_drag",
    "attitude_from_thrust_dir",
    "attitude_law",
    "mixer_matrix",
    "position_law",
    "rate_law",
    "rate_loop_from_qvel",
    "rate_loop_step",
    "warm_up",
]

FloatArray = npt.NDArray[np.float64]

MODE_OFF = 0
MODE_POSITION = 1
MODE_ATTITUDE = 2
MODE_RATES = 3

# D-term low-pass as PX4's IMU_DGYRO_CUTOFF default.
_DGYRO_CUTOFF_HZ = 30.0
# Integrator attenuation for large rate errors (RateControl.cpp: 400 deg/s).
_I_FACTOR_RATE_RAD_S = math.radians(400.0)


# --- array layouts of the gains (sim_bridge.px4.gains) ----------------------------------------------------
# The compiled kernels take each loop's gains as the float64 array of its NamedTuple (``as_array``), because
# unboxing a tuple costs ~10x a numpy array at every 1 kHz call; they index it with these constants, derived
# from the field names so that the two cannot drift apart (numba folds module-level ints as constants).
# rate_law's rows are the body axes in the order of the rate vector (RateGains: roll, pitch, yaw).
_ROLL_P = AttitudeGains._fields.index("roll_p")
_PITCH_P = AttitudeGains._fields.index("pitch_p")
_YAW_P = AttitudeGains._fields.index("yaw_p")
_RATE_P = AxisRateGains._fields.index("p")
_RATE_I = AxisRateGains._fields.index("i")
_RATE_D = AxisRateGains._fields.index("d")
_RATE_FF = AxisRateGains._fields.index("ff")
_XY = PositionGains._fields.index("xy")
_Z = PositionGains._fields.index("z")
_POS_P = AxisGroupPositionGains._fields.index("pos_p")
_VEL_P = AxisGroupPositionGains._fields.index("vel_p")
_VEL_I = AxisGroupPositionGains._fields.index("vel_i")
_VEL_D = AxisGroupPositionGains._fields.index("vel_d")
_VEL_XY_MAX = PositionLimits._fields.index("vel_xy_max_m_s")
_VEL_UP_MAX = PositionLimits._fields.index("vel_up_max_m_s")
_VEL_DOWN_MAX = PositionLimits._fields.index("vel_down_max_m_s")
_HOVER_THRUST = PositionLimits._fields.index("hover_thrust_norm")
_THRUST_MIN = PositionLimits._fields.index("thrust_min_norm")
_THRUST_MAX = PositionLimits._fields.index("thrust_max_norm")
_TILT_MAX = PositionLimits._fields.index("tilt_max_rad")


# --- quaternion helpers (w, x, y, z), local to the compiled kernels ---------------------------------------


@numba.njit(cache=True)
def _qmul(a: FloatArray, b: FloatArray) -> FloatArray:
    out = np.empty(4)
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]
    return out


@numba.njit(cache=True)
def _qconj(q: FloatArray) -> FloatArray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


@numba.njit(cache=True)
def _qnormalize(q: FloatArray) -> FloatArray:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return q / n


@numba.njit(cache=True)
def _qcanonical(q: FloatArray) -> FloatArray:
    return -q if q[0] < 0.0 else q.copy()


@numba.njit(cache=True)
def _qrotate(q: FloatArray, v: FloatArray) -> FloatArray:
    p = np.array([0.0, v[0], v[1], v[2]])
    r = _qmul(_qmul(q, p), _qconj(q))
    return r[1:4].copy()


@numba.njit(cache=True)
def _dcm_z(q: FloatArray) -> FloatArray:
    """Body z axis expressed in the world frame."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array([2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z])


@numba.njit(cache=True)
def _quat_between(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Shortest rotation taking unit vector src onto dst (PX4's Quaternion(src, dst))."""
    cr = np.cross(src, dst)
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-6 and dt < 0.0:
        # Opposite vectors: 180 deg about any axis orthogonal to src.
        ax = np.abs(src)
        if ax[0] < ax[1]:
            if ax[0] < ax[2]:
                o = np.array([1.0, 0.0, 0.0])
            else:
                o = np.array([0.0, 0.0, 1.0])
        elif ax[1] < ax[2]:
            o = np.array([0.0, 1.0, 0.0])
        else:
            o = np.array([0.0, 0.0, 1.0])
        c = np.cross(src, o)
        return _qnormalize(np.array([0.0, c[0], c[1], c[2]]))
    return _qnormalize(np.array([dt + 1.0, cr[0], cr[1], cr[2]]))


@numba.njit(cache=True)
def attitude_law(
    q: FloatArray,
    qd_in: FloatArray,
    yaw_rate_ff: float,
    yaw_weight: float,
    gain: FloatArray,
    rate_max: FloatArray,
) -> FloatArray:
    """Returns body-rate setpoints (FLU, rad/s) from the PX4 quaternion attitude law.

    Args:
        q: current attitude (ENU <- FLU).
        qd_in: desired attitude.
        yaw_rate_ff: yaw-rate feed-forward about world z (rad/s); NaN for none.
        yaw_weight: MC_YAW_WEIGHT.
        gain: ``AttitudeGains.as_array()``.
        rate_max: per-axis rate limits, rad/s.
    """
    qd = _qnormalize(qd_in)
    e_z = _dcm_z(q)
    e_z_d = _dcm_z(qd)
    qd_red = _quat_between(e_z, e_z_d)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        # Thrust axes exactly opposite: full attitude control already gives the right roll/pitch mix.
        qd_red = qd.copy()
    else:
        qd_red = _qmul(qd_red, q)
    q_mix = _qcanonical(_qmul(_qconj(qd_red), qd))
    w0 = min(max(q_mix[0], -1.0), 1.0)
    w3 = min(max(q_mix[3], -1.0), 1.0)
    qd = _qmul(
        qd_red,
        np.array([math.cos(yaw_weight * math.acos(w0)), 0.0, 0.0, math.sin(yaw_weight * math.asin(w3))]),
    )
    qe = _qcanonical(_qmul(_qconj(q), qd))
    k_yaw = gain[_YAW_P] / yaw_weight if yaw_weight > 1e-4 else gain[_YAW_P]
    rates = np.array([2.0 * qe[1] * gain[_ROLL_P], 2.0 * qe[2] * gain[_PITCH_P], 2.0 * qe[3] * k_yaw])
    if math.isfinite(yaw_rate_ff):
        world_z_in_body = _qrotate(_qconj(q), np.array([0.0, 0.0, 1.0]))
        rates += world_z_in_body * yaw_rate_ff
    for i in range(3):
        rates[i] = min(max(rates[i], -rate_max[i]), rate_max[i])
    return rates


@numba.njit(cache=True)
def rate_law(
    rates_sp: FloatArray,
    rates: FloatArray,
    ang_accel: FloatArray,
    integ: FloatArray,
    gains: FloatArray,
    int_lim: FloatArray,
    dt: float,
    freeze_integrator: bool,
) -> FloatArray:
    """Returns normalized body torques (FLU) from PX4's rate PID; updates ``integ`` in place.

    Args:
        gains: ``RateGains.as_array()``: rows roll, pitch, yaw; columns P, I, D, FF.
    """
    torque = np.empty(3)
    for i in range(3):
        sp = rates_sp[i]
        if not math.isfinite(sp):
            # PX4: an uncontrolled axis tracks the measured rate, i.e. zero error.
            sp = rates[i]
        e = sp - rates[i]
        torque[i] = (
            gains[i, _RATE_P] * e + integ[i] - gains[i, _RATE_D] * ang_accel[i] + gains[i, _RATE_FF] * sp
        )
        if not freeze_integrator:
            i_factor = max(0.0, 1.0 - (e / _I_FACTOR_RATE_RAD_S) ** 2)
            integ[i] = min(max(integ[i] + i_factor * gains[i, _RATE_I] * e * dt, -int_lim[i]), int_lim[i])
    return torque


@numba.njit(cache=True)
def _desaturation_gain(vec: FloatArray, sp: FloatArray) -> float:
    k_min = 0.0
    k_max = 0.0
    for i in range(sp.shape[0]):
        if abs(vec[i]) < 1e-6:
            continue
        if sp[i] < 0.0:
            k = (0.0 - sp[i]) / vec[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if sp[i] > 1.0:
            k = (1.0 - sp[i]) / vec[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


@numba.njit(cache=True)
def _desaturate(sp: FloatArray, vec: FloatArray, min_gain: float, max_gain: float) -> None:
    g = min(max(_desaturation_gain(vec, sp), min_gain), max_gain)
    sp += g * vec
    # A second pass with half the gain, as PX4 does, centres the remaining saturation.
    g = 0.5 * min(max(_desaturation_gain(vec, sp), min_gain), max_gain)
    sp += g * vec


@numba.njit(cache=True)
def allocate(torque: FloatArray, thrust: float, mix: FloatArray) -> FloatArray:
    """Returns motor commands in [0, 1] (PX4 sequential desaturation with airmode disabled).

    Args:
        torque: normalized roll, pitch, yaw torque.
        thrust: collective normalized thrust.
        mix: (4, 3) normalized pseudo-inverse of the effectiveness matrix.
    """
    n = mix.shape[0]
    ones = np.ones(n)
    sp = np.empty(n)
    for i in range(n):
        sp[i] = thrust + mix[i, 0] * torque[0] + mix[i, 1] * torque[1]
    # Never increase thrust to unsaturate (airmode off), then trade roll and pitch authority.
    _desaturate(sp, ones, -1e9, 0.0)
    _desaturate(sp, mix[:, 0].copy(), -1e9, 1e9)
    _desaturate(sp, mix[:, 1].copy(), -1e9, 1e9)
    yaw_vec = mix[:, 2].copy()
    sp += yaw_vec * torque[2]
    # Yaw gives way first; then allow up to 15 % thrust reduction for yaw authority at full thrust.
    _desaturate(sp, yaw_vec, -1e9, 1e9)
    _desaturate(sp, ones, -0.15, 0.0)
    for i in range(n):
        sp[i] = min(max(sp[i], 0.0), 1.0)
    return sp


@numba.njit(cache=True)
def rate_loop_step(
    gyro: FloatArray,
    rates_sp: FloatArray,
    thrust: float,
    prev_gyro: FloatArray,
    ang_accel: FloatArray,
    integ: FloatArray,
    gains: FloatArray,
    int_lim: FloatArray,
    mix: FloatArray,
    dt: float,
    dgyro_alpha: float,
    freeze_integrator: bool,
    motors_out: FloatArray,
) -> None:
    """One rate-loop tick: D-term filter, rate PID, allocation; writes ``motors_out`` in place.

    Fused into one compiled call because it runs at the physics rate (1 kHz), where Python overhead
    per small numpy operation would dominate the simulator's real-time factor.
    """
    for i in range(3):
        ang_accel[i] += dgyro_alpha * ((gyro[i] - prev_gyro[i]) / dt - ang_accel[i])
        prev_gyro[i] = gyro[i]
    torque = rate_law(rates_sp, gyro, ang_accel, integ, gains, int_lim, dt, freeze_integrator)
    motors = allocate(torque, thrust, mix)
    for i in range(motors.shape[0]):
        motors_out[i] = motors[i]


@numba.njit(cache=True)
def rate_loop_from_qvel(
    qvel: FloatArray,
    gyro_noise: FloatArray,
    gyro_out: FloatArray,
    rates_sp: FloatArray,
    thrust: float,
    prev_gyro: FloatArray,
    ang_accel: FloatArray,
    integ: FloatArray,
    gains: FloatArray,
    int_lim: FloatArray,
    mix: FloatArray,
    dt: float,
    dgyro_alpha: float,
    freeze_integrator: bool,
    motors_out: FloatArray,
    ctrl_out: FloatArray,
) -> None:
    """``rate_loop_step`` on the gyro the simulator measures (body rates ``qvel[3:6]`` plus noise), writing the
    motor commands into ``motors_out`` and the actuators ``ctrl_out``: the simulator's whole 1 kHz control work
    in one compiled call."""
    for i in range(3):
        gyro_out[i] = qvel[3 + i] + gyro_noise[i]
    rate_loop_step(
        gyro_out, rates_sp, thrust, prev_gyro, ang_accel, integ, gains, int_lim, mix, dt, dgyro_alpha,
        freeze_integrator, motors_out,
    )  # fmt: skip
    for i in range(motors_out.shape[0]):
        ctrl_out[i] = motors_out[i]


@numba.njit(cache=True)
def apply_drag(
    qvel: FloatArray, qpos: FloatArray, linear_drag: float, angular_drag: float, xfrc_out: FloatArray
) -> None:
    """Writes linear drag (world frame) and rotational damping (body rates rotated to world) into xfrc."""
    for i in range(3):
        xfrc_out[i] = -linear_drag * qvel[i]
    w = -angular_drag * qvel[3:6]
    r = _qrotate(qpos[3:7].copy(), w)
    for i in range(3):
        xfrc_out[3 + i] = r[i]


@numba.njit(cache=True)
def attitude_from_thrust_dir(body_z: FloatArray, yaw: float) -> FloatArray:
    """Returns the attitude whose z axis is ``body_z`` and whose heading is ``yaw`` (ENU, from east)."""
    # PX4 ControlMath::bodyzToAttitude: the forward axis stays in the vertical plane of the heading.
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    x_b = np.cross(y_c, body_z)
    n = math.sqrt(x_b[0] ** 2 + x_b[1] ** 2 + x_b[2] ** 2)
    if n < 1e-6:
        # Thrust axis horizontal and along the heading: any forward axis orthogonal to it will do.
        x_b = np.array([0.0, 0.0, 1.0])
    else:
        x_b /= n
    y_b = np.cross(body_z, x_b)
    m00, m01, m02 = x_b[0], y_b[0], body_z[0]
    m10, m11, m12 = x_b[1], y_b[1], body_z[1]
    m20, m21, m22 = x_b[2], y_b[2], body_z[2]
    tr = m00 + m11 + m22
    q = np.empty(4)
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q[0] = 0.25 * s
        q[1] = (m21 - m12) / s
        q[2] = (m02 - m20) / s
        q[3] = (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q[0] = (m21 - m12) / s
        q[1] = 0.25 * s
        q[2] = (m01 + m10) / s
        q[3] = (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q[0] = (m02 - m20) / s
        q[1] = (m01 + m10) / s
        q[2] = 0.25 * s
        q[3] = (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q[0] = (m10 - m01) / s
        q[1] = (m02 + m20) / s
        q[2] = (m12 + m21) / s
        q[3] = 0.25 * s
    return _qcanonical(_qnormalize(q))


@numba.njit(cache=True)
def position_law(
    pos: FloatArray,
    vel: FloatArray,
    pos_sp: FloatArray,
    vel_ff: FloatArray,
    acc_ff: FloatArray,
    vel_integ: FloatArray,
    vel_deriv: FloatArray,
    gains: FloatArray,
    limits: FloatArray,
    dt: float,
    freeze_integrator: bool,
) -> tuple[FloatArray, float]:
    """Returns (thrust direction in ENU, collective normalized thrust) from PX4's position control.

    NaN components of the setpoints mean "not controlled" on that axis.

    Args:
        gains: ``PositionGains.as_array()``: rows horizontal, vertical; columns pos P, vel P, I, D.
        limits: ``PositionLimits.as_array()``.
    """
    vel_sp = np.zeros(3)
    vel_active = np.zeros(3, dtype=np.bool_)
    for i in range(3):
        kp = gains[_XY if i < 2 else _Z, _POS_P]
        v = 0.0
        active = False
        if math.isfinite(pos_sp[i]):
            v += kp * (pos_sp[i] - pos[i])
            active = True
        if math.isfinite(vel_ff[i]):
            v += vel_ff[i]
            active = True
        vel_sp[i] = v
        vel_active[i] = active
    # Velocity limits: horizontal norm, then climb/descent.
    vxy = math.sqrt(vel_sp[0] ** 2 + vel_sp[1] ** 2)
    if vxy > limits[_VEL_XY_MAX]:
        vel_sp[0] *= limits[_VEL_XY_MAX] / vxy
        vel_sp[1] *= limits[_VEL_XY_MAX] / vxy
    vel_sp[2] = min(max(vel_sp[2], -limits[_VEL_DOWN_MAX]), limits[_VEL_UP_MAX])
    acc = np.zeros(3)
    for i in range(3):
        group = _XY if i < 2 else _Z
        p = gains[group, _VEL_P]
        ki = gains[group, _VEL_I]
        kd = gains[group, _VEL_D]
        if vel_active[i]:
            e = vel_sp[i] - vel[i]
            acc[i] = p * e + vel_integ[i] - kd * vel_deriv[i]
            if not freeze_integrator:
                vel_integ[i] += ki * e * dt
                # Bound the integrator to a generous acceleration so it cannot wind up for ever.
                vel_integ[i] = min(max(vel_integ[i], -GRAVITY_M_S2), GRAVITY_M_S2)
        if math.isfinite(acc_ff[i]):
            acc[i] += acc_ff[i]
    hover = limits[_HOVER_THRUST]
    # PX4 accelerationControl: the direction uses g for the vertical part, the magnitude uses a_z.
    body_z = np.array([acc[0], acc[1], GRAVITY_M_S2])
    body_z /= math.sqrt(body_z[0] ** 2 + body_z[1] ** 2 + body_z[2] ** 2)
    tilt = math.acos(min(max(body_z[2], -1.0), 1.0))
    tilt_max = limits[_TILT_MAX]
    if tilt > tilt_max:
        h = math.sqrt(body_z[0] ** 2 + body_z[1] ** 2)
        s = math.sin(tilt_max)
        body_z = np.array([body_z[0] / h * s, body_z[1] / h * s, math.cos(tilt_max)])
    thrust = (acc[2] + GRAVITY_M_S2) * (hover / GRAVITY_M_S2) / body_z[2]
    thrust = min(max(thrust, limits[_THRUST_MIN]), limits[_THRUST_MAX])
    return body_z, thrust


def mixer_matrix(cfg: AirframeConfig) -> FloatArray:
    """Returns the (4, 3) normalized torque mix, normalized the way PX4's allocator does for multicopters."""
    pos = cfg.rotor_positions_flu_m()
    km = np.array(
        [-cfg.yaw_torque_coeff_m if ccw else cfg.yaw_torque_coeff_m for ccw in cfg.rotor_spin_ccw()]
    )
    # Effectiveness of unit rotor thrusts on body torque (FLU): r x (0, 0, T).
    effectiveness = np.vstack([pos[:, 1], -pos[:, 0], km])
    mix = np.linalg.pinv(effectiveness)
    n = mix.shape[0]
    rp_scale = max(
        math.sqrt(float(np.sum(mix[:, 0] ** 2)) / (n / 2.0)),
        math.sqrt(float(np.sum(mix[:, 1] ** 2)) / (n / 2.0)),
    )
    mix[:, 0] /= rp_scale
    mix[:, 1] /= rp_scale
    mix[:, 2] /= float(np.max(mix[:, 2]))
    return np.ascontiguousarray(mix)


@dataclass(slots=True)
class ControlOutput:
    """What the cascade is doing, for telemetry (ATTITUDE_TARGET) and logging."""

    attitude_sp_enu_flu: FloatArray
    rates_sp_flu_rad_s: FloatArray
    thrust_norm: float


class MulticopterController:
    """Stateful wrapper around the compiled laws: outer loops at ``update_outer``, rate loop at ``update_rates``."""

    def __init__(self, airframe: AirframeConfig, params: Params) -> None:
        self._params = params
        self._mix = mixer_matrix(airframe)
        self.mode = MODE_OFF
        self.attitude_sp = np.array([1.0, 0.0, 0.0, 0.0])
        self.rates_sp = np.zeros(3)
        self.thrust_norm = 0.0
        self._yaw_rate_ff = math.nan
        self._rate_integ = np.zeros(3)
        self._vel_integ = np.zeros(3)
        self._prev_gyro = np.zeros(3)
        self._ang_accel = np.zeros(3)
        self._prev_vel = np.zeros(3)
        self._vel_deriv = np.zeros(3)
        self.motors = np.zeros(4)
        self._dgyro_dt = 0.0
        self._dgyro_alpha = 0.0
        self.refresh_params()

    def refresh_params(self) -> None:
        """Re-reads gains and limits from the parameter table (call after a PARAM_SET)."""
        p = self._params
        self.attitude_gains = AttitudeGains(p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_YAW_P"])
        self.rate_gains = RateGains(
            roll=AxisRateGains(p["MC_ROLLRATE_P"], p["MC_ROLLRATE_I"], p["MC_ROLLRATE_D"], 0.0),
            pitch=AxisRateGains(p["MC_PITCHRATE_P"], p["MC_PITCHRATE_I"], p["MC_PITCHRATE_D"], 0.0),
            yaw=AxisRateGains(p["MC_YAWRATE_P"], p["MC_YAWRATE_I"], p["MC_YAWRATE_D"], 0.0),
        )
        self.position_gains = PositionGains(
            xy=AxisGroupPositionGains(
                p["MPC_XY_P"], p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_D_ACC"]
            ),
            z=AxisGroupPositionGains(
                p["MPC_Z_P"], p["MPC_Z_VEL_P_ACC"], p["MPC_Z_VEL_I_ACC"], p["MPC_Z_VEL_D_ACC"]
            ),
        )
        self.position_limits = PositionLimits(
            vel_xy_max_m_s=p["MPC_XY_VEL_MAX"],
            vel_up_max_m_s=p["MPC_Z_VEL_MAX_UP"],
            vel_down_max_m_s=p["MPC_Z_VEL_MAX_DN"],
            hover_thrust_norm=p["MPC_THR_HOVER"],
            thrust_min_norm=p["MPC_THR_MIN"],
            thrust_max_norm=p["MPC_THR_MAX"],
            tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]),
        )
        # The arrays the kernels take, built once per parameter change rather than at every call.
        self._att_gain = self.attitude_gains.as_array()
        self._rate_max = np.radians([p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"], p["MC_YAWRATE_MAX"]])
        self._rate_gains = self.rate_gains.as_array()
        self._int_lim = np.array([p["MC_RR_INT_LIM"], p["MC_PR_INT_LIM"], p["MC_YR_INT_LIM"]])
        self._pos_gains = self.position_gains.as_array()
        self._pos_limits = self.position_limits.as_array()
        self._yaw_weight = p["MC_YAW_WEIGHT"]

    def reset(self) -> None:
        """Clears integrators and filters (PX4 resets them on disarm)."""
        self._rate_integ[:] = 0.0
        self._vel_integ[:] = 0.0
        self._ang_accel[:] = 0.0
        self._vel_deriv[:] = 0.0
        self.motors[:] = 0.0
        self.rates_sp[:] = 0.0
        self.thrust_norm = 0.0

    def update_outer(self, target: Setpoint | None, est: VehicleState, dt_s: float, landed: bool) -> None:
        """Runs the position and attitude loops for ``target`` on the estimated state."""
        if target is None:
            if self.mode != MODE_OFF:
                self.reset()
            self.mode = MODE_OFF
            return
        vel = est.velocity_enu_m_s
        alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * 5.0))
        # vel_deriv += alpha * ((vel - prev_vel) / dt - vel_deriv), element by element on Python floats (the same
        # IEEE operations; at 250 Hz the array temporaries cost more than the arithmetic).
        deriv, prev = self._vel_deriv, self._prev_vel
        for i, (v, p, dv) in enumerate(zip(vel.tolist(), prev.tolist(), deriv.tolist(), strict=True)):
            deriv[i] = dv + alpha * ((v - p) / dt_s - dv)
        prev[:] = vel
        q = est.quat_enu_flu
        if isinstance(target, PositionSetpoint):
            self.mode = MODE_POSITION
            body_z, thrust = position_law(
                est.position_enu_m,
                vel,
                target.position_enu_m,
                target.velocity_enu_m_s,
                target.accel_enu_m_s2,
                self._vel_integ,
                self._vel_deriv,
                self._pos_gains,
                self._pos_limits,
                dt_s,
                landed,
            )
            yaw = target.yaw_enu_rad if math.isfinite(target.yaw_enu_rad) else _yaw_of(q)
            self.attitude_sp = attitude_from_thrust_dir(body_z, yaw)
            self.thrust_norm = thrust
            self._yaw_rate_ff = target.yaw_rate_enu_rad_s
        elif isinstance(target, AttitudeSetpoint):
            self.mode = MODE_ATTITUDE
            self.attitude_sp = np.asarray(target.quat_enu_flu, dtype=np.float64)
            self.thrust_norm = min(max(float(target.thrust_norm), 0.0), 1.0)
            self._yaw_rate_ff = target.yaw_rate_ff_rad_s
        elif isinstance(target, BodyRateSetpoint):
            self.mode = MODE_RATES
            self.rates_sp = np.asarray(target.rates_flu_rad_s, dtype=np.float64).copy()
            self.thrust_norm = min(max(float(target.thrust_norm), 0.0), 1.0)
            return
        else:
            raise TypeError(f"unsupported setpoint {type(target).__name__}")
        self.rates_sp = attitude_law(
            q, self.attitude_sp, self._yaw_rate_ff, self._yaw_weight, self._att_gain, self._rate_max
        )

    def update_rates_into(
        self,
        qvel: FloatArray,
        gyro_noise_flu_rad_s: FloatArray,
        gyro_out: FloatArray,
        dt_s: float,
        landed: bool,
        ctrl_out: FloatArray,
    ) -> None:
        """``update_rates`` on ``qvel[3:6] + gyro_noise`` (written to ``gyro_out``), motors copied to ``ctrl_out``.

        The simulator's per-physics-step entry point: the same arithmetic as ``update_rates`` in one call.
        """
        if self.mode == MODE_OFF:
            np.add(qvel[3:6], gyro_noise_flu_rad_s, out=gyro_out)
            self.motors[:] = 0.0
            ctrl_out[:] = self.motors
            return
        if dt_s != self._dgyro_dt:
            self._dgyro_dt = dt_s
            self._dgyro_alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * _DGYRO_CUTOFF_HZ))
        rate_loop_from_qvel(
            qvel, gyro_noise_flu_rad_s, gyro_out, self.rates_sp, self.thrust_norm, self._prev_gyro,
            self._ang_accel, self._rate_integ, self._rate_gains, self._int_lim, self._mix, dt_s,
            self._dgyro_alpha, landed, self.motors, ctrl_out,
        )  # fmt: skip

    def update_rates(self, gyro_flu_rad_s: FloatArray, dt_s: float, landed: bool) -> FloatArray:
        """Runs the rate loop and the allocator; returns the four motor commands in [0, 1] (a live buffer)."""
        if self.mode == MODE_OFF:
            self.motors[:] = 0.0
            return self.motors
        if dt_s != self._dgyro_dt:
            self._dgyro_dt = dt_s
            self._dgyro_alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * _DGYRO_CUTOFF_HZ))
        rate_loop_step(
            gyro_flu_rad_s,
            self.rates_sp,
            self.thrust_norm,
            self._prev_gyro,
            self._ang_accel,
            self._rate_integ,
            self._rate_gains,
            self._int_lim,
            self._mix,
            dt_s,
            self._dgyro_alpha,
            landed,
            self.motors,
        )
        return self.motors


def _yaw_of(q: FloatArray) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


_WARM = False


def warm_up() -> None:
    """Compiles (or loads from numba's cache) every kernel of the cascade once.

    numba compiles a kernel on its first call; unwarmed, the position loop would compile the first time a
    client switches to Takeoff or Hold, stalling a wall-clock-paced SITL for seconds in mid-flight.
    """
    global _WARM
    if _WARM:
        return
    q = np.array([1.0, 0.0, 0.0, 0.0])
    z3 = np.zeros(3)
    nan3 = np.full(3, np.nan)
    attitude_law(q, q, math.nan, 0.4, np.ones(3), np.ones(3))
    rate_law(z3, z3, z3, np.zeros(3), np.zeros((3, 4)), np.ones(3), 0.001, False)
    mix = mixer_matrix(AirframeConfig())
    allocate(z3, 0.5, mix)
    rate_loop_step(
        z3,
        z3,
        0.5,
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros((3, 4)),
        np.ones(3),
        mix,
        0.001,
        0.1,
        False,
        np.zeros(4),
    )
    rate_loop_from_qvel(
        np.zeros(6), z3, np.zeros(3), z3, 0.5, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 4)),
        np.ones(3), mix, 0.001, 0.1, False, np.zeros(4), np.zeros(4),
    )  # fmt: skip
    apply_drag(np.zeros(6), np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), 0.1, 0.01, np.zeros(6))
    position_law(
        z3,
        z3,
        z3,
        nan3,
        nan3,
        np.zeros(3),
        np.zeros(3),
        np.ones((2, 4)),
        np.array([12.0, 3.0, 1.5, 0.5, 0.12, 1.0, 0.7]),
        0.004,
        False,
    )
    attitude_from_thrust_dir(np.array([0.0, 0.0, 1.0]), 0.0)
    _WARM = True
