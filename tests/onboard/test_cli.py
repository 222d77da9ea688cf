"""``latentpilot-onboard``'s command line: every spelling it has had still parses to the same settings, and
``--help`` documents every flag.

The flags that are settings are derived from their dataclasses (``configflags``); these tests pin what an
operator, the docs and the harnesses (``hil.launch``) type, so that a renamed field cannot rename a flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import pytest

from onboard import cli
from onboard.control.accel_to_attitude import AttitudeParams
from onboard.core import CoreConfig
from onboard.runtime import RuntimeConfig

REQUIRED = ["--lidar-metadata", "m.json", "--goals", "1,2,3"]

# Every flag the command had before its flags were derived, each with a value that is not its default.
EVERY_SPELLING = [
    "--lidar-metadata", "meta.json",
    "--mission", "mission.toml",
    "--autopilot", "udpout:10.0.0.2:14580",
    "--signing-key", "key.bin",
    "--lidar-host", "127.0.0.1",
    "--lidar-port", "9000",
    "--lidar-clock", "autopilot",
    "--lidar-min-column-fraction", "0.5",
    "--sensor-offset", "0.1,0.2,0.3",
    "--tsdf-threads", "3",
    "--deskew",
    "--encoder", "e.onnx",
    "--agent", "a.onnx",
    "--decoder", "d.onnx",
    "--threads", "2",
    "--map", "room.json",
    "--reach-radius", "0.5",
    "--no-land",
    "--max-goal-range", "20",
    "--startup", "operator",
    "--rate", "40",
    "--hover-thrust", "0.4",
    "--max-tilt-deg", "30",
    "--max-jerk", "12",
    "--no-collision-guard",
    "--no-progress-recovery",
    "--record", "flight.rrd",
    "--record-live", "rerun+http://127.0.0.1:9876/proxy",
    "--record-decoder", "dec.onnx",
    "--duration", "9",
    "--summary-json", "summary.json",
    "--log-level", "DEBUG",
]  # fmt: skip


def parse(argv: list[str]) -> tuple[argparse.Namespace, cli.OnboardSettings, RuntimeConfig]:
    parser = cli.build_arg_parser()
    args = parser.parse_args(argv)
    settings = cli.settings_from_args(parser, args)
    return args, settings, dataclasses.replace(RuntimeConfig(), **settings.runtime_overrides)


def test_every_spelling_parses_to_its_setting() -> None:
    args, s, rt = parse(EVERY_SPELLING)
    assert (
        s.lidar_metadata == Path("meta.json") and args.mission == Path("mission.toml") and args.goals is None
    )
    assert s.link == cli.LinkSettings("udpout:10.0.0.2:14580", Path("key.bin"))
    assert s.lidar == cli.LidarSettings("127.0.0.1", 9000, "autopilot", 0.5, (0.1, 0.2, 0.3), 3, True)
    assert s.models == cli.ModelSettings(Path("e.onnx"), Path("a.onnx"), Path("d.onnx"), 2)
    assert s.mission == cli.MissionSettings(Path("room.json"), 0.5)
    assert s.control == cli.ControlSettings(0.4, 30.0, 12.0, False, False)
    assert s.record == cli.RecordSettings(
        Path("flight.rrd"), "rerun+http://127.0.0.1:9876/proxy", Path("dec.onnx")
    )
    assert (rt.land_at_end, rt.max_goal_range_m, rt.startup) == (False, 20.0, "operator")
    assert (args.rate, args.duration, args.summary_json, args.log_level) == (
        40.0,
        9.0,
        Path("summary.json"),
        "DEBUG",
    )


def test_defaults_are_what_they_were() -> None:
    args, s, rt = parse(REQUIRED)
    assert s.link == cli.LinkSettings("udpin:0.0.0.0:14540", None)
    assert s.lidar == cli.LidarSettings("0.0.0.0", 7502, "own", 0.75, (0.0, 0.0, 0.09), 1, False)
    assert s.models.encoder.name == "encoder.onnx" and s.models.agent.name == "agent.onnx"
    assert (s.models.decoder, s.models.threads) == (None, 1)
    assert s.mission == cli.MissionSettings(None, 1.0)
    assert s.control == cli.ControlSettings(0.5, 35.0, None, True, True)
    assert s.record == cli.RecordSettings(None, None, None)
    assert s.runtime_overrides == {} and rt == RuntimeConfig()
    assert (args.rate, args.duration, args.summary_json, args.log_level) == (None, None, None, "INFO")


def test_the_core_gets_the_control_settings() -> None:
    _, s, _ = parse([*REQUIRED, "--max-tilt-deg", "30", "--no-collision-guard", "--max-jerk", "none"])
    core = cli._core_config(s.control, s.lidar, 40.0)
    assert core.attitude == AttitudeParams(hover_thrust_norm=0.5, max_tilt_rad=math.radians(30.0))
    assert core.collision_guard is None and core.progress_recovery == CoreConfig().progress_recovery
    assert core.control_dt_s == pytest.approx(1 / 40.0) and core.max_jerk_m_s3 is None
    assert core.sensor_offset_flu_m == CoreConfig().sensor_offset_flu_m


def test_the_new_positive_spellings_set_the_defaults_explicitly() -> None:
    _, s, rt = parse([*REQUIRED, "--land", "--collision-guard", "--progress-recovery", "--no-deskew"])
    assert rt.land_at_end and s.control.collision_guard and s.control.progress_recovery and not s.lidar.deskew


def test_help_documents_every_flag() -> None:
    parser = cli.build_arg_parser()
    undocumented = [
        a.option_strings
        for a in parser._actions
        if a.option_strings and a.dest != "help" and not (a.help and len(a.help) > 10)
    ]
    assert undocumented == []
    text = parser.format_help()
    for spelling in (s for s in EVERY_SPELLING if s.startswith("--")):
        assert spelling in text, spelling


def test_a_bad_flag_value_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.build_arg_parser().parse_args([*REQUIRED, "--sensor-offset", "1,2"])
    assert exc.value.code == 2
    assert "expected three finite numbers" in capsys.readouterr().err


def test_a_missing_model_refuses_to_start_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli.main([*REQUIRED, "--encoder", str(tmp_path / "missing.onnx")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("latentpilot-onboard: refusing to start:") and err.count("\n") == 1
