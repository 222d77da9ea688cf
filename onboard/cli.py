"""``latentpilot-onboard``: the companion-computer runtime as one command.

Takes the autopilot link, the LiDAR address and metadata, the three models and the goals; flies the
mission through PX4 Offboard and exits 0 when it ended as planned (non-zero with the reason otherwise).
Everything that can be wrong with the configuration or the models is refused here, before arming.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import logging
import math
import signal
import sys
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import numpy as np

from configflags import add_config_flags, config_from_args, config_overrides, flag
from onboard import deployed
from onboard.contract import CONTROL_RATE_HZ
from onboard.control.accel_to_attitude import AttitudeParams
from onboard.control.collision_guard import CollisionGuardConfig
from onboard.control.progress_recovery import ProgressRecoveryConfig
from onboard.core import ConfigurationError, CoreConfig, PilotCore
from onboard.estimation import EstimatorConfig, StateEstimator
from onboard.io.autopilot_link import AutopilotLink
from onboard.io.lidar_receiver import LidarMetadataError, LidarReceiver
from onboard.mission import (
    DEFAULT_REACH_RADIUS_M,
    GoalSequencer,
    MissionError,
    MissionMap,
    check_goals_in_map,
    load_map,
    load_mission,
    parse_goals,
)
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import ModelLoadError, load_models
from onboard.recording import FlightRecorder, RecorderConfig, RecorderError
from onboard.recording.taps import static_info
from onboard.runtime import OnboardRuntime, RunSummary, RuntimeConfig

_MODELS_DIR = Path(__file__).parent / "models"
_LOG = logging.getLogger("latentpilot.onboard")
# RuntimeConfig fields without a flag: the failsafe timing and the staleness limits are the design's
# (DESIGN.md "Safety behaviour"), not an operator's; the rate has its own flag (its default is the contract's).
_RUNTIME_FIELDS_WITHOUT_FLAG = (
    "rate_hz",
    "hover_at_end_s",
    "stale_lidar_s",
    "stale_state_s",
    "brake_before_hold_s",
    "hold_before_land_s",
    "offboard_stream_s",
    "health_rate_hz",
    "ready_timeout_s",
    "heartbeat_gap_restart_s",
)
_RUNTIME_DEFAULTS = RuntimeConfig()


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(p) for p in text.split(",")]
    if len(parts) != 3 or not all(np.isfinite(parts)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers 'x,y,z', got {text!r}")
    return (parts[0], parts[1], parts[2])


def _default_of(cls: type, parameter: str) -> Any:
    """The default of one of ``cls``'s constructor parameters: the class that takes a setting declares it."""
    return inspect.signature(cls).parameters[parameter].default


# --- the command's settings, one declaration each (the flags are derived: configflags) -------------------------


@dataclass(frozen=True)
class LinkSettings:
    """The MAVLink link to the autopilot.

    Attributes:
        autopilot: pymavlink URL: PX4 SITL's API port, udpout:HOST:PORT, or a serial device /dev/ttyX,921600.
        signing_key: MAVLink 2 signing key file (mode 600); none: unsigned.
    """

    autopilot: str = field(default="udpin:0.0.0.0:14540", metadata=flag(metavar="URL"))
    signing_key: Path | None = field(default=None, metadata=flag(metavar="FILE"))


@dataclass(frozen=True)
class LidarSettings:
    """The LiDAR stream, and how its scans are integrated (flags ``--lidar-*`` unless named).

    Attributes:
        host: local address the Ouster packets arrive on.
        port: local UDP port the Ouster packets arrive on.
        clock: 'autopilot' when LiDAR timestamps are the autopilot's boot clock (SITL); 'own' for a real
            sensor.
        min_column_fraction: deliver a frame with lost packets when at least this fraction of its columns
            arrived (missing columns as no return); 1.0: complete frames only.
        sensor_offset_flu_m: LiDAR sensor-frame origin in the body FLU frame, m.
        tsdf_threads: threads of the TSDF integration (more only where cores are not shared with other work).
        deskew: integrate each column at its own pose (motion de-skew; about twice the TSDF cost).
    """

    host: str = field(default=_default_of(LidarReceiver, "host"), metadata=flag(metavar="ADDRESS"))
    port: int = field(default=_default_of(LidarReceiver, "port"), metadata=flag(metavar="PORT"))
    clock: Literal["own", "autopilot"] = EstimatorConfig().lidar_clock
    min_column_fraction: float = field(
        default=_default_of(LidarReceiver, "min_column_fraction"), metadata=flag(metavar="F")
    )
    sensor_offset_flu_m: tuple[float, float, float] = field(
        default=CoreConfig().sensor_offset_flu_m,
        metadata=flag(name="--sensor-offset", parse=_triple, metavar="X,Y,Z"),
    )
    tsdf_threads: int = field(
        default=CoreConfig().tsdf_threads, metadata=flag(name="--tsdf-threads", metavar="N")
    )
    deskew: bool = field(default=False, metadata=flag(name="--deskew"))


