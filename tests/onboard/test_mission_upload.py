"""The mission protocol's vehicle side (onboard.mission_upload) and the goal checks it shares with DO_REPOSITION.

Pure: pymavlink messages go in, the machine's answers come out, the clock is a number the test moves. The
goal authority is a small fake holding the goal list, with the real ``GoalLimits`` behind its checks. Expected
ENU values are written out by hand from the NED/global inputs, never computed with ``onboard.frames``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from onboard.goal_input import FrameContext, GeodeticOrigin, GoalLimits, GoalRefused, goal_from_position
from onboard.mission import GoalSequencer, KeepOut, MissionMap
from onboard.mission_upload import MissionProtocolConfig, MissionServer, mission_result_name

M = mavlink2
GCS = (255, 190)
OTHER_GCS = (245, 190)
ME = (1, 191)
FloatArray = npt.NDArray[np.float64]

ROOM = MissionMap(
    np.array([-9.5, -9.5, 0.5]),
    np.array([9.5, 9.5, 5.5]),
    (KeepOut("pillar", np.array([-0.9, 3.1, 0.0]), np.array([0.9, 4.9, 6.0])),),
)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Authority:
    """The runtime's side: a goal list, the real limits, a phase switch, a known origin or not."""

    def __init__(
        self, limits: GoalLimits | None = None, position: tuple[float, float, float] = (0.0, 0.0, 1.5)
    ):
        self.limits = limits or GoalLimits(ROOM, 20.0)
        self.position = np.array(position)
        self.goals = GoalSequencer([(6.0, 0.0, 1.5)])
        self.phase_refusal: GoalRefused | None = None
        self.accept_refusal: GoalRefused | None = None
        self.context = FrameContext()
        self.accepted: list[list[FloatArray]] = []

    def frame_context(self) -> FrameContext:
        return self.context

    def check_phase(self) -> None:
        if self.phase_refusal is not None:
            raise self.phase_refusal

    def check_goal(self, goal_enu_m: FloatArray) -> None:
        self.limits.check(goal_enu_m, self.position)

    def accept_goals(self, goals_enu_m: list[FloatArray]) -> None:
        if self.accept_refusal is not None:
            raise self.accept_refusal
        self.goals.replace(goals_enu_m)
        self.accepted.append(goals_enu_m)

    def current_goals(self) -> tuple[list[FloatArray], int]:
        return self.goals.goals_enu_m, self.goals.index


