"""The launch specs' command lines, parsed by the programs' own parsers; and the layering of ``hil``."""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path
from typing import Any

import pytest

from hil.launch import ONBOARD_MODULE, SIM_MODULE, OnboardLaunch, SimLaunch
from hil.pin import main as pin_main
from onboard.cli import build_arg_parser as onboard_parser
from sim_bridge.server import build_arg_parser as sim_parser
from sim_bridge.server_config import parse_args as sim_parse_args

HIL = Path(__file__).resolve().parents[2] / "hil"


def _value(parser: argparse.ArgumentParser, args: argparse.Namespace, flag: str) -> Any:
    """What ``args`` holds for ``flag``, whatever the parser names its destination (None: nothing)."""
    # Flags derived with configflags are absent from the namespace when not given.
    return getattr(args, parser._option_string_actions[flag].dest, None)


def _check_switches(
    parser: argparse.ArgumentParser, args: argparse.Namespace, required: list[str], switches: list[str]
) -> None:
    """Each switch took effect: ``args`` holds what the switch alone gives, which is not the default."""
    default = parser.parse_args(required)
    for switch in switches:
        alone = parser.parse_args([*required, switch])
        assert (
            _value(parser, args, switch) == _value(parser, alone, switch) != _value(parser, default, switch)
        ), switch


def _program_args(argv: list[str], module: str) -> list[str]:
    """The arguments after ``python -m MODULE`` (checks that this is how the program is started)."""
    i = argv.index("-m", argv.index("--") + 1 if "--" in argv else 0)
    assert argv[i - 1] == sys.executable and argv[i + 1] == module
    return argv[i + 2 :]


def test_sim_launch_argv_parses_to_every_field() -> None:
    launch = SimLaunch(
        world="room",
        seed=1_100_000,
        spawn_xy_m=(-1.25, 2.0),
        yaw_deg=-90.0,
        params=("MIS_TAKEOFF_ALT=1.2500", "COM_OF_LOSS_T=1.0"),
        metadata=Path("/tmp/x/meta.json"),
        summary_json=Path("/tmp/x/sim.json"),
        host="10.0.0.1",
        onboard_host="10.0.0.2",
        gcs_host="127.0.0.1",
        lidar_host="10.0.0.2",
        onboard_serial="/dev/pts/3,921600",
        no_lidar=True,
        extra=("--speed", "2"),
    ).with_ports({"onboard": 1, "onboard_bind": 2, "gcs": 3, "gcs_bind": 4, "lidar": 5})
    argv = launch.argv()
    assert argv[:3] == [sys.executable, "-m", SIM_MODULE]
    p = sim_parser()
    a = p.parse_args(_program_args(argv, SIM_MODULE))
    expected = {
        "--world": "room",
        "--seed": 1_100_000,
        "--spawn": (-1.25, 2.0),
        "--yaw-deg": -90.0,
        "--param": ["MIS_TAKEOFF_ALT=1.2500", "COM_OF_LOSS_T=1.0"],
        "--metadata": Path("/tmp/x/meta.json"),
        "--host": "10.0.0.1",
        "--onboard-host": "10.0.0.2",
        "--gcs-host": "127.0.0.1",
        "--lidar-host": "10.0.0.2",
        "--onboard-port": 1,
        "--onboard-bind-port": 2,
        "--gcs-port": 3,
        "--gcs-bind-port": 4,
        "--lidar-port": 5,
        "--onboard-serial": "/dev/pts/3,921600",
        "--speed": 2.0,
    }
    for flag, value in expected.items():
        assert _value(p, a, flag) == value, flag
    _check_switches(p, a, [], ["--no-lidar"])
    assert _value(p, a, "--summary-json") == Path("/tmp/x/sim.json")
    with pytest.raises(ValueError, match="unknown simulator ports"):
        SimLaunch().with_ports({"mavlink": 1})


def test_sim_launch_defaults_leave_the_flags_to_the_program() -> None:
    # The run's config, not the namespace: a configflags flag given at its default still shows in the latter.
    assert sim_parse_args(_program_args(SimLaunch().argv(), SIM_MODULE)) == sim_parse_args([])


