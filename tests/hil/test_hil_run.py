"""Hardware in the loop on one machine: the onboard runtime flies the SITL over a serial line (a pty pair)
and from its own network namespace across a veth pair, pinned to a core; every run leaves nothing behind.

The models are the test doubles of onboard.testing_models (a fixed-weight encoder and the analytic go-to-goal
agent), as in tests/onboard/test_sitl_onboard.py, so the flights test the wire, not a learned policy.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hil.hil_run import HilConfig, run_hil
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from tests.conftest import free_udp_ports
from tests.hil.hil_helpers import processes_mentioning, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.network]
pytest.importorskip("mujoco")


@pytest.fixture
def models(tmp_path: Path) -> tuple[Path, Path]:
    enc, agent = tmp_path / "models" / "encoder.onnx", tmp_path / "models" / "agent.onnx"
    enc.parent.mkdir()
    build_test_encoder(enc)
    build_go_to_goal_agent(agent, a_max_m_s2=3.0)
    return enc, agent


def _netns_problem() -> str | None:
    from hil.netns import capability_problem

    problem = capability_problem()
    if problem is None:
        # Root in a container may still lack CAP_NET_ADMIN: try it.
        probe = subprocess.run(
            ["ip", "netns", "add", f"lpprobe{os.getpid()}"], capture_output=True, text=True
        )
        if probe.returncode != 0:
            return f"ip netns add failed: {probe.stderr.strip()}"
        subprocess.run(["ip", "netns", "del", f"lpprobe{os.getpid()}"], capture_output=True)
    return problem


def _core() -> int:
    # One core for the onboard runtime: the last usable one (the SITL stays unpinned).
    return max(os.sched_getaffinity(0))


def test_onboard_flies_takeoff_goal_and_landing_over_a_serial_line(
    tmp_path: Path, models: tuple[Path, Path]
) -> None:
    pytest.importorskip("serial", reason="pyserial is needed for the serial link (the sim extra)")
    enc, agent = models
    cfg = HilConfig(
        out=tmp_path / "run",
        link="serial",
        netns=False,
        cores=[_core()],
        baud=921600,
        goals="3,0,1.5",
        duration_s=60,
        free_ports=True,
        encoder=enc,
        agent=agent,
    )
    res = run_hil(cfg)
    sitl_log = (cfg.out / "sitl.log").read_text()
    onboard_log = (cfg.out / "onboard.log").read_text()
    assert res.ok, f"{res.reason}\n{onboard_log[-3000:]}\n{sitl_log[-1500:]}"
    assert res.summary["goals_reached"] == 1 and res.summary["reason"] == "mission complete, landed"
    # MAVLink really went down the line: the simulator opened no onboard UDP port and said so, the onboard
    # runtime was given the pty, and both directions carried traffic (telemetry down, setpoints up).
    assert "onboard link on serial" in sitl_log
    onboard_cmd = res.commands["onboard"]
    url = onboard_cmd[onboard_cmd.index("--autopilot") + 1]
    assert url.startswith("/dev/pts/") and url.endswith(",921600")
    assert res.serial_bytes_sim_to_onboard is not None and res.serial_bytes_sim_to_onboard > 100_000
    assert res.serial_bytes_onboard_to_sim is not None and res.serial_bytes_onboard_to_sim > 10_000
    assert res.onboard_thread_cores == [[_core()]]
    assert res.collisions == 0
    assert processes_mentioning(str(tmp_path)) == []


def test_onboard_in_its_own_network_namespace_flies_across_a_veth_pair(
    tmp_path: Path, models: tuple[Path, Path]
) -> None:
    problem = _netns_problem()
    if problem:
        pytest.skip(f"no network namespaces here: {problem}")
    from hil.netns import link_exists, namespace_exists

    enc, agent = models
    core = _core()
    cfg = HilConfig(
        out=tmp_path / "run",
        link="udp",
        netns=True,
        cores=[core],
        goals="3,0,1.5",
        duration_s=60,
        gcs_port=free_udp_ports(1)[0],  # not 14550: that may be another test's ground station
        encoder=enc,
        agent=agent,
    )
    res = run_hil(cfg)
    onboard_log = (cfg.out / "onboard.log").read_text()
    assert res.ok, f"{res.reason}\n{onboard_log[-3000:]}"
    assert res.summary["goals_reached"] == 1
    # It ran elsewhere on the network: its own namespace, PX4's and Ouster's default ports, the host across
    # the veth (the LiDAR's megabytes one way, setpoints and heartbeats the other).
    assert res.onboard_in_own_netns is True
    assert res.netns is not None
    assert "udpin:0.0.0.0:14540" in res.commands["onboard"]
    assert res.commands["onboard"][:3] == ["ip", "netns", "exec"]
    assert res.veth_bytes_host_rx_tx is not None
    rx, tx = res.veth_bytes_host_rx_tx
    assert tx > 5_000_000 and rx > 20_000, (rx, tx)
    # Every thread of the onboard process, the perception worker and onnxruntime's included, was pinned.
    assert res.onboard_threads_seen >= 2
    assert res.onboard_thread_cores == [[core]]
    # Nothing is left: no namespace, no link, no process.
    assert not namespace_exists(res.netns["name"])
    assert not link_exists(res.netns["host_if"])
    assert processes_mentioning(str(tmp_path)) == []


def test_sigterm_mid_flight_tears_down_processes_namespace_and_link(
    tmp_path: Path, models: tuple[Path, Path]
) -> None:
    problem = _netns_problem()
    if problem:
        pytest.skip(f"no network namespaces here: {problem}")
    from hil.netns import link_exists, namespace_exists

    enc, agent = models
    out = tmp_path / "run"
    cmd = [
        *[sys.executable, "-m", "hil.hil_run", "--cores", str(_core()), "--goals", "3,0,1.5"],
        *["--duration", "60", "--gcs-port", str(free_udp_ports(1)[0])],
        *["--encoder", str(enc), "--agent", str(agent)],
        *["--out", str(out)],
    ]
    log = open(tmp_path / "hil.log", "wb")  # noqa: SIM115
    harness = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    ns_name = f"lphil{harness.pid}"
    try:
        # Wait until the onboard runtime runs inside the namespace, then pull the plug.
        # (after the launchers' execs: ip netns exec -> hil.pin -> python -m onboard.cli)
        wait_until(
            lambda: any(
                c.split()[1:3] == ["-m", "onboard.cli"]
                for _, c in processes_mentioning(str(out / "onboard_summary.json"))
            ),
            60,
            "the onboard runtime to start",
        )
        assert namespace_exists(ns_name)
        harness.send_signal(signal.SIGTERM)
        code = harness.wait(60)
    finally:
        if harness.poll() is None:
            harness.kill()
            harness.wait()
        log.close()
    text = (tmp_path / "hil.log").read_text()
    assert code == 130, text[-2000:]
    assert "interrupted" in text
    assert not namespace_exists(ns_name)
    assert not link_exists(f"lph{harness.pid}h")
    assert processes_mentioning(str(tmp_path)) == []


def test_cli_refuses_bad_arguments_before_starting_anything(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "hil.hil_run", "--out", str(tmp_path), *args],
            capture_output=True,
            text=True,
            timeout=60,
        )

    bad_core = run("--cores", "999")
    assert bad_core.returncode == 2 and "not available" in bad_core.stderr
    bad_baud = run("--link", "serial", "--baud", "0", "--no-netns")
    assert bad_baud.returncode == 2 and "baud" in bad_baud.stderr
    bad_duration = run("--duration", "-1", "--no-netns")
    assert bad_duration.returncode == 2 and "duration" in bad_duration.stderr
    assert not (tmp_path / "sitl.log").exists()
    assert json.dumps(processes_mentioning(str(tmp_path))) == "[]"