@dataclass(frozen=True)
class ModelSettings:
    """The models the core runs (their contracts are checked against each other at start-up).

    Attributes:
        encoder: the encoder ONNX file (TSDF occupancy -> latent).
        agent: the agent ONNX file (latent and state -> acceleration).
        decoder: the decoder ONNX file, optional; checked against the others.
        threads: onnxruntime intra-op threads per model.
    """

    encoder: Path = field(default=_MODELS_DIR / "encoder.onnx", metadata=flag(metavar="FILE"))
    agent: Path = field(default=_MODELS_DIR / "agent.onnx", metadata=flag(metavar="FILE"))
    decoder: Path | None = field(default=None, metadata=flag(metavar="FILE"))
    threads: int = field(default=1, metadata=flag(metavar="N"))


@dataclass(frozen=True)
class MissionSettings:
    """Where the goals may be and when one counts as reached (the goals themselves: --goals or --mission).

    Attributes:
        map: map file (.json/.toml: bounds_enu_m, keep_out boxes); goals outside it or in an obstacle are
            refused.
        reach_radius_m: a goal counts as reached within this, m (a mission file states its own).
    """

    map: Path | None = field(default=None, metadata=flag(metavar="FILE"))
    reach_radius_m: float = field(
        default=DEFAULT_REACH_RADIUS_M, metadata=flag(name="--reach-radius", metavar="M")
    )


@dataclass(frozen=True)
class ControlSettings:
    """How the agent's acceleration becomes the attitude setpoint (``onboard.core.CoreConfig``).

    Attributes:
        hover_thrust: normalised thrust that hovers (MPC_THR_HOVER of the airframe), in (0, 1).
        max_tilt_deg: largest tilt of the attitude setpoint, degrees.
        max_jerk_m_s3: ruckig jerk limit of the acceleration stream, m/s^3; none: off.
        collision_guard: fly through the guard against the observed obstacles of the TSDF (--no-collision-guard:
            the agent's raw acceleration).
        progress_recovery: a vehicle that stops getting closer to its goal flies straight at it (through the
            guard) for a few seconds (--no-progress-recovery: never take over from the agent).
    """

    hover_thrust: float = field(default=AttitudeParams().hover_thrust_norm, metadata=flag(metavar="T"))
    max_tilt_deg: float = field(
        default=math.degrees(AttitudeParams().max_tilt_rad), metadata=flag(metavar="DEG")
    )
    max_jerk_m_s3: float | None = field(
        default=CoreConfig().max_jerk_m_s3, metadata=flag(name="--max-jerk", metavar="J")
    )
    collision_guard: bool = deployed.COLLISION_GUARD
    progress_recovery: bool = deployed.PROGRESS_RECOVERY


@dataclass(frozen=True)
class RecordSettings:
    """The flight recorder (``onboard.recording``; needs rerun-sdk: the 'record' extra).

    Attributes:
        path: record every tick, scan and event of the flight to this rerun file (open: latentpilot-view FILE).
        live_url: stream the recording to a viewer as well (the URL latentpilot-view --live prints).
        decoder: decode the latents into the recording as the flight goes (in the writer's process; without it
            latentpilot-view decodes them afterwards).
    """

    path: Path | None = field(default=None, metadata=flag(name="--record", metavar="FILE.rrd"))
    live_url: str | None = field(default=None, metadata=flag(name="--record-live", metavar="URL"))
    decoder: Path | None = field(default=None, metadata=flag(name="--record-decoder", metavar="FILE"))


