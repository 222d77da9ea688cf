"""The autopilot's telemetry: every message PX4 SITL streams or sends on request, built from the simulator.

Values follow ``shared/reference/px4_mavlink.md`` (HEARTBEAT section 2, SYS_STATUS health bits 3.3, the
identity in AUTOPILOT_VERSION). The project is ENU/FLU inside; every NED/FRD value goes through
``sim_bridge.frames``. Positions map to latitude/longitude flat-earth around the configured home.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as M

from sim_bridge import frames
from sim_bridge.mavlink.config import MavlinkConfig
from sim_bridge.mavlink.ports import SimLike
from sim_bridge.mavlink.wire import (
    ATT_IGNORE_PITCH_RATE,
    ATT_IGNORE_ROLL_RATE,
    ATT_IGNORE_YAW_RATE,
    INT16_MAX,
    UINT16_MAX,
    clip_i16,
    euler_ned_frd,
    isa_pressure_hpa,
    rotate_to_body,
)

# PX4 capability bits (mavlink_main.cpp send_autopilot_capabilities), without FTP: there is no MAVLink FTP.
AUTOPILOT_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | 256  # SET_ACTUATOR_TARGET (renamed RESERVED2 in current common.xml; PX4 still sets it)
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
# flight_sw_version = major << 24 | minor << 16 | patch << 8 | type (255 = FIRMWARE_VERSION_TYPE_OFFICIAL).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
# The "git hash" this SITL reports: 10 hex digits, as PX4 keeps only the first 5 bytes of its hash.
FLIGHT_SW_GIT_HASH = "4c5053494d"  # "LPSIM" in ASCII
# The vendor version PX4 reports unless a vendor release tag is set: none, 0.0.0.
FLIGHT_SW_VENDOR_VERSION = (0, 0, 0)


def _custom_version_bytes(git_hash: str, vendor: tuple[int, int, int] | None) -> list[int]:
    """PX4's uint8[8] *_custom_version: the git hash as a little-endian uint64, vendor in bytes 0-2.

    PX4 (mavlink_main.cpp send_autopilot_capabilities) parses the hash's first 16 hex digits into a uint64,
    masks it to its top 5 bytes and memcpy's it, then, for flight_custom_version only, overwrites bytes 0-2
    with the vendor version (patch, minor, major). MAVSDK's info plugin decodes exactly this layout (vendor
    major/minor/patch = bytes 2/1/0, git hash = the bytes read from the top), so any other content shows up
    there as a nonsense vendor version.
    """
    binary = int(git_hash.ljust(16, "0")[:16], 16) & 0xFFFF_FFFF_FF00_0000
    out = list(binary.to_bytes(8, "little"))
    if vendor is not None:
        major, minor, patch = vendor
        out[0:3] = [patch & 0xFF, minor & 0xFF, major & 0xFF]
    return out


# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR): what MAVSDK reads for health, plus the battery.
_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
_EXTENSION_USED = 0x80000000
_EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH
# Geomagnetic field at the PX4 SITL home (Zurich), NED, gauss.
_MAG_NED_GAUSS = np.array([0.216, 0.017, 0.421])


class Telemetry:
    """Builds the telemetry messages from the simulator's state, one method per message.

    Args:
        sim: the simulator (see :class:`SimLike`).
        config: home position and ids.
        counters: the autopilot's counters (SYS_STATUS reports the malformed-packet count as its errors).
    """

    def __init__(self, sim: SimLike, config: MavlinkConfig, counters: dict[str, int]) -> None:
        self._sim = sim
        self._cfg = config
        self._counters = counters
        # Where the configured lat/lon/alt is, world ENU: home at boot (set by the autopilot's first service).
        self.geo_origin_enu_m: np.ndarray | None = None

    def builders(self) -> dict[str, Callable[[], M.MAVLink_message | None]]:
        """The builder of each message, by MAVLink name (None from a builder: nothing to send now)."""
        return {
            "HEARTBEAT": self._heartbeat,
            "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "ATTITUDE": self._attitude,
            "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "ODOMETRY": self._odometry,
            "HIGHRES_IMU": self._highres_imu,
            "ALTITUDE": self._altitude,
            "SCALED_PRESSURE": self._scaled_pressure,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "HOME_POSITION": self._home_position,
            "BATTERY_STATUS": self._battery_status,
            "TIMESYNC": self._timesync_request,
            "ATTITUDE_TARGET": self._attitude_target,
            "GPS_RAW_INT": self._gps_raw_int,
            "VFR_HUD": self._vfr_hud,
            "SERVO_OUTPUT_RAW": self._servo_output_raw,
            "SYSTEM_TIME": self._system_time,
            "GPS_GLOBAL_ORIGIN": self._gps_global_origin,
            "AUTOPILOT_VERSION": self._autopilot_version,
            "FLIGHT_INFORMATION": self._flight_information,
        }

    def time_boot_ms(self) -> int:
        return int(self._sim.time_s * 1000.0) & 0xFFFFFFFF

    def enu_to_geo(self, p_enu: np.ndarray) -> tuple[float, float, float]:
        """Flat-earth lat (deg), lon (deg), alt AMSL (m) of a world ENU point."""
        origin = self.geo_origin_enu_m if self.geo_origin_enu_m is not None else np.zeros(3)
        d = np.asarray(p_enu, dtype=np.float64) - origin
        lat0 = self._cfg.home_lat_deg
        lat = lat0 + math.degrees(float(d[1]) / _EARTH_RADIUS_M)
        lon = self._cfg.home_lon_deg + math.degrees(
            float(d[0]) / (_EARTH_RADIUS_M * math.cos(math.radians(lat0)))
        )
        return lat, lon, self._cfg.home_alt_amsl_m + float(d[2])

    def home_alt_amsl_m(self) -> float:
        return self.enu_to_geo(np.asarray(self._sim.home_enu_m, dtype=np.float64))[2]

    def _heartbeat(self) -> M.MAVLink_message:
        c = self._sim.commander
        return M.MAVLink_heartbeat_message(
            int(self._sim.params["MAV_TYPE"]),
            M.MAV_AUTOPILOT_PX4,
            c.base_mode(),
            c.custom_mode(),
            c.system_status(),
            3,
        )

    def _sys_status(self) -> M.MAVLink_message:
        sim = self._sim
        present = _SENSORS | _PREARM | _EXTENSION_USED
        health = _SENSORS | _EXTENSION_USED
        if sim.commander.arming_check(sim.time_s).accepted:
            health |= _PREARM
        battery = sim.battery
        if battery.remaining_frac < sim.params["BAT_CRIT_THR"]:
            health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
        errors = min(self._counters["malformed"], UINT16_MAX)
        return M.MAVLink_sys_status_message(
            present,
            present,
            health,
            250,
            min(round(battery.voltage_v * 1000.0), UINT16_MAX - 1),
            min(round(battery.current_a * 100.0), INT16_MAX),
            round(battery.remaining_frac * 100.0),
            0,
            errors,
            0,
            0,
            0,
            0,
        )

    def _extended_sys_state(self) -> M.MAVLink_message:
        return M.MAVLink_extended_sys_state_message(
            M.MAV_VTOL_STATE_UNDEFINED, int(self._sim.commander.landed_state)
        )

    def _attitude(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        roll, pitch, yaw = euler_ned_frd(frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu))
        w = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        return M.MAVLink_attitude_message(
            self.time_boot_ms(), roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2])
        )

    def _attitude_quaternion(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        q = frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu)
        w = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        return M.MAVLink_attitude_quaternion_message(
            self.time_boot_ms(),
            float(q[0]),
            float(q[1]),
            float(q[2]),
            float(q[3]),
            float(w[0]),
            float(w[1]),
            float(w[2]),
            [0.0, 0.0, 0.0, 0.0],
        )

    def _local_position_ned(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        p = frames.vec_enu_to_ned(est.position_enu_m)
        v = frames.vec_enu_to_ned(est.velocity_enu_m_s)
        return M.MAVLink_local_position_ned_message(
            self.time_boot_ms(), float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2])
        )

    def _odometry(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        p = frames.vec_enu_to_ned(est.position_enu_m)
        q = frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu)
        v_body = frames.vec_flu_to_frd(
            rotate_to_body(np.asarray(est.quat_enu_flu), np.asarray(est.velocity_enu_m_s, dtype=np.float64))
        )
        w = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        unknown_cov = [math.nan] + [0.0] * 20
        return M.MAVLink_odometry_message(
            self._sim.time_us,
            M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_BODY_FRD,
            float(p[0]),
            float(p[1]),
            float(p[2]),
            [float(c) for c in q],
            float(v_body[0]),
            float(v_body[1]),
            float(v_body[2]),
            float(w[0]),
            float(w[1]),
            float(w[2]),
            unknown_cov,
            unknown_cov,
            0,
            M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            100,
        )

    def _highres_imu(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        acc = frames.vec_flu_to_frd(est.specific_force_flu_m_s2)
        gyro = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        q_ned = frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu)
        mag = rotate_to_body(q_ned, _MAG_NED_GAUSS)
        alt = self.enu_to_geo(np.asarray(est.position_enu_m))[2]
        pressure_hpa = isa_pressure_hpa(alt)
        return M.MAVLink_highres_imu_message(
            self._sim.time_us,
            float(acc[0]),
            float(acc[1]),
            float(acc[2]),
            float(gyro[0]),
            float(gyro[1]),
            float(gyro[2]),
            float(mag[0]),
            float(mag[1]),
            float(mag[2]),
            pressure_hpa,
            0.0,
            alt,
            25.0,
            0x1BFF,  # acc, gyro, mag, abs pressure, pressure alt, temperature
            0,
        )

    def _altitude(self) -> M.MAVLink_message:
        # As PX4's ALTITUDE stream: monotonic = barometric altitude, local = -z of the local frame, relative =
        # above home. No distance sensor or terrain estimate, so terrain and bottom clearance are unknown (NaN).
        sim = self._sim
        up_m = float(sim.estimated_state.position_enu_m[2])
        amsl = self.enu_to_geo(np.asarray(sim.estimated_state.position_enu_m))[2]
        return M.MAVLink_altitude_message(
            sim.time_us,
            amsl,
            amsl,
            up_m,
            up_m - float(np.asarray(sim.home_enu_m)[2]),
            math.nan,
            math.nan,
        )

    def _scaled_pressure(self) -> M.MAVLink_message:
        # The barometer HIGHRES_IMU reports; no airspeed sensor, so no differential pressure.
        amsl = self.enu_to_geo(np.asarray(self._sim.estimated_state.position_enu_m))[2]
        return M.MAVLink_scaled_pressure_message(self.time_boot_ms(), isa_pressure_hpa(amsl), 0.0, 2500, 0)

    def _global_position_int(self) -> M.MAVLink_message:
        sim = self._sim
        est = sim.estimated_state
        lat, lon, alt = self.enu_to_geo(np.asarray(est.position_enu_m))
        rel = float(est.position_enu_m[2]) - float(np.asarray(sim.home_enu_m)[2])
        v = frames.vec_enu_to_ned(est.velocity_enu_m_s)
        heading = euler_ned_frd(frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu))[2]
        hdg_cdeg = round(math.degrees(heading) % 360.0 * 100.0) % 36000
        return M.MAVLink_global_position_int_message(
            self.time_boot_ms(),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            round(rel * 1000.0),
            clip_i16(v[0] * 100.0),
            clip_i16(v[1] * 100.0),
            clip_i16(v[2] * 100.0),
            hdg_cdeg,
        )

    def _home_position(self) -> M.MAVLink_message:
        home = np.asarray(self._sim.home_enu_m, dtype=np.float64)
        lat, lon, alt = self.enu_to_geo(home)
        p = frames.vec_enu_to_ned(home)
        return M.MAVLink_home_position_message(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            float(p[0]),
            float(p[1]),
            float(p[2]),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._sim.time_us,
        )

    def _gps_global_origin(self) -> M.MAVLink_message:
        # The local NED frame's origin is the world ENU origin.
        lat, lon, alt = self.enu_to_geo(np.zeros(3))
        return M.MAVLink_gps_global_origin_message(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), self._sim.time_us
        )

    def _battery_status(self) -> M.MAVLink_message:
        battery = self._sim.battery
        params = self._sim.params
        cells = [min(round(v * 1000.0), UINT16_MAX - 1) for v in battery.cell_voltages_v][:10]
        voltages = cells + [UINT16_MAX] * (10 - len(cells))
        frac = battery.remaining_frac
        if frac < params["BAT_EMERGEN_THR"]:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif frac < params["BAT_CRIT_THR"]:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif frac < params["BAT_LOW_THR"]:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_OK
        consumed = getattr(battery, "consumed_mah", None)
        return M.MAVLink_battery_status_message(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            INT16_MAX,
            voltages,
            min(round(battery.current_a * 100.0), INT16_MAX),
            -1 if consumed is None else round(float(consumed)),
            -1,
            round(frac * 100.0),
            0,
            charge_state,
            [0, 0, 0, 0],
            0,
            0,
        )

    def _timesync_request(self) -> M.MAVLink_message:
        # PX4's TIMESYNC stream is a request: tc1 = 0, ts1 = own boot time in ns.
        return M.MAVLink_timesync_message(0, self._sim.time_us * 1000)

    def _attitude_target(self) -> M.MAVLink_message | None:
        target = self._sim.attitude_target
        if target is None:
            return None
        q = frames.quat_enu_flu_to_ned_frd(np.asarray(target.quat_enu_flu, dtype=np.float64))
        yaw_rate = target.yaw_rate_ff_rad_s
        mask = ATT_IGNORE_ROLL_RATE | ATT_IGNORE_PITCH_RATE
        if not math.isfinite(yaw_rate):
            mask |= ATT_IGNORE_YAW_RATE
            yaw_rate = 0.0
        return M.MAVLink_attitude_target_message(
            self.time_boot_ms(),
            mask,
            [float(c) for c in q],
            0.0,
            0.0,
            -float(yaw_rate),
            float(target.thrust_norm),
        )

    def _gps_raw_int(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        lat, lon, alt = self.enu_to_geo(np.asarray(est.position_enu_m))
        v = frames.vec_enu_to_ned(est.velocity_enu_m_s)
        ground_speed = math.hypot(float(v[0]), float(v[1]))
        cog = round(math.degrees(math.atan2(float(v[1]), float(v[0]))) % 360.0 * 100.0) % 36000
        return M.MAVLink_gps_raw_int_message(
            self._sim.time_us,
            M.GPS_FIX_TYPE_3D_FIX,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            70,
            100,
            min(round(ground_speed * 100.0), UINT16_MAX - 1),
            cog if ground_speed > 0.2 else UINT16_MAX,
            16,
            round(alt * 1000.0),
            500,
            800,
            200,
            0,
            0,
        )

    def _vfr_hud(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        lat_lon_alt = self.enu_to_geo(np.asarray(est.position_enu_m))
        v = np.asarray(est.velocity_enu_m_s, dtype=np.float64)
        speed = math.hypot(float(v[0]), float(v[1]))
        heading = euler_ned_frd(frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu))[2]
        throttle = round(min(max(self._sim.collective_thrust_norm, 0.0), 1.0) * 100.0)
        return M.MAVLink_vfr_hud_message(
            speed, speed, round(math.degrees(heading) % 360.0) % 360, throttle, lat_lon_alt[2], float(v[2])
        )

    def _servo_output_raw(self) -> M.MAVLink_message:
        outputs = [float(x) for x in np.asarray(self._sim.motor_outputs, dtype=np.float64).reshape(-1)][:16]
        armed = self._sim.commander.armed
        pwm = [round(1000.0 + 1000.0 * min(max(o, 0.0), 1.0)) if armed else 900 for o in outputs]
        pwm += [0] * (16 - len(pwm))
        return M.MAVLink_servo_output_raw_message(self._sim.time_us & 0xFFFFFFFF, 0, *pwm)

    def _system_time(self) -> M.MAVLink_message:
        return M.MAVLink_system_time_message(int(time.time() * 1e6), self.time_boot_ms())

    def _autopilot_version(self) -> M.MAVLink_message:
        return M.MAVLink_autopilot_version_message(
            AUTOPILOT_CAPABILITIES,
            FLIGHT_SW_VERSION,
            FLIGHT_SW_VERSION,
            0,
            0,
            _custom_version_bytes(FLIGHT_SW_GIT_HASH, FLIGHT_SW_VENDOR_VERSION),
            _custom_version_bytes(FLIGHT_SW_GIT_HASH, None),
            [0] * 8,  # os_custom_version: the POSIX SITL build has no OS git hash
            0,
            0,
            0x4C50_5349_4D00_0001,  # a fixed, non-zero board uid ("LPSIM")
            [0] * 18,
        )

    def _flight_information(self) -> M.MAVLink_message:
        # As PX4's FLIGHT_INFORMATION stream: despite the *_utc names, the times are microseconds since boot
        # (vehicle_status.armed_time / takeoff_time), 0 while disarmed or not yet airborne. MAVSDK's info
        # plugin subtracts them from time_boot_ms for its durations since arming and takeoff.
        cmdr = self._sim.commander
        armed_s = cmdr.armed_time_s
        takeoff_s = cmdr.takeoff_time_s
        return M.MAVLink_flight_information_message(
            self.time_boot_ms(),
            0 if armed_s is None else round(armed_s * 1e6),
            0 if takeoff_s is None else round(takeoff_s * 1e6),
            0,  # flight_uuid: PX4's COM_FLIGHT_UUID, which this SITL does not keep
        )