def test_onboard_launch_argv_parses_to_every_field() -> None:
    launch = OnboardLaunch(
        lidar_metadata=Path("/tmp/x/meta.json"),
        goals="-6,0,1.5;6,-2,2",
        autopilot="udpin:127.0.0.1:14540",
        lidar_host="127.0.0.1",
        lidar_port=7502,
        encoder=Path("e.onnx"),
        agent=Path("a.onnx"),
        decoder=Path("d.onnx"),
        map=Path("map.json"),
        reach_radius_m=1.0,
        no_land=True,
        threads=2,
        rate_hz=25.0,
        collision_guard=False,
        progress_recovery=False,
        record=Path("f.rrd"),
        summary_json=Path("s.json"),
        duration_s=42.5,
        extra=("--max-jerk", "20"),
    )
    p = onboard_parser()
    a = p.parse_args(_program_args(launch.argv(), ONBOARD_MODULE))
    expected = {
        "--autopilot": "udpin:127.0.0.1:14540",
        "--lidar-host": "127.0.0.1",
        "--lidar-port": 7502,
        "--lidar-metadata": Path("/tmp/x/meta.json"),
        "--lidar-clock": "autopilot",
        "--encoder": Path("e.onnx"),
        "--agent": Path("a.onnx"),
        "--decoder": Path("d.onnx"),
        "--goals": "-6,0,1.5;6,-2,2",
        "--map": Path("map.json"),
        "--reach-radius": 1.0,
        "--threads": 2,
        "--rate": 25.0,
        "--record": Path("f.rrd"),
        "--summary-json": Path("s.json"),
        "--duration": 42.5,
        "--max-jerk": 20.0,
    }
    for flag, value in expected.items():
        assert _value(p, a, flag) == value, flag
    required = ["--lidar-metadata", "m.json", "--goals", "1,2,3"]
    _check_switches(p, a, required, ["--no-land", "--no-collision-guard", "--no-progress-recovery"])


def test_onboard_launch_defaults_are_the_programs_but_the_autopilot_clock() -> None:
    p = onboard_parser()
    launch = OnboardLaunch(lidar_metadata=Path("m.json"), goals="3,0,1.5", lidar_clock=None)
    ours = vars(p.parse_args(_program_args(launch.argv(), ONBOARD_MODULE)))
    theirs = vars(p.parse_args(["--lidar-metadata", "m.json", "--goals", "3,0,1.5"]))
    assert ours == theirs


def test_pinning_and_launchers_wrap_the_program(monkeypatch: pytest.MonkeyPatch) -> None:
    launch = OnboardLaunch(
        lidar_metadata=Path("m.json"),
        goals="3,0,1.5",
        cores=(0,),
        nice=3,
        launcher=("ip", "netns", "exec", "n"),
    )
    argv = launch.argv()
    assert argv[:4] == ["ip", "netns", "exec", "n"]
    assert argv[4:7] == [sys.executable, "-m", "hil.pin"]
    # hil.pin's own parser takes the rest and would exec exactly the program's command line.
    execs: list[list[str]] = []
    monkeypatch.setattr("os.nice", lambda n: None)
    monkeypatch.setattr("os.sched_setaffinity", lambda pid, cores: None)
    monkeypatch.setattr("os.execvpe", lambda f, cmd, env: execs.append(list(cmd)))
    pin_main(argv[7:])
    assert execs == [[sys.executable, "-m", ONBOARD_MODULE, *launch.args()]]
    assert SimLaunch(nice=-5).argv()[:3] == [sys.executable, "-m", "hil.pin"]
    assert SimLaunch().argv()[:3] == [sys.executable, "-m", SIM_MODULE]


def test_no_hil_module_imports_training() -> None:
    # hil is the layer below training (training's wire-path evaluation uses it), so it must not import it.
    offenders = []
    for path in sorted(HIL.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            offenders += [f"{path.name}:{node.lineno} {n}" for n in names if n.split(".")[0] == "training"]
    assert offenders == []
