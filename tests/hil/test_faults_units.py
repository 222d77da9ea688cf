"""The fault injector's parts and the product behaviour the fault scenarios rely on, without processes.

Fast: the proxy on loopback sockets, the mutators against the onboard decoders (the LiDAR frame assembler,
pymavlink), the NaN-band agent in onnxruntime, the mission map checks, and the runtime's restart / resume
behaviour tick by tick with the fakes of tests/onboard/test_runtime.py.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from hil.faults.mutations import (
    FrameIdMutator,
    MavlinkFieldMutator,
    inject_other_profile,
    inject_wrong_size,
    other_profile_packet_size,
    packet_format,
)
from hil.faults.proxy import FaultSpec, UdpFaultProxy
from hil.faults.scenarios import SCENARIOS, build_nan_band_agent
from onboard.io.autopilot_link import IncomingCommand
from onboard.mission import MissionError, check_goals_in_map, load_map, mission_from_dict
from onboard.runtime import MAV_CMD_MISSION_START, Phase, RuntimeConfig
from tests.conftest import free_udp_ports
from tests.onboard.test_runtime import (
    IN_AIR,
    ON_GROUND,
    FakeEstimator,
    Rig,
    core,
    geometry,
    state,
)

__all__ = ["core", "geometry"]  # fixtures re-used from the runtime tests

sim_lidar = pytest.importorskip("sim_bridge.lidar")


# --- the proxy ----------------------------------------------------------------------------------------------


class _Ends:
    """A sender bound on one port, a receiver on another, a proxy between them."""

    def __init__(self) -> None:
        near, far = free_udp_ports(2)
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", far))
        self.rx.settimeout(0.5)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.bind(("127.0.0.1", 0))
        self.tx.settimeout(0.5)
        self.proxy = UdpFaultProxy(near, far, seed=3)
        self.near = near

    def send(self, payloads: list[bytes]) -> None:
        for p in payloads:
            self.tx.sendto(p, ("127.0.0.1", self.near))

    def receive(self, n_max: int, timeout_s: float = 1.0) -> list[bytes]:
        out: list[bytes] = []
        end = time.monotonic() + timeout_s
        while len(out) < n_max and time.monotonic() < end:
            try:
                out.append(self.rx.recv(65535))
            except TimeoutError:
                break
        return out

    def close(self) -> None:
        self.proxy.close()
        self.rx.close()
        self.tx.close()


@pytest.fixture
def ends():
    e = _Ends()
    yield e
    e.close()


def _numbered(n: int) -> list[bytes]:
    return [i.to_bytes(4, "big") for i in range(n)]


def test_proxy_forwards_both_ways_and_answers_the_sender(ends: _Ends) -> None:
    ends.send([b"ping"])
    assert ends.receive(1) == [b"ping"]
    # The receiver answers the proxy's far socket; the answer goes back to the sender's address.
    ends.rx.sendto(b"pong", ("127.0.0.1", ends.proxy._far.getsockname()[1]))
    assert ends.tx.recv(100) == b"pong"


def test_proxy_drop_thin_duplicate_swap_and_stall(ends: _Ends) -> None:
    ends.proxy.set_fault(forward=FaultSpec(drop_all=True))
    ends.send(_numbered(20))
    assert ends.receive(20, 0.3) == []
    ends.proxy.set_fault(forward=FaultSpec(loss_fraction=0.3))
    ends.send(_numbered(400))
    got = ends.receive(400, 1.0)
    assert 0.55 * 400 < len(got) < 0.85 * 400  # seeded, so this is one fixed draw around 70 %
    ends.proxy.set_fault(forward=FaultSpec(duplicate=True))
    ends.send([b"a", b"b"])
    assert ends.receive(4) == [b"a", b"a", b"b", b"b"]
    ends.proxy.set_fault(forward=FaultSpec(swap_pairs=True))
    ends.send([b"1", b"2", b"3", b"4"])
    assert ends.receive(4) == [b"2", b"1", b"4", b"3"]
    ends.proxy.set_fault(forward=FaultSpec(stall=True))
    ends.send([b"x", b"y"])
    assert ends.receive(2, 0.3) == []
    ends.proxy.clear()  # the backlog comes out at once, in order
    assert ends.receive(2) == [b"x", b"y"]


def test_proxy_delay_keeps_order_and_adds_the_latency(ends: _Ends) -> None:
    ends.proxy.set_fault(forward=FaultSpec(delay_s=0.2))
    t0 = time.monotonic()
    ends.send(_numbered(5))
    got = ends.receive(5, 2.0)
    assert got == _numbered(5)
    assert time.monotonic() - t0 >= 0.19


# --- LiDAR mutators against the onboard frame assembler -------------------------------------------------


@pytest.fixture(scope="module")
def lidar_frames() -> tuple[str, list[bytes]]:
    """The simulated OS1's metadata and three consecutive frames of packets (frame ids 0, 1, 2)."""
    import ouster.sdk.core as core

    info = sim_lidar.make_sensor_info()
    meta = sim_lidar.metadata_json(info)
    pf = core.PacketFormat(core.SensorInfo(meta))
    packets = []
    for fid in range(3):
        for slot in range(512 // 16):
            p = core.LidarPacket(pf)
            pf.set_frame_id(p, fid)
            for c in range(16):
                col = slot * 16 + c
                pf.set_col_timestamp(p, c, int((fid * 0.1 + col * 0.1 / 512) * 1e9) + 10**9)
                pf.set_col_measurement_id(p, c, col)
                pf.set_col_status(p, c, 1)
            packets.append(bytes(p.buf))
    return meta, packets


def _assemble(meta: str, packets: list[bytes]) -> Any:
    from ouster.sdk import core

    from onboard.io.lidar_receiver import LidarFrameAssembler

    asm = LidarFrameAssembler(core.SensorInfo(meta))
    frames = asm.decode_packets(packets, 1.0)
    return asm.stats, frames


def test_clean_frames_assemble(lidar_frames: tuple[str, list[bytes]]) -> None:
    stats, _ = _assemble(*lidar_frames)
    assert stats.frames_out == 3, stats


def test_frame_id_mutator_costs_exactly_one_frame(lidar_frames: tuple[str, list[bytes]]) -> None:
    meta, packets = lidar_frames
    mutate = FrameIdMutator(packet_format(meta), offset=1000, frames=1)
    out = [q for p in packets for q in mutate(p)]
    assert mutate.packets_mutated == 32
    stats, frames = _assemble(meta, out)
    # Rejected, counted, never raised; 32 mutually consistent packets also look like a sensor restart, which
    # the assembler follows after 4 (resync): the corrupted frame comes out partial under its wrong id, and
    # the true ids are followed again the same way (frame 2 lacks 3 packets; it has no successor here).
    assert [f.frame_id for f in frames] == [0, 1000 + 1]
    assert stats.wrong_frame_id == 6 and stats.resyncs == 2
    assert stats.frames_partial == 1 and stats.packets_missing == 3


def test_wrong_size_and_other_profile_packets_are_dropped_and_counted(
    lidar_frames: tuple[str, list[bytes]],
) -> None:
    meta, packets = lidar_frames
    other = other_profile_packet_size(meta)
    assert other != len(packets[0])
    for mutate in (inject_wrong_size(), inject_other_profile(other)):
        out = [q for p in packets for q in mutate(p)]
        stats, _ = _assemble(meta, out)
        assert stats.frames_out == 3 and stats.wrong_size == len(packets) // 2


def test_mavlink_mutator_repacks_nan_and_inf_that_the_link_rejects() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = 42
    buf = mavlink2.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -1.5, 0.1, 0.2, 0.3).pack(mav)
    mutate = MavlinkFieldMutator({"LOCAL_POSITION_NED": {"x": math.nan, "vz": math.inf}})
    (out,) = mutate(bytes(buf))
    parser = mavlink2.MAVLink(None)
    (msg,) = parser.parse_buffer(out)
    assert msg.get_type() == "LOCAL_POSITION_NED" and msg.get_seq() == 42 and msg.get_srcSystem() == 1
    assert math.isnan(msg.x) and math.isinf(msg.vz) and msg.y == 2.0
    # Other messages pass byte for byte.
    hb = bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(mav))
    assert mutate(hb) == [hb]