def count(n: int, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> Any:
    return M.MAVLink_mission_count_message(*ME, n, mission_type)


def item_ned(
    seq: int,
    north_m: float,
    east_m: float,
    down_m: float,
    command: int = M.MAV_CMD_NAV_WAYPOINT,
    frame: int = M.MAV_FRAME_LOCAL_NED,
    mission_type: int = M.MAV_MISSION_TYPE_MISSION,
) -> Any:
    """A MISSION_ITEM_INT as a ground station sends it: local x, y as metres * 1e4."""
    return M.MAVLink_mission_item_int_message(
        *ME, seq, frame, command, 0, 1, 0.0, 0.0, 0.0, math.nan,
        round(north_m * 1e4), round(east_m * 1e4), down_m, mission_type,
    )  # fmt: skip


def types(reply: Any) -> list[str]:
    return [m.get_type() for m in reply.messages]


def ack_of(reply: Any) -> int:
    acks = [m for m in reply.messages if m.get_type() == "MISSION_ACK"]
    assert len(acks) == 1, types(reply)
    ack = acks[0]
    assert (ack.target_system, ack.target_component) == GCS  # addressed to the sender
    return int(ack.type)


def requested(reply: Any) -> list[int]:
    return [m.seq for m in reply.messages if m.get_type() == "MISSION_REQUEST_INT"]


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def auth() -> Authority:
    return Authority()


@pytest.fixture
def server(auth: Authority, clock: Clock) -> MissionServer:
    return MissionServer(auth, clock=clock)


# --- upload ---------------------------------------------------------------------------------------------


def test_good_upload_requests_each_item_then_accepts_and_replaces_the_goals(
    server: MissionServer, auth: Authority
) -> None:
    r = server.handle(count(3), *GCS)
    assert requested(r) == [0] and not r.notes
    req = r.messages[0]
    assert (req.target_system, req.target_component, req.mission_type) == (*GCS, M.MAV_MISSION_TYPE_MISSION)
    assert requested(server.handle(item_ned(0, 1.0, 2.0, -1.5), *GCS)) == [1]
    assert requested(server.handle(item_ned(1, 4.0, -3.0, -2.0), *GCS)) == [2]
    assert auth.accepted == []  # nothing changes before the last item
    r = server.handle(item_ned(2, 0.0, 0.5, -1.0), *GCS)
    assert ack_of(r) == M.MAV_MISSION_ACCEPTED and not r.notes
    # NED (north, east, down) -> ENU (east, north, up), by hand.
    np.testing.assert_allclose(auth.accepted[0], [[2.0, 1.0, 1.5], [-3.0, 4.0, 2.0], [0.5, 0.0, 1.0]])
    assert auth.goals.index == 0 and not auth.goals.done
    assert not server.busy and server.uploads_accepted == 1


def test_a_lost_item_is_requested_again_after_the_item_timeout(server: MissionServer, clock: Clock) -> None:
    cfg = server.config
    assert (cfg.item_timeout_s, cfg.max_retries) == (0.25, 5)  # mavlink.io's recommended defaults
    server.handle(count(2), *GCS)
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)  # -> request 1, whose item is lost
    clock.t += 0.24
    assert not server.service()
    clock.t += 0.02
    assert requested(server.service()) == [1]
    clock.t += 0.1
    assert not server.service()  # the timer restarted with the re-request
    r = server.handle(item_ned(1, 2.0, 0.0, -1.5), *GCS)
    assert ack_of(r) == M.MAV_MISSION_ACCEPTED


def test_upload_is_cancelled_after_the_last_retry_and_the_goals_stay(
    server: MissionServer, auth: Authority, clock: Clock
) -> None:
    server.handle(count(2), *GCS)
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    again = []
    for _ in range(5):
        clock.t += 0.26
        again += requested(server.service())
    assert again == [1] * 5
    clock.t += 0.26
    r = server.service()
    assert ack_of(r) == M.MAV_MISSION_OPERATION_CANCELLED
    assert "no item 1 of 2 after 6 requests; goals unchanged" in r.notes[0]
    assert not server.busy and server.uploads_timed_out == 1
    np.testing.assert_allclose(auth.goals.goal_enu_m, [6.0, 0.0, 1.5])
    # A late item of the cancelled upload is not taken.
    assert not server.handle(item_ned(1, 2.0, 0.0, -1.5), *GCS) and auth.accepted == []


def test_out_of_sequence_items_are_dropped_and_the_expected_one_requested(
    server: MissionServer, auth: Authority
) -> None:
    server.handle(count(3), *GCS)
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    r = server.handle(item_ned(2, 3.0, 0.0, -1.5), *GCS)  # item 1 was lost on the way
    assert requested(r) == [1] and not r.notes
    assert not server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)  # a duplicate: dropped quietly
    server.handle(item_ned(1, 2.0, 0.0, -1.5), *GCS)
    assert ack_of(server.handle(item_ned(2, 3.0, 0.0, -1.5), *GCS)) == M.MAV_MISSION_ACCEPTED
    np.testing.assert_allclose([g[1] for g in auth.accepted[0]], [1.0, 2.0, 3.0])


def test_a_repeated_last_item_gets_the_final_ack_again(server: MissionServer) -> None:
    server.handle(count(1), *GCS)
    assert ack_of(server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)) == M.MAV_MISSION_ACCEPTED
    assert ack_of(server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)) == M.MAV_MISSION_ACCEPTED
    assert server.uploads_accepted == 1


@pytest.mark.parametrize("mission_type", [M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY])
def test_fence_and_rally_uploads_are_unsupported(server: MissionServer, mission_type: int) -> None:
    r = server.handle(count(2, mission_type), *GCS)
    assert ack_of(r) == M.MAV_MISSION_UNSUPPORTED and r.messages[0].mission_type == mission_type
    assert "only MAV_MISSION_TYPE_MISSION" in r.notes[0] and not server.busy


