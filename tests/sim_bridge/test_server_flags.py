"""``latentpilot-sim``'s command line: flags derived from SitlConfig and MavlinkConfig, every old spelling kept."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.mavlink.config import MavlinkConfig
from sim_bridge.server import build_arg_parser
from sim_bridge.server_config import SitlConfig, parse_args


def test_no_flags_is_the_px4_sitl_default() -> None:
    run, log_level = parse_args([])
    assert run == SitlConfig() and run.mavlink == MavlinkConfig() and log_level == "INFO"


def test_every_flag_spelling_the_docs_and_harnesses_use_sets_its_setting(tmp_path: Path) -> None:
    # The spellings README.md, docs/, hil/ and training/ pass (hil.launch.SimLaunch builds them).
    run, log_level = parse_args(
        [
            "--world", "room", "--seed", "7", "--spawn=-1.5,2.25", "--yaw-deg", "90", "--speed", "2",
            "--duration", "12.5", "--host", "10.0.0.1", "--onboard-host", "10.0.0.2", "--gcs-host", "10.0.0.3",
            "--lidar-host", "10.0.0.4", "--onboard-serial", "/dev/pts/3,921600", "--onboard-bind-port", "1",
            "--onboard-port", "2", "--gcs-bind-port", "3", "--gcs-port", "4", "--lidar-port", "5",
            "--no-lidar", "--lidar-caster", "mujoco", "--metadata", str(tmp_path / "m.json"),
            "--onboard-signing-key", str(tmp_path / "k1"), "--gcs-signing-key", str(tmp_path / "k2"),
            "--perfect-estimate", "--param", "COM_OF_LOSS_T=1.0", "--param", "MIS_TAKEOFF_ALT=1.25",
            "--summary-json", str(tmp_path / "s.json"), "--log-level", "debug",
        ]
    )  # fmt: skip
    assert (run.world, run.seed, run.spawn_xy_m, run.yaw_deg) == ("room", 7, (-1.5, 2.25), 90.0)
    assert (run.speed, run.duration_s) == (2.0, 12.5)
    assert (run.onboard_host, run.gcs_host, run.lidar_host) == ("10.0.0.2", "10.0.0.3", "10.0.0.4")
    assert run.onboard_serial == "/dev/pts/3,921600"
    assert run.lidar is False and run.lidar_port == 5 and run.lidar_caster == "mujoco"
    assert run.metadata == tmp_path / "m.json" and run.summary_json == tmp_path / "s.json"
    assert run.perfect_estimate is True
    assert dict(run.param_overrides) == {"COM_OF_LOSS_T": 1.0, "MIS_TAKEOFF_ALT": 1.25}
    m = run.mavlink
    assert m.host == "10.0.0.1"
    assert (m.onboard_bind_port, m.onboard_remote_port, m.gcs_bind_port, m.gcs_remote_port) == (1, 2, 3, 4)
    assert m.onboard_signing_key_path == tmp_path / "k1" and m.gcs_signing_key_path == tmp_path / "k2"
    # What the command line does not name stays at PX4 SITL's values.
    assert (m.sysid, m.compid, m.gcs_enabled) == (1, 1, True)
    assert log_level == "debug"


def test_help_documents_every_flag() -> None:
    text = build_arg_parser().format_help()
    for spelling in (
        "--world", "--seed", "--spawn", "--yaw-deg", "--speed", "--duration", "--host", "--onboard-host",
        "--gcs-host", "--lidar-host", "--onboard-serial", "--onboard-bind-port", "--onboard-port",
        "--gcs-bind-port", "--gcs-port", "--lidar-port", "--no-lidar", "--lidar-caster", "--metadata",
        "--onboard-signing-key", "--gcs-signing-key", "--perfect-estimate", "--param", "--summary-json",
        "--log-level",
    ):  # fmt: skip
        assert spelling in text, spelling
    assert "room" in text  # the world kinds are listed


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--speed", "0"], "speed must be a positive number"),
        (["--world", "moon"], "invalid choice"),
        (["--spawn", "1,2,3"], "expected 'x,y'"),
        (["--onboard-port", "x"], "invalid"),
    ],
)
def test_a_bad_flag_is_one_error_line_and_status_2(argv: list[str], message: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sim_bridge.server", *argv], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2
    assert message in done.stderr and "Traceback" not in done.stderr


def test_a_bad_param_override_is_one_line() -> None:
    with pytest.raises(SystemExit, match="--param expects NAME=VALUE"):
        parse_args(["--param", "COM_OF_LOSS_T"])


def test_the_benchmark_keeps_its_flags() -> None:
    from sim_bridge.benchmark import BenchConfig
    from sim_bridge.benchmark import parse_args as bench_args

    assert bench_args([]) == BenchConfig()
    cfg = bench_args(
        ["--world", "pillar", "--seed", "3", "--sim-seconds", "5", "--repeats", "2", "--cpu", "-1"]
    )
    assert cfg == BenchConfig(world="pillar", seed=3, sim_seconds=5.0, repeats=2, cpu=-1)
    with pytest.raises(SystemExit):
        bench_args(["--repeats", "0"])