def test_nan_band_agent_passes_the_warm_up_and_fails_in_the_band(tmp_path: Path) -> None:
    import onnxruntime as ort

    from onboard.policy import load_models
    from onboard.testing_models import build_test_encoder

    build_nan_band_agent(tmp_path / "agent.onnx")
    build_test_encoder(tmp_path / "encoder.onnx")
    load_models(tmp_path / "encoder.onnx", tmp_path / "agent.onnx")  # the start-up gate accepts it
    sess = ort.InferenceSession(str(tmp_path / "agent.onnx"))
    obs = np.zeros((1, 56), dtype=np.float32)
    for gx, finite in ((0.0, True), (0.6, True), (0.3, False)):
        obs[0, 50] = gx
        (a,) = sess.run(None, {"observation": obs})
        assert bool(np.all(np.isfinite(a))) is finite


def test_every_scenario_has_a_unique_name_and_an_expectation() -> None:
    names = [s.name for s in SCENARIOS]
    assert len(names) == len(set(names)) and all(s.expected and s.fault for s in SCENARIOS)


# --- the mission map --------------------------------------------------------------------------------------


MAP = {
    "bounds_enu_m": [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]],
    "keep_out": [{"name": "pillar", "min_enu_m": [-1.0, 3.0, 0.0], "max_enu_m": [1.0, 5.0, 6.5]}],
}