def test_items_other_than_waypoints_are_unsupported(server: MissionServer, auth: Authority) -> None:
    server.handle(count(2), *GCS)
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    r = server.handle(item_ned(1, 0.0, 0.0, 0.0, command=M.MAV_CMD_NAV_LAND), *GCS)
    assert ack_of(r) == M.MAV_MISSION_UNSUPPORTED
    assert r.notes == [
        "mission upload refused (MAV_MISSION_UNSUPPORTED): item 1 of 2 is MAV_CMD_NAV_LAND; "
        "only MAV_CMD_NAV_WAYPOINT is flown"
    ]
    assert auth.accepted == [] and not server.busy


def test_an_unsupported_frame_is_refused(server: MissionServer) -> None:
    server.handle(count(1), *GCS)
    r = server.handle(item_ned(0, 1.0, 0.0, -1.5, frame=M.MAV_FRAME_BODY_FRD), *GCS)
    assert ack_of(r) == M.MAV_MISSION_UNSUPPORTED_FRAME
    assert "MAV_FRAME_BODY_FRD is not supported; send goals in MAV_FRAME_LOCAL_NED" in r.notes[0]


def test_a_global_frame_without_an_origin_is_refused_and_with_one_is_placed(
    server: MissionServer, auth: Authority
) -> None:
    lat0, lon0, alt0 = 47.397742, 8.545594, 488.0
    north_m, east_m = 3.0, 4.0
    # The inverse of a flat-earth projection on PX4's 6371 km sphere (good to mm at a few metres).
    lat = lat0 + math.degrees(north_m / 6371000.0)
    lon = lon0 + math.degrees(east_m / (6371000.0 * math.cos(math.radians(lat0))))
    global_item = M.MAVLink_mission_item_int_message(
        *ME, 0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan,
        round(lat * 1e7), round(lon * 1e7), alt0 + 2.0,
    )  # fmt: skip
    server.handle(count(1), *GCS)
    r = server.handle(global_item, *GCS)
    assert ack_of(r) == M.MAV_MISSION_UNSUPPORTED_FRAME
    assert "needs a global origin" in r.notes[0] and "MAV_FRAME_LOCAL_NED" in r.notes[0]
    auth.context = FrameContext(GeodeticOrigin(lat0, lon0, alt0))
    server.handle(count(1), *GCS)
    assert ack_of(server.handle(global_item, *GCS)) == M.MAV_MISSION_ACCEPTED
    # degE7 rounding is ~1 cm on the ground.
    np.testing.assert_allclose(auth.accepted[0][0], [east_m, north_m, 2.0], atol=0.02)


def test_out_of_area_goals_are_refused_with_the_limit(server: MissionServer, auth: Authority) -> None:
    server.handle(count(2), *GCS)
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    r = server.handle(item_ned(1, 0.0, 12.0, -1.5), *GCS)  # x = 12 m east: beyond the 9.5 m bound
    assert ack_of(r) == M.MAV_MISSION_INVALID
    assert "item 1 of 2: (12.00, 0.00, 1.50) m is outside the map (x in [-9.50, 9.50]" in r.notes[0]
    server.handle(count(1), *GCS)
    r = server.handle(item_ned(0, 4.0, 0.0, -1.5), *GCS)  # (0, 4, 1.5) ENU: inside the pillar's box
    assert ack_of(r) == M.MAV_MISSION_INVALID and "inside the obstacle 'pillar'" in r.notes[0]
    assert auth.accepted == []


@pytest.mark.parametrize(
    ("field", "value", "result"),
    [
        ("z", math.nan, M.MAV_MISSION_INVALID_PARAM7),
        ("z", math.inf, M.MAV_MISSION_INVALID_PARAM7),
        ("x", 2**31 - 1, M.MAV_MISSION_INVALID_PARAM5_X),
        ("y", 2**31 - 1, M.MAV_MISSION_INVALID_PARAM6_Y),
    ],
)
def test_unset_or_non_finite_coordinates_are_refused(
    server: MissionServer, field: str, value: float, result: int
) -> None:
    it = item_ned(0, 1.0, 0.0, -1.5)
    setattr(it, field, value)
    server.handle(count(1), *GCS)
    r = server.handle(it, *GCS)
    assert ack_of(r) == result and f"{field} is" in r.notes[0]


