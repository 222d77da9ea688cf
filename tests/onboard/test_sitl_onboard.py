"""End to end over the wire: the SITL server and the onboard runtime as separate processes on loopback.

The onboard runtime flies test models (a fixed-weight encoder and an analytic go-to-goal agent, both with
valid contracts) to a goal 6 m away in the empty fixture, hovers there and lands; in a second flight the
LiDAR stream is cut mid-flight and the runtime must brake, hover and hand over to the autopilot's Hold.
A ground-station listener on the GCS port watches what an operator would see.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from hil.px4_client import px4_mode_name
from hil.sim_demo import start_sitl, stop_process
from hil.udp_relay import UdpRelay
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from tests.conftest import free_udp_ports

pytestmark = [pytest.mark.slow, pytest.mark.network]

GOAL = (6.0, 0.0, 1.5)


class GcsWatcher:
    """What QGroundControl would see on the GCS link: mode, position, the onboard computer's STATUSTEXT."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")
        self.mode = ""
        self.armed = False
        self.pos_ned = (math.nan, math.nan, math.nan)
        self.speed = math.nan
        self.onboard_text: list[tuple[float, str]] = []
        self.min_goal_dist = math.inf
        self.latent_arrays = 0

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.mode = px4_mode_name(msg.custom_mode)
                self.armed = bool(msg.base_mode & 128)
            elif t == "LOCAL_POSITION_NED":
                self.pos_ned = (msg.x, msg.y, msg.z)
                self.speed = math.sqrt(msg.vx**2 + msg.vy**2 + msg.vz**2)
                east, north, up = msg.y, msg.x, -msg.z
                self.min_goal_dist = min(self.min_goal_dist, math.dist((east, north, up), GOAL))
            elif t == "STATUSTEXT" and msg.get_srcComponent() == 191:
                self.onboard_text.append((time.monotonic(), msg.text))
            elif t == "DEBUG_FLOAT_ARRAY" and msg.get_srcComponent() == 191:
                self.latent_arrays += 1

    def wait(self, predicate, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > end:
                raise AssertionError(
                    f"timed out waiting for {what}; mode {self.mode}, texts {self.onboard_text[-8:]}"
                )
            self.pump(0.1)

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def stack(tmp_path: Path):
    ob, ob_bind, gcs, gcs_bind, sim_lidar, onboard_lidar = free_udp_ports(6)
    enc, agent = tmp_path / "encoder.onnx", tmp_path / "agent.onnx"
    build_test_encoder(enc)
    build_go_to_goal_agent(agent, a_max_m_s2=3.0)
    meta = tmp_path / "os1.json"
    sitl_log = tmp_path / "sitl.log"
    sitl = start_sitl(
        "empty",
        0,
        ports={"onboard": ob, "onboard_bind": ob_bind, "gcs": gcs, "gcs_bind": gcs_bind, "lidar": sim_lidar},
        extra=["--metadata", str(meta)],
        log_path=sitl_log,
    )
    relay = UdpRelay(sim_lidar, onboard_lidar)
    gcs_watch = GcsWatcher(gcs)
    procs: list[subprocess.Popen[bytes]] = [sitl]
    end = time.monotonic() + 20
    while not meta.exists() and time.monotonic() < end:
        time.sleep(0.1)
    assert meta.exists(), sitl_log.read_text()

    def start_onboard(goals: str, extra: list[str] | None = None) -> tuple[subprocess.Popen[bytes], Path]:
        summary = tmp_path / "summary.json"
        log = open(tmp_path / "onboard.log", "wb")  # noqa: SIM115
        cmd = [
            sys.executable,
            "-m",
            "onboard.cli",
            "--autopilot",
            f"udpin:127.0.0.1:{ob}",
            "--lidar-host",
            "127.0.0.1",
            "--lidar-port",
            str(onboard_lidar),
            "--lidar-metadata",
            str(meta),
            "--encoder",
            str(enc),
            "--agent",
            str(agent),
            "--goals",
            goals,
            "--lidar-clock",
            "autopilot",
            "--summary-json",
            str(summary),
            "--duration",
            "90",
            *(extra or []),
        ]
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(p)
        return p, summary

    yield start_onboard, relay, gcs_watch, sitl, sitl_log, tmp_path
    gcs_watch.close()
    relay.close()
    for p in reversed(procs):
        stop_process(p)


def _collisions(sitl: subprocess.Popen[bytes], log: Path) -> int:
    stop_process(sitl)
    m = re.search(r"collisions: (\d+)", log.read_text())
    assert m, log.read_text()[-2000:]
    return int(m.group(1))


def test_onboard_flies_to_a_goal_6m_away_and_lands(stack) -> None:
    start_onboard, _relay, gcs, sitl, sitl_log, tmp = stack
    onboard, summary_path = start_onboard(f"{GOAL[0]},{GOAL[1]},{GOAL[2]}")
    gcs.wait(lambda: gcs.mode == "OFFBOARD", 40, "Offboard")
    gcs.wait(lambda: gcs.min_goal_dist < 1.0, 30, "the goal")
    try:
        code = onboard.wait(60)
    except subprocess.TimeoutExpired:
        pytest.fail((tmp / "onboard.log").read_text()[-3000:])
    log = (tmp / "onboard.log").read_text()
    assert code == 0, log[-3000:]
    import json

    summary = json.loads(summary_path.read_text())
    assert summary["goals_reached"] == 1 and summary["reason"] == "mission complete, landed"
    assert summary["scans_integrated"] > 50
    assert summary["fault_events"] == {}
    assert summary["warm_up_s"] > 0.0, "the CLI did not warm the core up before flying"
    assert gcs.latent_arrays > 10, "no latent telemetry reached the GCS link"
    assert any("goal 1 of 1 reached" in t for _, t in gcs.onboard_text)
    assert _collisions(sitl, sitl_log) == 0


def test_lidar_loss_mid_flight_brakes_then_holds(stack) -> None:
    start_onboard, relay, gcs, sitl, sitl_log, _tmp = stack
    onboard, _ = start_onboard("6,0,1.5;-6,0,1.5")
    gcs.wait(lambda: gcs.mode == "OFFBOARD", 40, "Offboard")
    gcs.wait(lambda: gcs.speed > 0.8, 20, "the vehicle under way")
    relay.drop_all = True
    cut = time.monotonic()
    gcs.wait(lambda: any("brake-and-hover: LIDAR_STALE" in t for _, t in gcs.onboard_text), 3, "the brake")
    braked = next(t for t, text in gcs.onboard_text if "brake-and-hover" in text)
    # Stale after 0.3 s without a latent, plus up to one frame and the link: well under a second.
    assert braked - cut < 1.0
    gcs.wait(lambda: gcs.mode == "AUTO.LOITER", 4, "the Hold handover")
    gcs.pump(2.0)
    assert gcs.speed < 0.3
    assert _collisions(sitl, sitl_log) == 0
    onboard.terminate()