@dataclass(frozen=True)
class OnboardSettings:
    """Everything ``latentpilot-onboard`` was told, by section (the runtime's own: ``runtime_overrides``)."""

    link: LinkSettings
    lidar: LidarSettings
    lidar_metadata: Path
    models: ModelSettings
    mission: MissionSettings
    control: ControlSettings
    record: RecordSettings
    runtime_overrides: dict[
        str, Any
    ]  # RuntimeConfig fields given as flags (validated when the config is made)


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-onboard``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-onboard",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_flags(p.add_argument_group("autopilot link"), LinkSettings, namespace="link")
    lidar = p.add_argument_group("LiDAR")
    lidar.add_argument(
        "--lidar-metadata", type=Path, required=True, metavar="FILE", help="Ouster sensor metadata JSON"
    )
    add_config_flags(lidar, LidarSettings, prefix="lidar-", namespace="lidar")
    add_config_flags(p.add_argument_group("models"), ModelSettings, namespace="models")
    mission = p.add_argument_group("mission")
    goals = mission.add_mutually_exclusive_group(required=True)
    goals.add_argument(
        "--goals", metavar="X,Y,Z;...", help="goal positions, ENU metres from home: 'x,y,z;x,y,z'"
    )
    goals.add_argument("--mission", type=Path, metavar="FILE", help="mission file (.json or .toml)")
    add_config_flags(mission, MissionSettings, namespace="mission")
    add_config_flags(mission, RuntimeConfig, exclude=_RUNTIME_FIELDS_WITHOUT_FLAG, namespace="runtime")
    ctl = p.add_argument_group("control")
    ctl.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="control tick rate, Hz (default: the agent contract's)",
    )
    add_config_flags(ctl, ControlSettings, namespace="control")
    add_config_flags(
        p.add_argument_group("flight recorder (needs rerun-sdk: the 'record' extra)"),
        RecordSettings,
        namespace="record",
    )
    run = p.add_argument_group("run")
    run.add_argument(
        "--duration", type=float, default=None, metavar="S", help="give up after this many seconds"
    )
    run.add_argument(
        "--summary-json", type=Path, default=None, metavar="FILE", help="write the run summary here"
    )
    run.add_argument(
        "--log-level", default="INFO", metavar="LEVEL", help="logging level: DEBUG, INFO, WARNING or ERROR"
    )
    return p


def settings_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> OnboardSettings:
    """The settings the parsed flags give (defaults for those not given)."""
    return OnboardSettings(
        link=config_from_args(parser, args, LinkSettings(), namespace="link"),
        lidar=config_from_args(parser, args, LidarSettings(), namespace="lidar"),
        lidar_metadata=args.lidar_metadata,
        models=config_from_args(parser, args, ModelSettings(), namespace="models"),
        mission=config_from_args(parser, args, MissionSettings(), namespace="mission"),
        control=config_from_args(parser, args, ControlSettings(), namespace="control"),
        record=config_from_args(parser, args, RecordSettings(), namespace="record"),
        runtime_overrides=config_overrides(args, namespace="runtime"),
    )


# --- start-up ----------------------------------------------------------------------------------------------


@dataclass
class _Flight:
    """What ``main`` starts: the runtime and the I/O it owns (closed when the flight ends)."""

    runtime: OnboardRuntime
    link: AutopilotLink
    lidar: LidarReceiver
    goals: GoalSequencer
    rate_hz: float


def _goals(
    args: argparse.Namespace, s: OnboardSettings, land_at_end: bool
) -> tuple[GoalSequencer, MissionMap | None, float]:
    """The goal sequencer, the map goals sent in flight are checked against, and the reach radius, m."""
    mission_map = None  # the flight area goals sent in flight are checked against, too
    reach_radius_m = s.mission.reach_radius_m
    if args.mission is not None:
        m = load_mission(args.mission)
        goal_list = list(m.goals)
        goals = GoalSequencer.from_mission(m)
        mission_map = m.map
        reach_radius_m = m.reach_radius_m
    else:
        goal_list = parse_goals(args.goals)
        goals = GoalSequencer(goal_list, s.mission.reach_radius_m, "land" if land_at_end else "hover")
    if s.mission.map is not None:
        mission_map = load_map(s.mission.map)
        check_goals_in_map(goal_list, mission_map)
    return goals, mission_map, reach_radius_m


def _core_config(c: ControlSettings, lidar: LidarSettings, rate_hz: float) -> CoreConfig:
    return CoreConfig(
        attitude=AttitudeParams(hover_thrust_norm=c.hover_thrust, max_tilt_rad=np.radians(c.max_tilt_deg)),
        sensor_offset_flu_m=lidar.sensor_offset_flu_m,
        max_jerk_m_s3=c.max_jerk_m_s3,
        control_dt_s=1.0 / rate_hz,
        collision_guard=CollisionGuardConfig() if c.collision_guard else None,
        progress_recovery=ProgressRecoveryConfig() if c.progress_recovery else None,
        tsdf_threads=lidar.tsdf_threads,
    )