def test_a_goal_too_far_from_the_vehicle_is_refused(clock: Clock) -> None:
    auth = Authority(GoalLimits(None, 5.0), position=(0.0, 0.0, 1.5))  # no map: only the range
    server = MissionServer(auth, clock=clock)
    server.handle(count(1), *GCS)
    r = server.handle(item_ned(0, 0.0, 6.0, -1.5), *GCS)
    assert ack_of(r) == M.MAV_MISSION_INVALID
    assert "(6.00, 0.00, 1.50) m is 6.0 m from the vehicle, beyond max_goal_range_m = 5.0 m" in r.notes[0]


def test_phase_refusals_at_the_count_and_at_the_end(server: MissionServer, auth: Authority) -> None:
    auth.phase_refusal = GoalRefused("no new goals in phase landing", M.MAV_MISSION_DENIED)
    r = server.handle(count(1), *GCS)
    assert ack_of(r) == M.MAV_MISSION_DENIED and "phase landing" in r.notes[0] and not server.busy
    auth.phase_refusal = None
    server.handle(count(1), *GCS)
    auth.accept_refusal = GoalRefused("no new goals in phase landing", M.MAV_MISSION_DENIED)
    r = server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    assert ack_of(r) == M.MAV_MISSION_DENIED
    np.testing.assert_allclose(auth.goals.goal_enu_m, [6.0, 0.0, 1.5])


def test_a_second_sender_is_denied_while_an_upload_runs(server: MissionServer, auth: Authority) -> None:
    server.handle(count(2), *GCS)
    r = server.handle(count(1), *OTHER_GCS)
    ack = r.messages[0]
    assert ack.get_type() == "MISSION_ACK" and (ack.target_system, ack.type) == (245, M.MAV_MISSION_DENIED)
    assert "an upload from 255/190 is running" in r.notes[0]
    assert not server.handle(item_ned(0, 1.0, 0.0, -1.5), *OTHER_GCS)  # not its upload
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    assert ack_of(server.handle(item_ned(1, 2.0, 0.0, -1.5), *GCS)) == M.MAV_MISSION_ACCEPTED


def test_a_new_count_from_the_same_sender_restarts_its_upload(server: MissionServer, auth: Authority) -> None:
    server.handle(count(3), *GCS)
    server.handle(item_ned(0, 1.0, 0.0, -1.5), *GCS)
    assert requested(server.handle(count(1), *GCS)) == [0]
    assert ack_of(server.handle(item_ned(0, 5.0, 0.0, -1.5), *GCS)) == M.MAV_MISSION_ACCEPTED
    np.testing.assert_allclose(auth.accepted[0], [[0.0, 5.0, 1.5]])


def test_empty_mission_clear_all_and_oversize_are_refused(clock: Clock) -> None:
    auth = Authority()
    server = MissionServer(auth, MissionProtocolConfig(max_items=4), clock=clock)
    r = server.handle(count(0), *GCS)
    assert ack_of(r) == M.MAV_MISSION_UNSUPPORTED and "without a goal" in r.notes[0]
    r = server.handle(M.MAVLink_mission_clear_all_message(*ME, M.MAV_MISSION_TYPE_MISSION), *GCS)
    assert ack_of(r) == M.MAV_MISSION_UNSUPPORTED and r.notes[0].startswith("MISSION_CLEAR_ALL refused")
    assert ack_of(server.handle(count(5), *GCS)) == M.MAV_MISSION_NO_SPACE
    np.testing.assert_allclose(auth.goals.goal_enu_m, [6.0, 0.0, 1.5])


def test_the_gcs_cancelling_ends_the_upload(server: MissionServer, auth: Authority) -> None:
    server.handle(count(2), *GCS)
    r = server.handle(M.MAVLink_mission_ack_message(*ME, M.MAV_MISSION_OPERATION_CANCELLED, 0), *GCS)
    assert not r.messages and "cancelled by 255/190" in r.notes[0] and not server.busy


