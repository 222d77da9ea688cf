"""Goals that arrive over MAVLink in flight: the frames they come in, and the checks every new goal passes.

A ground station retasks the vehicle with MAV_CMD_DO_REPOSITION (COMMAND_LONG or COMMAND_INT) or a mission
upload (MISSION_ITEM_INT, ``onboard.mission_upload``). Both carry a position as MAVLink's x, y, z (param5-7)
in a MAV_FRAME; this module turns it into the project's goal, ENU metres in the state estimator's local frame
(the autopilot's LOCAL_POSITION_NED frame, relabelled), and refuses what it cannot place:

* ``MAV_FRAME_LOCAL_NED`` (1): x north, y east, z down, metres from the local origin. In the integer fields
  of COMMAND_INT and MISSION_ITEM_INT, x and y are metres * 1e4 (MAVLink's rule for local frames).
* ``MAV_FRAME_LOCAL_ENU`` (4): x east, y north, z up, metres (the project's own frame).
* ``MAV_FRAME_GLOBAL`` (0) / ``MAV_FRAME_GLOBAL_INT`` (5): latitude, longitude (degrees; degrees * 1e7 in
  integer fields), altitude AMSL; ``MAV_FRAME_GLOBAL_RELATIVE_ALT`` (3) / ``..._INT`` (6): altitude above
  home. Only once the local frame's geodetic origin is known (the autopilot's GPS_GLOBAL_ORIGIN), and for
  relative altitudes the home altitude (HOME_POSITION); before that they are refused with the reason.
* anything else is refused (MAV_MISSION_UNSUPPORTED_FRAME).

A COMMAND_LONG has no frame field: its DO_REPOSITION carries latitude, longitude and altitude AMSL as floats
(``MAV_FRAME_GLOBAL``), per the MAVLink spec.

Every goal is then checked by ``GoalLimits``: finite, inside the mission map's bounds and outside its keep-out
boxes (when a map is configured), and within ``max_goal_range_m`` of the vehicle. "Keep the current value"
markers (NaN in a float field, INT32_MAX in an integer one) are refused: a goal needs all three coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from onboard import frames
from onboard.messages import GeodeticOrigin
from onboard.mission import MissionMap, map_violation

__all__ = [
    "SUPPORTED_FRAMES",
    "FrameContext",
    "GeodeticOrigin",
    "GoalLimits",
    "GoalRefused",
    "frame_name",
    "goal_from_position",
]

FloatArray = npt.NDArray[np.float64]

INT32_MAX = 2**31 - 1
# MAVLink's integer encodings of positions (COMMAND_INT, MISSION_ITEM_INT).
LOCAL_INT_SCALE = 1e4  # metres * 1e4
GLOBAL_INT_SCALE = 1e7  # degrees * 1e7

_LOCAL_FRAMES = frozenset({mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_ENU})
_GLOBAL_AMSL_FRAMES = frozenset({mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT})
_GLOBAL_RELATIVE_FRAMES = frozenset(
    {mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)
SUPPORTED_FRAMES = _LOCAL_FRAMES | _GLOBAL_AMSL_FRAMES | _GLOBAL_RELATIVE_FRAMES


def frame_name(frame: int) -> str:
    """``MAV_FRAME_LOCAL_NED`` for 1; ``MAV_FRAME 42`` for a number the dialect does not define."""
    entry = mavlink2.enums["MAV_FRAME"].get(int(frame))
    return entry.name if entry is not None and not entry.name.endswith("ENUM_END") else f"MAV_FRAME {frame}"


@dataclass(frozen=True, slots=True)
class FrameContext:
    """What is known for converting global positions into the local frame.

    Attributes:
        origin: the local frame's geodetic origin, None until the autopilot has sent GPS_GLOBAL_ORIGIN.
        home_alt_amsl_m: home altitude AMSL (HOME_POSITION), for the relative-altitude frames; None until known.
    """

    origin: GeodeticOrigin | None = None
    home_alt_amsl_m: float | None = None


class GoalRefused(Exception):
    """A goal that cannot be taken, with the answers each protocol gives for it.

    Attributes:
        reason: for the operator (STATUSTEXT), e.g. "(20.00, 0.00, 1.50) m is outside the map (...)".
        mission_result: MAV_MISSION_RESULT for the mission protocol's MISSION_ACK.
        command_result: MAV_RESULT for a command's COMMAND_ACK: DENIED for bad values, TEMPORARILY_REJECTED
            when the same goal could be taken later (no position estimate yet, a phase that takes no goal).
    """

    def __init__(
        self,
        reason: str,
        mission_result: int = mavlink2.MAV_MISSION_INVALID,
        command_result: int = mavlink2.MAV_RESULT_DENIED,
    ) -> None:
        super().__init__(reason)
        self.reason = reason
        self.mission_result = int(mission_result)
        self.command_result = int(command_result)


_AXIS_RESULT = (
    mavlink2.MAV_MISSION_INVALID_PARAM5_X,
    mavlink2.MAV_MISSION_INVALID_PARAM6_Y,
    mavlink2.MAV_MISSION_INVALID_PARAM7,
)


def goal_from_position(
    frame: int, x: float, y: float, z: float, *, int_xy: bool, context: FrameContext | None = None
) -> FloatArray:
    """The ENU goal (metres, local frame) for a MAVLink position.

    Args:
        frame: MAV_FRAME of x, y, z.
        x: param5 / x: local x (metres, or metres * 1e4 when ``int_xy``) or latitude (degrees, or * 1e7).
        y: param6 / y: local y, or longitude, encoded as ``x``.
        z: param7 / z: local z (metres) or altitude (metres, AMSL or above home by frame).
        int_xy: x and y come from int32 fields (COMMAND_INT, MISSION_ITEM_INT), so they are scaled integers.
        context: the geodetic origin and home altitude, for global frames.

    Returns:
        (3,) goal, x east, y north, z up, metres.

    Raises:
        GoalRefused: a coordinate not set or not finite (MAV_MISSION_INVALID_PARAM5_X/6_Y/7), an unsupported
            frame, or a global frame without an origin (MAV_MISSION_UNSUPPORTED_FRAME; MAV_RESULT_DENIED for
            a command).
    """
    raw = (x, y, z)
    for axis, value in enumerate(raw):
        name = "xyz"[axis]
        if not math.isfinite(value):
            raise GoalRefused(
                f"{name} is not finite ({value}); a goal needs all three coordinates", _AXIS_RESULT[axis]
            )
        if int_xy and axis < 2 and value == INT32_MAX:
            raise GoalRefused(
                f"{name} is INT32_MAX ('keep the current value'); a goal needs all three coordinates",
                _AXIS_RESULT[axis],
            )
    frame = int(frame)
    if frame in _LOCAL_FRAMES:
        scale = LOCAL_INT_SCALE if int_xy else 1.0
        xyz = np.array([x / scale, y / scale, z], dtype=np.float64)
        return frames.ned_to_enu(xyz) if frame == mavlink2.MAV_FRAME_LOCAL_NED else xyz
    if frame not in SUPPORTED_FRAMES:
        raise GoalRefused(
            f"{frame_name(frame)} is not supported; send goals in MAV_FRAME_LOCAL_NED",
            mavlink2.MAV_MISSION_UNSUPPORTED_FRAME,
        )
    ctx = context or FrameContext()
    if ctx.origin is None:
        raise GoalRefused(
            f"a goal in {frame_name(frame)} needs a global origin (no GPS_GLOBAL_ORIGIN from the autopilot); "
            "send it in MAV_FRAME_LOCAL_NED",
            mavlink2.MAV_MISSION_UNSUPPORTED_FRAME,
        )
    alt_amsl_m = z
    if frame in _GLOBAL_RELATIVE_FRAMES:
        if ctx.home_alt_amsl_m is None:
            raise GoalRefused(
                f"a goal in {frame_name(frame)} needs the home altitude (no HOME_POSITION from the autopilot); "
                "send it in MAV_FRAME_LOCAL_NED or with an AMSL altitude (MAV_FRAME_GLOBAL_INT)",
                mavlink2.MAV_MISSION_UNSUPPORTED_FRAME,
            )
        alt_amsl_m = z + ctx.home_alt_amsl_m
    scale = GLOBAL_INT_SCALE if int_xy else 1.0
    lat_deg, lon_deg = x / scale, y / scale
    if not (-90.0 <= lat_deg <= 90.0):
        raise GoalRefused(
            f"latitude {lat_deg:.7f} deg is not in [-90, 90]", mavlink2.MAV_MISSION_INVALID_PARAM5_X
        )
    if not (-180.0 <= lon_deg <= 180.0):
        raise GoalRefused(
            f"longitude {lon_deg:.7f} deg is not in [-180, 180]", mavlink2.MAV_MISSION_INVALID_PARAM6_Y
        )
    o = ctx.origin
    ned = frames.geodetic_to_ned(lat_deg, lon_deg, alt_amsl_m, o.lat_deg, o.lon_deg, o.alt_amsl_m)
    return frames.ned_to_enu(ned)


def _fmt(v: FloatArray) -> str:
    return "(" + ", ".join(f"{c:.2f}" for c in v) + ")"


@dataclass(frozen=True)
class GoalLimits:
    """Where a goal sent in flight may lie.

    Attributes:
        mission_map: the declared flight area (bounds and keep-out boxes); None: no map was configured, so only
            the range limits the goal.
        max_goal_range_m: the farthest a new goal may be from the vehicle's position, metres.
    """

    mission_map: MissionMap | None
    max_goal_range_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_goal_range_m) and self.max_goal_range_m > 0):
            raise ValueError(
                f"max_goal_range_m must be a positive number of metres, got {self.max_goal_range_m}"
            )

    def check(self, goal_enu_m: npt.ArrayLike, position_enu_m: npt.ArrayLike | None) -> None:
        """Refuses a goal outside the flight area or out of range of the vehicle.

        Args:
            goal_enu_m: (3,) goal, ENU metres.
            position_enu_m: (3,) the vehicle's position now, ENU metres; None when there is no valid estimate.

        Raises:
            GoalRefused: not finite, outside the map, inside a keep-out box, too far (MAV_MISSION_INVALID,
                MAV_RESULT_DENIED), or no position to measure the range from (TEMPORARILY_REJECTED).
        """
        goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(-1)
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            raise GoalRefused(f"goal {goal.tolist()} is not three finite numbers")
        if self.mission_map is not None:
            why = map_violation(goal, self.mission_map)
            if why is not None:
                raise GoalRefused(why)
        pos = None if position_enu_m is None else np.asarray(position_enu_m, dtype=np.float64).reshape(-1)
        if pos is None or pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise GoalRefused(
                "no valid position estimate to measure the goal's range from; try again",
                mavlink2.MAV_MISSION_DENIED,
                mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
            )
        distance_m = float(np.linalg.norm(goal - pos))
        if distance_m > self.max_goal_range_m:
            raise GoalRefused(
                f"{_fmt(goal)} m is {distance_m:.1f} m from the vehicle, beyond max_goal_range_m "
                f"= {self.max_goal_range_m:.1f} m"
            )
