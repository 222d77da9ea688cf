"""Typed, immutable containers passed between the onboard I/O, estimation and control code.

Frames and units are in the field names. Inside the project the world frame is ENU and the body frame is FLU
(``onboard/frames.py``); nothing in here is NED/FRD. Two clocks appear:

* ``time_s``: the *producer's* clock as it was on the wire (PX4 ``time_boot_ms`` / ``time_usec`` converted to
  seconds since the autopilot booted; Ouster column timestamps in ns of the sensor's clock).
* ``received_monotonic_s``: this computer's ``time.monotonic()`` when the message was read from its socket.

``onboard.estimation.ClockOffsetEstimator`` maps the first onto the second. Arrays are made read-only on
construction so that a sample handed to several consumers cannot be changed by one of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "AttitudeSample",
    "AutopilotStatus",
    "GeodeticOrigin",
    "ImuSample",
    "LidarScan",
    "PositionSample",
    "StatusText",
]

FloatArray = npt.NDArray[np.float64]


def _freeze(*arrays: npt.NDArray[np.generic]) -> None:
    for a in arrays:
        a.setflags(write=False)


@dataclass(frozen=True, slots=True, eq=False)
class LidarScan:
    """One LiDAR revolution: complete, or with lost columns as no return (``LidarFrameAssembler``).

    Attributes:
        frame_id: The sensor's frame id (wraps at the packet format's ``max_frame_id + 1``).
        timestamps_ns: (W,) int64 measurement time of each *measurement* column (the staggered column index
            as on the wire), in ns of the sensor's clock. In the destaggered image, pixel (r, j) was measured
            in column ``(j - pixel_shift_by_row[r]) % W``; ``LidarReceiver.pixel_timestamps_ns`` returns the
            per-pixel times.
        range_m: (H, W) float32 range in metres, DESTAGGERED (``core.destagger``), 0 where there is no return.
        received_monotonic_s: ``time.monotonic()`` when the frame's last packet was read.
    """

    frame_id: int
    timestamps_ns: npt.NDArray[np.int64]
    range_m: npt.NDArray[np.float32]
    received_monotonic_s: float

    def __post_init__(self) -> None:
        """Checks the shapes agree and makes the arrays read-only."""
        if self.range_m.ndim != 2 or self.timestamps_ns.shape != (self.range_m.shape[1],):
            raise ValueError(
                f"range_m must be (H, W) and timestamps_ns (W,), got {self.range_m.shape} and "
                f"{self.timestamps_ns.shape}"
            )
        _freeze(self.timestamps_ns, self.range_m)


@dataclass(frozen=True, slots=True, eq=False)
class AttitudeSample:
    """Vehicle attitude and body rates (from ATTITUDE_QUATERNION).

    Attributes:
        time_s: Autopilot time since boot (``time_boot_ms`` / 1000).
        received_monotonic_s: Local receive time.
        quat_enu_flu: (4,) unit quaternion (w, x, y, z) rotating FLU body vectors into ENU.
        rates_flu_rad_s: (3,) body angular velocity about the FLU axes.
    """

    time_s: float
    received_monotonic_s: float
    quat_enu_flu: FloatArray
    rates_flu_rad_s: FloatArray

    def __post_init__(self) -> None:
        """Makes the arrays read-only."""
        _freeze(self.quat_enu_flu, self.rates_flu_rad_s)


@dataclass(frozen=True, slots=True, eq=False)
class PositionSample:
    """Local position and velocity of the vehicle in the world frame.

    Attributes:
        time_s: Autopilot time since boot (``time_boot_ms`` / 1000 or ``time_usec`` / 1e6).
        received_monotonic_s: Local receive time.
        position_enu_m: (3,) position in the autopilot's local frame, re-expressed as ENU.
        velocity_enu_m_s: (3,) velocity, ENU.
        source: MAVLink message name it came from (``"LOCAL_POSITION_NED"`` or ``"ODOMETRY"``), so a consumer
            can use one stream and not fuse the same estimate twice.
    """

    time_s: float
    received_monotonic_s: float
    position_enu_m: FloatArray
    velocity_enu_m_s: FloatArray
    source: str

    def __post_init__(self) -> None:
        """Makes the arrays read-only."""
        _freeze(self.position_enu_m, self.velocity_enu_m_s)


@dataclass(frozen=True, slots=True, eq=False)
class ImuSample:
    """Inertial measurement (from HIGHRES_IMU), in the body frame.

    Attributes:
        time_s: Autopilot time since boot (``time_usec`` / 1e6).
        received_monotonic_s: Local receive time.
        accel_flu_m_s2: (3,) specific force (accelerometer reading, includes the reaction to gravity), FLU.
        gyro_flu_rad_s: (3,) angular velocity, FLU.
    """

    time_s: float
    received_monotonic_s: float
    accel_flu_m_s2: FloatArray
    gyro_flu_rad_s: FloatArray

    def __post_init__(self) -> None:
        """Makes the arrays read-only."""
        _freeze(self.accel_flu_m_s2, self.gyro_flu_rad_s)


@dataclass(frozen=True, slots=True)
class AutopilotStatus:
    """What the autopilot's HEARTBEAT and EXTENDED_SYS_STATE say about it.

    Attributes:
        armed: ``base_mode`` has MAV_MODE_FLAG_SAFETY_ARMED.
        custom_mode: PX4 ``custom_mode`` word, ``(main << 16) | (sub << 24)``.
        mode_name: Decoded PX4 mode, e.g. ``"OFFBOARD"``, ``"AUTO.LOITER"`` (``"UNKNOWN(m.s)"`` otherwise).
        system_status: MAV_STATE (3 standby, 4 active, 5 critical, ...).
        landed_state: MAV_LANDED_STATE from the newest EXTENDED_SYS_STATE (0 undefined until one arrives).
        heartbeat_monotonic_s: Local receive time of the newest HEARTBEAT.
    """

    armed: bool
    custom_mode: int
    mode_name: str
    system_status: int
    landed_state: int
    heartbeat_monotonic_s: float


@dataclass(frozen=True, slots=True)
class StatusText:
    """A (reassembled) STATUSTEXT from the autopilot.

    Attributes:
        severity: MAV_SEVERITY (0 emergency ... 7 debug).
        text: The message text.
        received_monotonic_s: Local receive time (of the last chunk).
    """

    severity: int
    text: str
    received_monotonic_s: float


@dataclass(frozen=True, slots=True)
class GeodeticOrigin:
    """The geodetic point at the origin of the autopilot's local frame (its GPS_GLOBAL_ORIGIN).

    Attributes:
        lat_deg: Latitude, degrees (WGS84).
        lon_deg: Longitude, degrees.
        alt_amsl_m: Altitude above mean sea level, m.
    """

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