def test_mission_item_float_variant_is_taken_unscaled(server: MissionServer, auth: Authority) -> None:
    it = M.MAVLink_mission_item_message(
        *ME, 0, M.MAV_FRAME_LOCAL_ENU, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan, 1.5, -2.5, 3.0
    )
    server.handle(count(1), *GCS)
    assert ack_of(server.handle(it, *GCS)) == M.MAV_MISSION_ACCEPTED
    np.testing.assert_allclose(auth.accepted[0], [[1.5, -2.5, 3.0]])


# --- download -------------------------------------------------------------------------------------------


def test_download_lists_the_goals_in_local_ned(server: MissionServer, auth: Authority) -> None:
    auth.goals.replace([(1.0, 2.0, 1.5), (-3.0, 4.0, 2.0)])
    auth.goals.update([1.0, 2.0, 1.5])  # the first is reached: the second is current
    r = server.handle(M.MAVLink_mission_request_list_message(*ME, M.MAV_MISSION_TYPE_MISSION), *GCS)
    assert types(r) == ["MISSION_COUNT"] and r.messages[0].count == 2
    auth.goals.replace([(9.0, 9.0, 9.0)])  # a retask during the download does not mix into it
    items = [
        server.handle(M.MAVLink_mission_request_int_message(*ME, s, 0), *GCS).messages[0] for s in (0, 1)
    ]
    assert [(i.seq, i.frame, i.command, i.current) for i in items] == [
        (0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, 0),
        (1, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, 1),
    ]
    # ENU (1, 2, 1.5) is NED (2, 1, -1.5): x, y as metres * 1e4.
    assert (items[0].x, items[0].y, items[0].z) == (20000, 10000, -1.5)
    assert (items[1].x, items[1].y, items[1].z) == (40000, -30000, -2.0)
    bad = server.handle(M.MAVLink_mission_request_int_message(*ME, 2, 0), *GCS)
    assert ack_of(bad) == M.MAV_MISSION_INVALID_SEQUENCE
    assert not server.handle(M.MAVLink_mission_ack_message(*ME, M.MAV_MISSION_ACCEPTED, 0), *GCS)
    fence = server.handle(M.MAVLink_mission_request_list_message(*ME, M.MAV_MISSION_TYPE_FENCE), *GCS)
    assert fence.messages[0].count == 0


def test_result_names() -> None:
    assert mission_result_name(M.MAV_MISSION_ACCEPTED) == "MAV_MISSION_ACCEPTED"
    assert mission_result_name(M.MAV_MISSION_INVALID_PARAM7) == "MAV_MISSION_INVALID_PARAM7"
    assert mission_result_name(200) == "MAV_MISSION_RESULT 200"


# --- goal_input ---------------------------------------------------------------


def test_goal_frames_by_hand() -> None:
    ned = goal_from_position(M.MAV_FRAME_LOCAL_NED, 20000, -10000, -1.5, int_xy=True)
    np.testing.assert_allclose(ned, [-1.0, 2.0, 1.5])
    np.testing.assert_allclose(goal_from_position(M.MAV_FRAME_LOCAL_NED, 2.0, -1.0, -1.5, int_xy=False), ned)
    np.testing.assert_allclose(
        goal_from_position(M.MAV_FRAME_LOCAL_ENU, 1.0, 2.0, 3.0, int_xy=False), [1, 2, 3]
    )
    origin = FrameContext(GeodeticOrigin(47.0, 8.0, 500.0), home_alt_amsl_m=480.0)
    # Relative altitude: above home (480 m), and the local origin is at 500 m: 30 m above home is 10 m up.
    rel = goal_from_position(
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 470000000, 80000000, 30.0, int_xy=True, context=origin
    )
    np.testing.assert_allclose(rel, [0.0, 0.0, 10.0], atol=1e-9)
    with pytest.raises(GoalRefused, match="needs the home altitude"):
        goal_from_position(
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            47.0,
            8.0,
            30.0,
            int_xy=False,
            context=FrameContext(origin.origin),
        )
    with pytest.raises(GoalRefused, match=r"latitude 95\.0+ deg"):
        goal_from_position(M.MAV_FRAME_GLOBAL, 95.0, 8.0, 500.0, int_xy=False, context=origin)