def test_goals_outside_the_map_or_in_an_obstacle_are_refused_with_the_reason(tmp_path: Path) -> None:
    path = tmp_path / "map.json"
    path.write_text(json.dumps(MAP))
    m = load_map(path)
    check_goals_in_map([np.array([6.0, 0.0, 1.5])], m)
    with pytest.raises(
        MissionError, match=r"goal 2 \(15.00, 0.00, 1.50\) m is outside the map \(x in \[-9.50"
    ):
        check_goals_in_map([np.array([6.0, 0.0, 1.5]), np.array([15.0, 0.0, 1.5])], m)
    with pytest.raises(MissionError, match=r"goal 1 .* inside the obstacle 'pillar'"):
        check_goals_in_map([np.array([0.0, 4.0, 1.5])], m)
    with pytest.raises(MissionError, match="inside the obstacle"):
        mission_from_dict({"goals": [[0.5, 3.5, 2.0]], "map": MAP})
    with pytest.raises(MissionError, match="lower corner"):
        mission_from_dict({"goals": [[0.0, 0.0, 1.0]], "map": {"bounds_enu_m": [[1, 1, 1], [0, 0, 0]]}})


# --- the runtime: restarts and resuming ------------------------------------------------------------------


class _Clock:
    resets = 0


class _RestartingEstimator(FakeEstimator):
    """The runtime tests' fake estimator plus the autopilot clock-reset counter of the real one."""

    def __init__(self) -> None:
        super().__init__()
        self.autopilot_clock = _Clock()


def _acks(rig: Rig) -> list[tuple[int, int]]:
    return rig.link.acks  # type: ignore[attr-defined]


def _with_acks(rig: Rig) -> Rig:
    rig.link.acks = []  # type: ignore[attr-defined]
    rig.link.send_command_ack = lambda cmd, result: rig.link.acks.append((cmd.command, result))  # type: ignore[attr-defined]
    return rig


def test_a_runtime_started_in_flight_does_not_arm_or_take_off(core: Any) -> None:
    rig = Rig(core)
    rig.link.set_status(armed=True, mode="AUTO.LOITER", landed=IN_AIR)
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.OPERATOR, 5.0, "operator phase")
    assert "arm" not in rig.link.names() and "takeoff" not in rig.link.names()
    assert rig.link.text_matching("already airborne")
    rig.step_for(0.2)
    assert rig.link.setpoints, "streams so that the operator's Offboard switch is accepted"
    rig.link.set_status(mode="OFFBOARD")
    rig.step_until(lambda: rig.rt.phase is Phase.MISSION, 2.0, "mission")


