"""MAVLink 2 signing of the PX4 presentation: each kind of refusal counted apart, replays across links,
forged timestamps, unsigned frames neither handled nor forwarded (OS-assigned loopback ports)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tests.conftest import signed_encoder
from tests.sim_bridge.test_mavlink_autopilot import KEY, OTHER_KEY, Harness

pytestmark = pytest.mark.network


def _arm(mav: Any) -> bytes:
    frame: bytes = mavlink2.MAVLink_command_long_message(
        1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
    ).pack(mav)
    return frame


def _signature_counters(h: Harness) -> dict[str, int]:
    return {k: v for k, v in h.ap.counters.items() if k.startswith("signature_")}


@pytest.fixture
def attacker() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    yield s
    s.close()


@pytest.fixture
def shared_key(tmp_path: Path) -> Iterator[Harness]:
    harness = Harness(tmp_path, onboard_key=KEY, gcs_key=KEY)
    yield harness
    harness.close()


def test_each_refusal_is_counted_by_kind(shared_key: Harness, attacker: socket.socket) -> None:
    h = shared_key
    dest = h.ap_address("onboard")
    attacker.sendto(_arm(signed_encoder(1, 191, None, link_id=5)), dest)  # unsigned
    attacker.sendto(_arm(signed_encoder(1, 191, OTHER_KEY, link_id=5)), dest)  # wrong key
    good = signed_encoder(1, 191, KEY, link_id=5)
    captured = _arm(good)
    attacker.sendto(captured, dest)  # genuine (the test holds the key): arms
    h.pump(0.02)
    assert h.sim.commander.armed
    h.sim.commander.disarm(h.sim.time_s)
    attacker.sendto(captured, dest)  # the same frame again
    attacker.sendto(
        _arm(signed_encoder(1, 191, KEY, link_id=6, offset_s=-120.0)), dest
    )  # a two-minute-old capture
    h.pump(0.02)
    assert not h.sim.commander.armed
    assert _signature_counters(h) == {
        "signature_rejected": 4,
        "signature_unsigned": 1,
        "signature_bad": 1,
        "signature_replay": 1,
        "signature_stale": 1,
    }


def test_a_frame_captured_on_one_link_is_a_replay_on_the_other(
    shared_key: Harness, attacker: socket.socket
) -> None:
    h = shared_key
    captured = _arm(signed_encoder(255, 190, KEY, link_id=5))
    attacker.sendto(captured, h.ap_address("gcs"))
    h.pump(0.02)
    assert h.sim.commander.armed
    h.sim.commander.disarm(h.sim.time_s)
    attacker.sendto(captured, h.ap_address("onboard"))
    h.pump(0.02)
    assert not h.sim.commander.armed
    assert h.ap.counters["signature_replay"] == 1


def test_links_with_different_keys_refuse_each_others_frames(tmp_path: Path, attacker: socket.socket) -> None:
    h = Harness(tmp_path, onboard_key=KEY, gcs_key=OTHER_KEY)
    try:
        attacker.sendto(_arm(signed_encoder(255, 190, OTHER_KEY, link_id=5)), h.ap_address("onboard"))
        h.pump(0.02)
        assert not h.sim.commander.armed and h.ap.counters["signature_bad"] == 1
    finally:
        h.close()


def test_a_forged_future_timestamp_does_not_poison_the_stream(
    shared_key: Harness, attacker: socket.socket
) -> None:
    h = shared_key
    dest = h.ap_address("onboard")
    forged = signed_encoder(1, 191, OTHER_KEY, link_id=5)
    forged.signing.timestamp = (1 << 48) - 10
    attacker.sendto(_arm(forged), dest)
    attacker.sendto(_arm(signed_encoder(1, 191, KEY, link_id=5)), dest)  # same stream, genuine
    h.pump(0.02)
    assert h.sim.commander.armed
    assert h.ap.counters["signature_bad"] == 1 and h.ap.counters["signature_replay"] == 0


def test_unsigned_control_messages_are_refused_and_nothing_unsigned_is_forwarded(
    shared_key: Harness, attacker: socket.socket
) -> None:
    h = shared_key
    mav = signed_encoder(1, 191, None, link_id=5)
    for msg in (
        mavlink2.MAVLink_manual_control_message(1, 0, 0, 1000, 0, 0),
        mavlink2.MAVLink_setup_signing_message(1, 1, [0] * 32, 0),
        mavlink2.MAVLink_mission_clear_all_message(1, 1, 0),
        mavlink2.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", 0.8, mavlink2.MAV_PARAM_TYPE_REAL32),
    ):
        attacker.sendto(msg.pack(mav), h.ap_address("onboard"))
    # An unsigned onboard-computer STATUSTEXT: PX4 would forward 191's traffic to the GCS; not unverified.
    attacker.sendto(
        mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_EMERGENCY, b"spoofed", 0, 0).pack(mav),
        h.ap_address("onboard"),
    )
    h.pump(0.05)
    assert h.ap.counters["signature_unsigned"] == 4
    assert h.sim.params["MPC_THR_HOVER"] == pytest.approx(0.5)
    assert h.ap.counters["forwarded"] == 0
    assert not [m for m in h.of("gcs", "STATUSTEXT") if "spoofed" in str(m.text)]