def test_goal_limits() -> None:
    limits = GoalLimits(ROOM, 10.0)
    limits.check([3.0, 0.0, 1.5], [0.0, 0.0, 1.5])
    with pytest.raises(GoalRefused) as exc:
        limits.check([3.0, 0.0, 1.5], None)
    assert exc.value.command_result == M.MAV_RESULT_TEMPORARILY_REJECTED
    with pytest.raises(GoalRefused) as exc:
        limits.check([3.0, 0.0, 1.5], [math.nan, 0.0, 0.0])
    assert exc.value.command_result == M.MAV_RESULT_TEMPORARILY_REJECTED
    with pytest.raises(GoalRefused, match="is outside the map") as exc:
        limits.check([3.0, 0.0, 7.0], [0.0, 0.0, 1.5])
    assert exc.value.command_result == M.MAV_RESULT_DENIED
    with pytest.raises(GoalRefused, match="not three finite numbers"):
        limits.check([math.inf, 0.0, 1.5], [0.0, 0.0, 1.5])
    with pytest.raises(ValueError, match="max_goal_range_m must be a positive number of metres"):
        GoalLimits(None, 0.0)


# --- hostile sequences ----------------------------------------------------------------------------------

_F32 = st.floats(allow_nan=True, allow_infinity=True, width=32)
_I32 = st.integers(-(2**31), 2**31 - 1)
_MSG = st.one_of(
    st.builds(
        lambda n, t: M.MAVLink_mission_count_message(*ME, n, t), st.integers(0, 65535), st.integers(0, 255)
    ),
    st.builds(
        lambda seq, frame, cmd, x, y, z, t: M.MAVLink_mission_item_int_message(
            *ME, seq, frame, cmd, 0, 1, 0.0, 0.0, 0.0, 0.0, x, y, z, t
        ),
        st.integers(0, 6),
        st.sampled_from([0, 1, 3, 4, 5, 6, 8, 255]),
        st.sampled_from([M.MAV_CMD_NAV_WAYPOINT] * 4 + [M.MAV_CMD_NAV_LAND, 65535]),
        _I32,
        _I32,
        _F32,
        st.sampled_from([0, 0, 0, 1, 255]),
    ),
    st.builds(
        lambda seq, x, y, z: M.MAVLink_mission_item_message(
            *ME, seq, M.MAV_FRAME_LOCAL_ENU, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, x, y, z
        ),
        st.integers(0, 6),
        _F32,
        _F32,
        _F32,
    ),
    st.builds(lambda t: M.MAVLink_mission_request_list_message(*ME, t), st.integers(0, 255)),
    st.builds(
        lambda s, t: M.MAVLink_mission_request_int_message(*ME, s, t),
        st.integers(0, 65535),
        st.integers(0, 2),
    ),
    st.builds(lambda r: M.MAVLink_mission_ack_message(*ME, r, 0), st.integers(0, 255)),
    st.just(M.MAVLink_mission_clear_all_message(*ME, 0)),
)


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(st.lists(st.tuples(_MSG, st.sampled_from([GCS, OTHER_GCS]), st.floats(0.0, 0.6)), max_size=30))
def test_any_message_sequence_is_answered_and_leaves_only_checked_goals(
    steps: list[tuple[Any, Any, float]],
) -> None:
    clock = Clock()
    auth = Authority(GoalLimits(ROOM, 30.0))
    server = MissionServer(auth, clock=clock)
    for msg, partner, dt_s in steps:
        clock.t += dt_s
        for reply in (server.handle(msg, *partner), server.service()):
            for out in reply.messages:
                assert out.get_type() in (
                    "MISSION_REQUEST_INT",
                    "MISSION_ACK",
                    "MISSION_COUNT",
                    "MISSION_ITEM_INT",
                )
                out.pack(M.MAVLink(None, srcSystem=1, srcComponent=191))  # every answer encodes
    for goal in auth.goals.goals_enu_m:
        assert np.all(np.isfinite(goal))
        auth.limits.check(goal, goal)  # inside the map (the range from itself is 0)
