"""``latentpilot-onboard``: the companion-computer runtime as one command.

Takes the autopilot link, the LiDAR address and metadata, the three models and the goals; flies the
mission through PX4 Offboard and exits 0 when it ended as planned (non-zero with the reason otherwise).
Everything that can be wrong with the configuration or the models is refused here, before arming.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from dataclasses import asdict
from pathlib import Path
from types import FrameType

import numpy as np

from onboard.control.accel_to_attitude import AttitudeParams
from onboard.control.collision_guard import CollisionGuardConfig
from onboard.control.progress_recovery import ProgressRecoveryConfig
from onboard.core import ConfigurationError, CoreConfig, PilotCore
from onboard.estimation import EstimatorConfig, StateEstimator
from onboard.io.autopilot_link import AutopilotLink
from onboard.io.lidar_receiver import LidarMetadataError, LidarReceiver
from onboard.mission import (
    GoalSequencer,
    MissionError,
    check_goals_in_map,
    load_map,
    load_mission,
    parse_goals,
)
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import ModelLoadError, load_models
from onboard.recording import FlightRecorder, RecorderConfig, RecorderError
from onboard.recording.taps import static_info
from onboard.runtime import OnboardRuntime, RuntimeConfig

_MODELS_DIR = Path(__file__).parent / "models"
_LOG = logging.getLogger("latentpilot.onboard")


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(p) for p in text.split(",")]
    if len(parts) != 3 or not all(np.isfinite(parts)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers 'x,y,z', got {text!r}")
    return (parts[0], parts[1], parts[2])


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-onboard``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-onboard",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    link = p.add_argument_group("autopilot link")
    link.add_argument(
        "--autopilot",
        default="udpin:0.0.0.0:14540",
        help="pymavlink URL: PX4 SITL's API port, udpout:HOST:PORT, or a serial device /dev/ttyX,921600",
    )
    link.add_argument("--signing-key", type=Path, default=None, help="MAVLink 2 signing key file (mode 600)")
    lidar = p.add_argument_group("LiDAR")
    lidar.add_argument("--lidar-host", default="0.0.0.0", help="local address the Ouster packets arrive on")
    lidar.add_argument("--lidar-port", type=int, default=7502)
    lidar.add_argument("--lidar-metadata", type=Path, required=True, help="Ouster sensor metadata JSON")
    lidar.add_argument(
        "--lidar-clock",
        choices=("own", "autopilot"),
        default="own",
        help="'autopilot' when LiDAR timestamps are the autopilot's boot clock (SITL)",
    )
    lidar.add_argument(
        "--lidar-min-column-fraction",
        type=float,
        default=0.75,
        metavar="F",
        help="deliver a frame with lost packets when at least this fraction of its columns arrived (missing "
        "columns as no return); 1.0: complete frames only",
    )
    lidar.add_argument(
        "--sensor-offset",
        type=_triple,
        default=(0.0, 0.0, 0.09),
        metavar="X,Y,Z",
        help="LiDAR sensor-frame origin in the body FLU frame, m",
    )
    lidar.add_argument(
        "--tsdf-threads",
        type=int,
        default=1,
        help="threads of the TSDF integration (more only where cores are not shared with other work)",
    )
    lidar.add_argument(
        "--deskew",
        action="store_true",
        help="integrate each column at its own pose (motion de-skew; about twice the TSDF cost)",
    )
    models = p.add_argument_group("models")
    models.add_argument("--encoder", type=Path, default=_MODELS_DIR / "encoder.onnx")
    models.add_argument("--agent", type=Path, default=_MODELS_DIR / "agent.onnx")
    models.add_argument("--decoder", type=Path, default=None, help="optional; checked against the others")
    models.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads per model")
    mission = p.add_argument_group("mission")
    goals = mission.add_mutually_exclusive_group(required=True)
    goals.add_argument("--goals", help="goal positions, ENU metres from home: 'x,y,z;x,y,z'")
    goals.add_argument("--mission", type=Path, help="mission file (.json or .toml)")
    mission.add_argument(
        "--map",
        type=Path,
        default=None,
        help="map file (.json/.toml: bounds_enu_m, keep_out boxes); goals outside it or in an obstacle are refused",
    )
    mission.add_argument(
        "--reach-radius", type=float, default=1.0, help="a goal counts as reached within this, m"
    )
    mission.add_argument("--no-land", action="store_true", help="hold at the last goal instead of landing")
    mission.add_argument(
        "--max-goal-range",
        type=float,
        default=50.0,
        metavar="M",
        help="goals sent in flight (DO_REPOSITION, mission upload) farther than this from the vehicle are "
        "refused, m; they are also checked against the map (--map or the mission's)",
    )
    mission.add_argument(
        "--startup",
        choices=("auto", "operator"),
        default="auto",
        help="auto: arm, take off and enter Offboard; operator: wait for the operator to do so",
    )
    ctl = p.add_argument_group("control")
    ctl.add_argument(
        "--rate", type=float, default=None, help="control tick rate, Hz (default: the agent contract's)"
    )
    ctl.add_argument("--hover-thrust", type=float, default=0.5, help="MPC_THR_HOVER of the airframe")
    ctl.add_argument("--max-tilt-deg", type=float, default=35.0)
    ctl.add_argument("--max-jerk", type=float, default=None, help="ruckig jerk limit, m/s^3 (default off)")
    ctl.add_argument(
        "--no-collision-guard",
        action="store_true",
        help="fly the agent's raw acceleration, without the guard against the observed obstacles of the TSDF",
    )
    ctl.add_argument(
        "--no-progress-recovery",
        action="store_true",
        help="never take over from the agent: without this, a vehicle that stops getting closer to its goal "
        "flies straight at it (through the guard) for a few seconds",
    )
    _add_recorder_arguments(p)
    p.add_argument("--duration", type=float, default=None, help="give up after this many seconds")
    p.add_argument("--summary-json", type=Path, default=None, help="write the run summary here")
    p.add_argument("--log-level", default="INFO")
    return p


def _add_recorder_arguments(p: argparse.ArgumentParser) -> None:
    """The flight recorder's flags (``onboard.recording``)."""
    rec = p.add_argument_group("flight recorder (needs rerun-sdk: the 'record' extra)")
    rec.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="record every tick, scan and event of the flight to this rerun file (open: latentpilot-view FILE)",
    )
    rec.add_argument(
        "--record-live",
        default=None,
        metavar="URL",
        help="stream the recording to a viewer as well (the URL latentpilot-view --live prints)",
    )
    rec.add_argument(
        "--record-decoder",
        type=Path,
        default=None,
        help="decode the latents into the recording as the flight goes (in the writer's process; "
        "without it latentpilot-view decodes them afterwards)",
    )


