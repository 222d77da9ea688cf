"""The command lines of ``latentpilot-timing-check``, ``latentpilot-demo`` and ``latentpilot-fault-report``:
every spelling they had before their flags were derived from their configs still parses to the same setting,
the defaults are what they were, and ``--help`` documents every flag with its default.

The settings' flags come from ``TimingCheckConfig``, ``DemoConfig`` and ``FaultReportConfig`` (configflags);
these tests pin what the docs, ``scripts/demo.sh`` and the harnesses type, so that a renamed field cannot
rename a flag.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import TypeVar

import pytest

from configflags import config_from_args
from hil import sim_demo, timing_check
from hil.faults import runner
from hil.faults.scenarios import SCENARIOS
from hil.sim_demo import TEST_LAYOUT_SEED, DemoConfig
from hil.timing_check import TimingCheckConfig

# Every flag each command had before, each with a value that is not its default.
TIMING_SPELLINGS = [
    "--cores", "2,3",
    "--scans", "12",
    "--ticks", "50",
    "--rate", "40",
    "--seed", "7",
    "--cache", "scans.npz",
    "--json", "timing.json",
    "--record", "replay.rrd",
    "--record-alternate-s", "1",
    "--budget-p99-ms", "1000",
    "--max-deadline-misses", "50",
    "--encoder", "arch4.onnx",
    "--live",
    "--live-seconds", "60",
    "--world", "room",
    "--goals", "1,0,1.5",
    "--netns",
    "--live-record",
    "--autopilot", "udpin:127.0.0.1:14540",
    "--lidar-port", "9000",
    "--lidar-metadata", "os1_metadata.json",
    "--live-out", "flight",
]  # fmt: skip

DEMO_SPELLINGS = [
    "--world", "corridor",
    "--seed", "5",
    "--episode", "2",
    "--goals", "1,2,1.5",
    "--mission-goals", "4",
    "--skip-client-checks",
    "--short",
    "--free-ports",
    "--no-record",
    "--out", "demo",
]  # fmt: skip

FAULT_SPELLINGS = ["--only", "lidar_dropout", "mav_link_loss", "--out", "faults", "--nice", "0"]

T = TypeVar("T")


def _parse(parser: argparse.ArgumentParser, base: T, argv: list[str]) -> tuple[argparse.Namespace, T]:
    args = parser.parse_args(argv)
    return args, config_from_args(parser, args, base=base)


def test_timing_check_every_spelling_parses_to_its_setting() -> None:
    args, config = _parse(timing_check.build_arg_parser(), TimingCheckConfig(), TIMING_SPELLINGS)
    assert config == TimingCheckConfig(
        cores="2,3",
        scans=12,
        ticks=50,
        rate_hz=40.0,
        seed=7,
        cache=Path("scans.npz"),
        record=Path("replay.rrd"),
        record_alternate_s=1.0,
        budget_p99_ms=1000.0,
        max_deadline_misses=50,
        encoder=Path("arch4.onnx"),
        live=True,
        live_duration_s=60.0,
        world="room",
        goals="1,0,1.5",
        netns=True,
        live_record=True,
        autopilot="udpin:127.0.0.1:14540",
        lidar_port=9000,
        lidar_metadata=Path("os1_metadata.json"),
        live_out=Path("flight"),
    )
    assert args.json == Path("timing.json") and args.arch4 is False
    # The new names set the same fields as the old spellings they replace.
    _, renamed = _parse(
        timing_check.build_arg_parser(), TimingCheckConfig(), ["--rate-hz", "40", "--live-duration-s", "60"]
    )
    assert (renamed.rate_hz, renamed.live_duration_s) == (40.0, 60.0)


def test_timing_check_defaults_are_what_they_were() -> None:
    args, config = _parse(timing_check.build_arg_parser(), TimingCheckConfig(), [])
    assert config == TimingCheckConfig(
        cores="0,1",
        scans=1000,
        ticks=10000,
        rate_hz=50.0,
        seed=1_100_000,
        cache=Path("out/bench/recorded_scans.npz"),
        record=None,
        record_alternate_s=None,
        budget_p99_ms=8.0,
        max_deadline_misses=0,
        encoder=None,
        live=False,
        live_duration_s=30.0,
        world="empty",
        goals="3,0,1.5;0,0,1.5",
        netns=False,
        live_record=False,
        autopilot=None,
        lidar_port=7502,
        lidar_metadata=None,
        live_out=Path("out/bench/timing_live"),
    )
    assert args.json is None and args.arch4 is False


def test_timing_check_refuses_bad_settings_before_it_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert timing_check.main(["--arch4"]) == 2
    assert "--encoder" in capsys.readouterr().err
    assert timing_check.main(["--cores", "100000"]) == 2
    assert "100000" in capsys.readouterr().err
    core = str(max(os.sched_getaffinity(0)))
    assert timing_check.main(["--live", "--live-seconds", "0", "--cores", core]) == 2
    assert "must be positive" in capsys.readouterr().err


def test_demo_every_spelling_parses_to_its_setting() -> None:
    _, config = _parse(sim_demo.build_arg_parser(), DemoConfig(), DEMO_SPELLINGS)
    assert config == DemoConfig(
        world="corridor",
        seed=5,
        episode=2,
        goals="1,2,1.5",
        mission_goals=4,
        skip_client_checks=True,
        short=True,
        free_ports=True,
        record=False,
        out=Path("demo"),
    )
    assert sim_demo.demo_mission(config) == ("1,2,1.5", None)


def test_demo_defaults_are_what_they_were(capsys: pytest.CaptureFixture[str]) -> None:
    _, config = _parse(sim_demo.build_arg_parser(), DemoConfig(), [])
    assert config == DemoConfig(None, None, 0, None, 3, False, False, False, True, Path("out/demo"))
    # A test-split room layout, its first test episode and two more legs...
    assert (config.world_kind, config.world_seed) == ("room", TEST_LAYOUT_SEED)
    goals, spawn_xy = sim_demo.demo_mission(config)
    spawn, legs = sim_demo.evaluation_test_mission("room", TEST_LAYOUT_SEED, 0, 3)
    assert goals == ";".join(",".join(f"{v:.3f}" for v in g) for g in legs)
    assert spawn_xy == (float(spawn[0]), float(spawn[1]))
    assert f"room layout {TEST_LAYOUT_SEED} (test split), test episode 0" in capsys.readouterr().out
    # ...the empty room with --short and one goal 3 m away, three fixed goals on the other worlds.
    short = DemoConfig(short=True)
    assert (short.world_kind, short.world_seed) == ("empty", 0)
    assert sim_demo.demo_mission(short) == ("3,0,1.5", None)
    assert sim_demo.demo_mission(DemoConfig(world="empty")) == ("6,0,1.5;6,6,2.0;0,4,1.5", None)
    assert DemoConfig(world="corridor").world_seed == TEST_LAYOUT_SEED
    assert DemoConfig(world="pillar").world_seed == 0
    # The new positive spelling sets the default explicitly.
    assert _parse(sim_demo.build_arg_parser(), DemoConfig(), ["--record"])[1] == DemoConfig(record=True)


def test_the_demo_seed_help_names_the_test_layout() -> None:
    assert str(TEST_LAYOUT_SEED) in sim_demo.build_arg_parser().format_help()


def test_fault_report_every_spelling_parses_to_its_setting() -> None:
    args, config = _parse(runner.build_arg_parser(), runner.FaultReportConfig(), FAULT_SPELLINGS)
    assert config == runner.FaultReportConfig(
        only=("lidar_dropout", "mav_link_loss"), out=Path("faults"), nice=0, budget_s=None
    )
    assert args.list is False
    args, config = _parse(runner.build_arg_parser(), runner.FaultReportConfig(), ["--list"])
    assert args.list is True and config == runner.FaultReportConfig()
    assert runner.FaultReportConfig() == runner.FaultReportConfig(None, Path("out/faults"), -5, None)
    _, budget = _parse(runner.build_arg_parser(), runner.FaultReportConfig(), ["--budget-s", "600"])
    assert budget == runner.FaultReportConfig(budget_s=600.0)


def test_fault_report_lists_and_refuses_unknown_scenarios(capsys: pytest.CaptureFixture[str]) -> None:
    assert runner.main(["--list"]) == 0
    listed = capsys.readouterr().out
    assert all(sc.name in listed for sc in SCENARIOS)
    assert runner.main(["--only", "lidar_dropout", "no_such_fault"]) == 2
    assert "unknown scenario(s) ['no_such_fault']" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("parser", "spellings", "plain"),
    [
        (timing_check.build_arg_parser(), TIMING_SPELLINGS, {"--json", "--arch4"}),
        (sim_demo.build_arg_parser(), DEMO_SPELLINGS, set()),
        (runner.build_arg_parser(), FAULT_SPELLINGS, {"--list"}),
    ],
    ids=["timing-check", "demo", "fault-report"],
)
def test_help_documents_every_flag_with_its_default(
    parser: argparse.ArgumentParser, spellings: list[str], plain: set[str]
) -> None:
    for action in parser._actions:
        if not action.option_strings or action.dest == "help":
            continue
        assert action.help and len(action.help) > 10, action.option_strings
        if not plain & set(action.option_strings):
            assert "(default: " in action.help, action.option_strings
    text = parser.format_help()
    for spelling in (s for s in spellings if s.startswith("--")):
        assert spelling in text, spelling