def _start(args: argparse.Namespace, s: OnboardSettings) -> _Flight:
    """Loads, checks and starts everything, in the order that keeps the sockets from filling meanwhile.

    Raises:
        ModelLoadError, ConfigurationError, LidarMetadataError, MissionError, RecorderError, ValueError,
        OSError: the configuration or the models are wrong (``main`` refuses to start, one line).
    """
    policy = load_models(s.models.encoder, s.models.agent, s.models.decoder, threads=s.models.threads)
    geometry = LidarGeometry.from_metadata_json(s.lidar_metadata)
    land_at_end = bool(s.runtime_overrides.get("land_at_end", _RUNTIME_DEFAULTS.land_at_end))
    goals, mission_map, reach_radius_m = _goals(args, s, land_at_end)
    rate = args.rate or policy.agent_contract.control_rate_hz or CONTROL_RATE_HZ
    core = PilotCore(policy, geometry, _core_config(s.control, s.lidar, rate))
    core.deskew = s.lidar.deskew
    # Everything the flight will run, once, now: no JIT compile or first-run allocation in the air (and
    # before the sockets open, so that no packets pile up meanwhile).
    warm_up_s = core.warm_up()
    _LOG.info("warm-up: %.3f s (numba kernels compiled or loaded from cache, models run)", warm_up_s)
    # Before the sockets open: the writer process takes a second to start.
    recorder = _start_recorder(s, core, reach_radius_m)
    rt_cfg = dataclasses.replace(RuntimeConfig(rate_hz=rate), **s.runtime_overrides)
    estimator = StateEstimator(EstimatorConfig(lidar_clock=s.lidar.clock))
    link = AutopilotLink(s.link.autopilot, signing_key_path=s.link.signing_key)
    lidar = LidarReceiver(
        s.lidar_metadata,
        host=s.lidar.host,
        port=s.lidar.port,
        min_column_fraction=s.lidar.min_column_fraction,
    )
    runtime = OnboardRuntime(
        link, lidar, core, estimator, goals, rt_cfg, mission_map=mission_map, recorder=recorder
    )
    return _Flight(runtime, link, lidar, goals, rate)


def _start_recorder(s: OnboardSettings, core: PilotCore, reach_radius_m: float) -> FlightRecorder | None:
    """The flight recorder the flags ask for, started (its writer process up) before anything flies."""
    if s.record.path is None and s.record.live_url is None:
        return None
    config = RecorderConfig(path=s.record.path, live_url=s.record.live_url, decoder_path=s.record.decoder)
    models = {"encoder": str(s.models.encoder), "agent": str(s.models.agent)}
    recorder = FlightRecorder(config, static_info(core, reach_radius_m, models))
    recorder.start()
    _LOG.info("flight recorder up: %s", s.record.path or s.record.live_url)
    return recorder


# --- the run -----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """Runs the onboard runtime; returns 0 on a completed mission, 1 on a failed one, 2 on a refused start."""
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    settings = settings_from_args(parser, args)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        flight = _start(args, settings)
    except (
        ModelLoadError,
        ConfigurationError,
        LidarMetadataError,
        MissionError,
        RecorderError,
        ValueError,
        OSError,
    ) as exc:
        print(f"latentpilot-onboard: refusing to start: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        _LOG.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    _LOG.info(
        "onboard up: %d goals at %.0f Hz; models %s, %s",
        len(flight.goals),
        flight.rate_hz,
        settings.models.encoder.name,
        settings.models.agent.name,
    )
    try:
        summary = flight.runtime.run(args.duration, stop)
    finally:
        flight.link.close()
        flight.lidar.close()
    _report(summary, flight.link, args.summary_json, settings.record)
    return 0 if summary.ok else 1


def _report(
    summary: RunSummary, link: AutopilotLink, summary_json: Path | None, record: RecordSettings
) -> None:
    """Writes the summary JSON (when asked) and logs the outcome, the link's counters and the recording."""
    text = json.dumps(asdict(summary), indent=2)
    if summary_json is not None:
        summary_json.parent.mkdir(parents=True, exist_ok=True)
        summary_json.write_text(text)
    _LOG.info(
        "onboard down: %s (%s); goals %d/%d, ticks %d, deadline misses %d",
        summary.phase,
        summary.reason,
        summary.goals_reached,
        summary.goals_total,
        summary.ticks,
        summary.deadline_misses,
    )
    # The link's counters (signature rejections, replays, commands from unconfigured ids) for the operator.
    _LOG.info("autopilot link counters: %s", " ".join(f"{k}={v}" for k, v in asdict(link.stats).items()))
    if summary.recording:
        r = summary.recording
        _LOG.info(
            "recording: %s (%.1f MB); written %s, dropped %s%s; open it with: latentpilot-view %s",
            r["path"] or record.live_url,
            r["bytes"] / 1e6,
            r["written"],
            {k: v + r["dropped_by_writer"].get(k, 0) for k, v in r["dropped"].items()},
            f"; writer error: {r['writer_error']}" if r["writer_error"] else "",
            r["path"],
        )


if __name__ == "__main__":
    sys.exit(main())