def test_autopilot_restart_waits_and_rearms_only_when_told(core: Any) -> None:
    est = _RestartingEstimator()
    rig = _with_acks(Rig(core, estimator=est))
    rig.fly_to_mission()
    # The autopilot reboots: its clock goes back, it boots disarmed in Hold on the ground.
    est.autopilot_clock.resets += 1
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.step()
    assert rig.rt.phase is Phase.WAIT_OPERATOR and rig.rt.summary.autopilot_restarts == 1
    n_arm = rig.link.names().count("arm")
    rig.step_for(10.0)
    assert rig.rt.phase is Phase.WAIT_OPERATOR and rig.link.names().count("arm") == n_arm
    rig.rt._incoming.append(IncomingCommand(MAV_CMD_MISSION_START, (0.0,) * 7, 255, 190, rig.now))
    rig.step()
    assert _acks(rig) == [(MAV_CMD_MISSION_START, 0)]
    rig.step_until(lambda: rig.link.names().count("arm") > n_arm, 2.0, "arming")
    rig.step_until(lambda: rig.rt.phase is Phase.MISSION, 10.0, "mission again")


def test_a_silent_autopilot_that_comes_back_disarmed_is_a_restart(core: Any) -> None:
    rig = _with_acks(Rig(core, config=RuntimeConfig(hold_before_land_s=30.0)))
    rig.fly_to_mission()
    rig.link.autopilot = False  # it stops answering; the heartbeat stays old
    rig.step_for(4.0)
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.step()
    assert rig.rt.phase is Phase.WAIT_OPERATOR
    # MISSION_START outside WAIT_OPERATOR is refused, not ignored.
    rig.rt._incoming.append(IncomingCommand(MAV_CMD_MISSION_START, (0.0,) * 7, 255, 190, rig.now))
    rig.rt.phase = Phase.MISSION
    rig.step()
    assert _acks(rig)[-1] == (MAV_CMD_MISSION_START, 1)


def test_after_a_failsafe_hold_the_operator_resumes_with_offboard(core: Any) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.lidar_on = False
    rig.step_until(lambda: rig.rt.phase is Phase.FAILSAFE_HOLD, 3.0, "failsafe Hold")
    rig.step_until(
        lambda: rig.link.status is not None and rig.link.status.mode_name == "AUTO.LOITER", 1.0, "Hold"
    )
    rig.step()
    n = len(rig.link.setpoints)
    rig.step_for(0.5)
    assert len(rig.link.setpoints) == n, "no setpoints while the inputs are bad"
    rig.lidar_on = True
    rig.next_scan_s = rig.now
    rig.step_until(lambda: bool(rig.link.text_matching("inputs recovered in Hold")), 2.0, "recovery")
    rig.step_for(0.2)
    assert len(rig.link.setpoints) > n, "streams again once the inputs are good"
    assert rig.rt.phase is Phase.FAILSAFE_HOLD
    rig.link.set_status(mode="OFFBOARD")
    rig.step_until(lambda: rig.rt.phase is Phase.MISSION, 1.0, "mission resumed")


def test_offboard_while_entering_it_on_bad_inputs_is_the_mission_with_its_failsafe(core: Any) -> None:
    # An operator (or a late ACK) puts the vehicle in Offboard while the runtime, just after the takeoff, still
    # brakes on a stale LiDAR: the runtime flies it, so the mission's brake-then-Hold applies, not a 30 s wait.
    rig = Rig(core)
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.ENTER_OFFBOARD, 10.0, "entering Offboard")
    rig.lidar_on = False
    rig.step_for(0.6)
    assert rig.rt.phase is Phase.ENTER_OFFBOARD and "mode:OFFBOARD" not in rig.link.names()
    rig.link.set_status(mode="OFFBOARD")
    rig.step()
    assert rig.rt.phase is Phase.MISSION
    rig.step_until(lambda: rig.rt.phase is Phase.FAILSAFE_HOLD, 2.0, "failsafe Hold")
    assert "hold" in rig.link.names()