def main(argv: list[str] | None = None) -> int:
    """Runs the onboard runtime; returns 0 on a completed mission, 1 on a failed one, 2 on a refused start."""
    args = build_arg_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        policy = load_models(args.encoder, args.agent, args.decoder, threads=args.threads)
        geometry = LidarGeometry.from_metadata_json(args.lidar_metadata)
        mission_map = None  # the flight area goals sent in flight are checked against, too
        reach_radius_m = args.reach_radius
        if args.mission is not None:
            m = load_mission(args.mission)
            goal_list = list(m.goals)
            goals = GoalSequencer.from_mission(m)
            mission_map = m.map
            reach_radius_m = m.reach_radius_m
        else:
            goal_list = parse_goals(args.goals)
            goals = GoalSequencer(goal_list, args.reach_radius, "hover" if args.no_land else "land")
        if args.map is not None:
            mission_map = load_map(args.map)
            check_goals_in_map(goal_list, mission_map)
        rate = args.rate or policy.agent_contract.control_rate_hz or 50.0
        core_cfg = CoreConfig(
            attitude=AttitudeParams(
                hover_thrust_norm=args.hover_thrust, max_tilt_rad=np.radians(args.max_tilt_deg)
            ),
            sensor_offset_flu_m=args.sensor_offset,
            max_jerk_m_s3=args.max_jerk,
            control_dt_s=1.0 / rate,
            collision_guard=None if args.no_collision_guard else CollisionGuardConfig(),
            progress_recovery=None if args.no_progress_recovery else ProgressRecoveryConfig(),
            tsdf_threads=args.tsdf_threads,
        )
        core = PilotCore(policy, geometry, core_cfg)
        core.deskew = args.deskew
        # Everything the flight will run, once, now: no JIT compile or first-run allocation in the air (and
        # before the sockets open, so that no packets pile up meanwhile).
        warm_up_s = core.warm_up()
        _LOG.info("warm-up: %.3f s (numba kernels compiled or loaded from cache, models run)", warm_up_s)
        # Before the sockets open: the writer process takes a second to start.
        recorder = _start_recorder(args, core, reach_radius_m)
        rt_cfg = RuntimeConfig(
            rate_hz=rate,
            startup=args.startup,
            land_at_end=not args.no_land,
            max_goal_range_m=args.max_goal_range,
        )
        estimator = StateEstimator(EstimatorConfig(lidar_clock=args.lidar_clock))
        link = AutopilotLink(args.autopilot, signing_key_path=args.signing_key)
        lidar = LidarReceiver(
            args.lidar_metadata,
            host=args.lidar_host,
            port=args.lidar_port,
            min_column_fraction=args.lidar_min_column_fraction,
        )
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
    runtime = OnboardRuntime(
        link, lidar, core, estimator, goals, rt_cfg, mission_map=mission_map, recorder=recorder
    )
    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        _LOG.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    _LOG.info(
        "onboard up: %d goals at %.0f Hz; models %s, %s", len(goals), rate, args.encoder.name, args.agent.name
    )
    try:
        summary = runtime.run(args.duration, stop)
    finally:
        link.close()
        lidar.close()
    text = json.dumps(asdict(summary), indent=2)
    if args.summary_json is not None:
        args.summary_json.parent.mkdir(parents=True, exist_ok=True)
        args.summary_json.write_text(text)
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
            r["path"] or args.record_live,
            r["bytes"] / 1e6,
            r["written"],
            {k: v + r["dropped_by_writer"].get(k, 0) for k, v in r["dropped"].items()},
            f"; writer error: {r['writer_error']}" if r["writer_error"] else "",
            r["path"],
        )
    return 0 if summary.ok else 1


def _start_recorder(
    args: argparse.Namespace, core: PilotCore, reach_radius_m: float
) -> FlightRecorder | None:
    """The flight recorder the flags ask for, started (its writer process up) before anything flies."""
    if args.record is None and args.record_live is None:
        return None
    config = RecorderConfig(path=args.record, live_url=args.record_live, decoder_path=args.record_decoder)
    models = {"encoder": str(args.encoder), "agent": str(args.agent)}
    recorder = FlightRecorder(config, static_info(core, reach_radius_m, models))
    recorder.start()
    _LOG.info("flight recorder up: %s", args.record or args.record_live)
    return recorder


if __name__ == "__main__":
    sys.exit(main())
