"""What the flight loop needs of the things around it: the autopilot link, the LiDAR, the estimator, the recorder.

Each port is a ``typing.Protocol``: the production objects (``AutopilotLink``, ``LidarReceiver``,
``StateEstimator``, ``FlightRecorder``) satisfy them structurally, and so must every test double (mypy checks
it where a double is passed to ``OnboardRuntime``). Parameters the runtime passes by position are
positional-only here, so that an implementation may name them as it likes.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from onboard.estimation import EstimatedState
from onboard.io.autopilot_link import CommandHandle, IncomingCommand, LinkStats, PollResult
from onboard.io.lidar_receiver import LidarReceiverStats
from onboard.messages import AttitudeSample, AutopilotStatus, GeodeticOrigin, LidarScan, PositionSample
from onboard.recording.recorder import EventRecord, RecorderConfig, RecorderStats, ScanRecord, TickRecord


class AutopilotPort(Protocol):
    """The MAVLink link to the autopilot (``onboard.io.autopilot_link.AutopilotLink``)."""

    @property
    def status(self) -> AutopilotStatus | None:
        """The newest HEARTBEAT / EXTENDED_SYS_STATE (None before the first HEARTBEAT)."""
        ...

    @property
    def stats(self) -> LinkStats:
        """The link's counters (dropped messages, signing rejections, sends)."""
        ...

    @property
    def global_origin(self) -> GeodeticOrigin | None:
        """The autopilot's GPS_GLOBAL_ORIGIN, once known (global-frame goals need it)."""
        ...

    @property
    def home_alt_amsl_m(self) -> float | None:
        """The home position's altitude above mean sea level, metres, once known."""
        ...

    def poll(self) -> PollResult:
        """Everything received since the last poll."""
        ...

    def arm(self) -> CommandHandle:
        """Asks the autopilot to arm (the handle completes with its COMMAND_ACK)."""
        ...

    def takeoff(self) -> CommandHandle:
        """Asks for PX4 Takeoff to its default altitude."""
        ...

    def set_mode_name(self, mode_name: str, /) -> CommandHandle:
        """Asks for a PX4 mode by name ("OFFBOARD")."""
        ...

    def hold(self) -> CommandHandle:
        """Asks for PX4 Hold (AUTO.LOITER)."""
        ...

    def land(self) -> CommandHandle:
        """Asks for PX4 Land."""
        ...

    def send_attitude_target(
        self,
        q_ned_frd: npt.ArrayLike,
        thrust: float,
        body_yaw_rate_frd_rad_s: float | None,
        type_mask: int | None,
        /,
    ) -> bool:
        """Sends SET_ATTITUDE_TARGET (attitude NED/FRD, normalised thrust, optional FRD yaw rate, rad/s)."""
        ...

    def send_statustext(self, severity: int, text: str, /) -> bool:
        """Sends a STATUSTEXT (MAV_SEVERITY) to the ground station."""
        ...

    def send_named_value_float(self, name: str, value: float, /) -> bool:
        """Sends a NAMED_VALUE_FLOAT health figure (name at most 10 characters)."""
        ...

    def send_debug_float_array(self, array_id: int, name: str, values: npt.ArrayLike, /) -> bool:
        """Sends DEBUG_FLOAT_ARRAY (the latent vector)."""
        ...

    def send_command_ack(self, command: IncomingCommand, result: int, /) -> bool:
        """Answers a command addressed to this component (MAV_RESULT)."""
        ...

    def send_mission_message(self, msg: Any, /) -> bool:
        """Sends a mission-protocol message built by ``onboard.mission_upload``."""
        ...


class LidarPort(Protocol):
    """The LiDAR packet receiver (``onboard.io.lidar_receiver.LidarReceiver``)."""

    @property
    def stats(self) -> LidarReceiverStats:
        """The receiver's counters (every dropped packet in one of them)."""
        ...

    def poll(self) -> list[LidarScan]:
        """The frames completed since the last poll, oldest first."""
        ...


class ClockResets(Protocol):
    """The part of a clock-offset estimator the runtime watches: how often the remote clock went back."""

    @property
    def resets(self) -> int:
        """Times the remote clock restarted (an autopilot reboot)."""
        ...


class EstimatorPort(Protocol):
    """The state estimator fed from the link (``onboard.estimation.StateEstimator``)."""

    @property
    def autopilot_clock(self) -> ClockResets:
        """The autopilot's boot clock as the estimator tracks it."""
        ...

    def add_samples(self, attitude: list[AttitudeSample], position: list[PositionSample], /) -> None:
        """Takes the attitude and position samples of one poll."""
        ...

    def observe_lidar_scan(self, scan: LidarScan, /) -> None:
        """Learns the LiDAR clock's offset from one scan."""
        ...

    def lidar_time_to_local(self, timestamps_ns: npt.ArrayLike, /) -> npt.NDArray[np.float64]:
        """LiDAR timestamps, ns, to local monotonic time, s (NaN where unknown)."""
        ...

    def poses_at(
        self, times_s: npt.ArrayLike, /
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Positions ENU, m, and quaternions ENU<-FLU at local times, with which of them are known."""
        ...

    def predict(self, tick_time_s: float, /) -> EstimatedState:
        """The state predicted at a local time."""
        ...


class RecorderPort(Protocol):
    """A started flight recorder (``onboard.recording.FlightRecorder``); none of its calls may block."""

    @property
    def config(self) -> RecorderConfig:
        """What it records (``voxels_every_n_scans``)."""
        ...

    def tick(self, record: TickRecord, /) -> None:
        """Records one control tick."""
        ...

    def scan(self, record: ScanRecord, /) -> None:
        """Records one integrated scan (from the perception thread)."""
        ...

    def event(self, record: EventRecord, /) -> None:
        """Records one event (a STATUSTEXT, a goal change)."""
        ...

    def close(self) -> RecorderStats:
        """Flushes and stops the recorder; returns its counts."""
        ...
