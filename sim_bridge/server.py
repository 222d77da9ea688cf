"""The SITL server: the in-process ``Simulator`` paced to wall-clock time, on the wire as PX4 and an OS1.

MAVLink goes out on PX4 SITL's ports (onboard/API link bound on 14580 sending to 14540, GCS link to 14550),
LiDAR packets to UDP 7502 as an Ouster sensor sends them, and the sensor metadata JSON is written to a file
the onboard side reads (a real OS1 serves it over HTTP). Ctrl-C and SIGTERM shut it down cleanly; with
``--summary-json PATH`` it then writes the run's summary (``sim_bridge.summary.SimSummary``: timing,
collisions, the autopilot's mode changes, counters) for harnesses to read instead of its log.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

from sim_bridge.estimator import EstimatorConfig
from sim_bridge.lidar import CASTERS, LidarConfig, LidarUdpSender
from sim_bridge.mavlink import MavlinkAutopilot, MavlinkConfig, load_signing_key
from sim_bridge.px4.modes import NAV_STATE_NAMES
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.summary import ModeChange, SimCollision, SimSummary, write_sim_summary
from sim_bridge.worlds import WORLD_KINDS

_LOG = logging.getLogger("latentpilot.sim")


@dataclass(slots=True)
class PacingStats:
    """How well the server kept up with wall-clock time."""

    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    max_lag_s: float = 0.0
    lag_events: int = 0
    lidar_packets_sent: int = 0
    extra: dict[str, int] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        """Returns sim seconds per wall second achieved."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else 0.0


class SitlServer:
    """Steps a Simulator at ``speed`` x real time and services MAVLink and the LiDAR stream."""

    def __init__(
        self,
        sim: Simulator,
        mavlink: MavlinkAutopilot,
        lidar_sender: LidarUdpSender | None,
        speed: float = 1.0,
        mavlink_period_s: float = 0.002,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.sim = sim
        self.mavlink = mavlink
        self.lidar_sender = lidar_sender
        self.speed = speed
        self._mavlink_steps = max(1, round(mavlink_period_s / sim.config.physics_dt_s))
        self._running = False
        self.stats = PacingStats()
        if lidar_sender is not None:
            sim.on_lidar_packets = self._send_lidar

    def _send_lidar(self, packets: list[bytes]) -> None:
        assert self.lidar_sender is not None
        for p in packets:
            self.lidar_sender.send(p)
        self.stats.lidar_packets_sent += len(packets)

    def stop(self) -> None:
        """Asks the loop to finish after the current step (safe from a signal handler)."""
        self._running = False

    def run(self, duration_s: float | None = None) -> PacingStats:
        """Runs until ``stop()`` or until ``duration_s`` of sim time has passed.

        Falling behind wall-clock (a slow or loaded CPU) is measured, never hidden: the lag is reported and
        the loop catches up without skipping physics steps.
        """
        self._running = True
        # The first steps load the compiled kernels and cast the first LiDAR packet; take that hit before
        # the clock starts so clients never see a stalled autopilot right after boot.
        self.sim.step()
        wall0 = time.monotonic()
        sim0 = self.sim.time_s
        steps = 0
        try:
            self.mavlink.service()
            while self._running:
                sim_elapsed = self.sim.time_s - sim0
                if duration_s is not None and sim_elapsed >= duration_s:
                    break
                wall_target = wall0 + sim_elapsed / self.speed
                now = time.monotonic()
                if now < wall_target:
                    # Sleep in small slices so MAVLink latency stays around a millisecond.
                    time.sleep(min(wall_target - now, 0.002))
                    self.mavlink.service()
                    continue
                lag = now - wall_target
                if lag > 0.05:
                    self.stats.lag_events += 1
                self.stats.max_lag_s = max(self.stats.max_lag_s, lag)
                self.sim.step()
                steps += 1
                if steps % self._mavlink_steps == 0:
                    self.mavlink.service()
        finally:
            # Also when a step raises: the summary then reports the time flown up to the failure.
            self.stats.sim_time_s = self.sim.time_s - sim0
            self.stats.wall_time_s = time.monotonic() - wall0
        return self.stats


def run_summary(
    sim: Simulator, mavlink: MavlinkAutopilot, stats: PacingStats, lidar_sender: LidarUdpSender | None
) -> SimSummary:
    """Returns what the "SITL down" and "collision at" log lines say, and the mode changes and counters.

    ``counters`` holds the MAVLink counters under the names the "MAVLink counters:" log line uses, plus
    ``lag_events`` (steps more than 50 ms behind the wall clock), ``lidar_send_errors`` and
    ``mode_changes_dropped`` (mode changes beyond the commander's history).
    """
    cmdr = sim.commander
    counters = dict(sorted(mavlink.counters.items()))
    counters["lag_events"] = stats.lag_events
    counters["lidar_send_errors"] = 0 if lidar_sender is None else lidar_sender.errors
    counters["mode_changes_dropped"] = cmdr.mode_changes_dropped
    collisions = tuple(
        SimCollision(
            t_s=float(c.time_s),
            geom=c.geom_name,
            pos_enu_m=(float(c.position_enu_m[0]), float(c.position_enu_m[1]), float(c.position_enu_m[2])),
            speed_m_s=float(c.speed_m_s),
        )
        for c in sim.collisions
    )
    return SimSummary(
        sim_time_s=stats.sim_time_s,
        wall_s=stats.wall_time_s,
        real_time_factor=stats.realtime_factor,
        max_lag_s=stats.max_lag_s,
        lidar_packets=stats.lidar_packets_sent,
        collision_count=len(collisions),
        collisions=collisions,
        modes=tuple(ModeChange(t_s=t, mode=NAV_STATE_NAMES[nav]) for t, nav in cmdr.mode_changes),
        counters=counters,
    )


def _parse_params(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--param expects NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise SystemExit(f"--param {name}: {value!r} is not a number") from None
    return out


def _xy(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        x, y = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'x,y' in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return x, y


def _write_summary(path: Path, summary: SimSummary) -> bool:
    """Writes the run summary; an unwritable path is one error line (and exit status 1), not a traceback."""
    try:
        write_sim_summary(path, summary)
    except OSError as exc:
        print(f"latentpilot-sim: cannot write the summary to {path}: {exc.strerror or exc}", file=sys.stderr)
        return False
    _LOG.info("run summary written to %s", path)
    return True


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-sim``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-sim",
        description=(
            "MuJoCo quadrotor SITL that PX4 clients can fly. Takes a world and a seed; emits PX4-style MAVLink "
            "(onboard link bound on UDP 14580 sending to 14540, GCS link to 14550) and Ouster OS1-64 LEGACY "
            "LiDAR packets (UDP 7502), and writes the sensor metadata JSON."
        ),
    )
    p.add_argument(
        "--world", default="empty", choices=sorted(WORLD_KINDS), help="world kind (default: empty)"
    )
    p.add_argument("--seed", type=int, default=0, help="world and noise seed (default: 0)")
    p.add_argument(
        "--spawn",
        type=_xy,
        default=None,
        metavar="X,Y",
        help="home: where the vehicle boots on the floor, ENU m (default: the world's spawn; --spawn=-1,2 for a negative x)",
    )
    p.add_argument("--yaw-deg", type=float, default=0.0, help="initial heading, deg from east, CCW")
    p.add_argument("--speed", type=float, default=1.0, help="sim seconds per wall second (default: 1.0)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many sim seconds")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the MAVLink links bind to, and where MAVLink and LiDAR traffic goes unless overridden",
    )
    p.add_argument(
        "--onboard-host",
        default=None,
        help="where the onboard link speaks first, the companion computer (PX4 'mavlink start -t'; default --host)",
    )
    p.add_argument("--gcs-host", default=None, help="where the GCS link speaks first (default --host)")
    p.add_argument(
        "--lidar-host", default=None, help="LiDAR destination, the OS1's udp_dest (default --host)"
    )
    p.add_argument(
        "--onboard-serial",
        default=None,
        metavar="DEVICE[,BAUD]",
        help="run the onboard link on a serial line instead of UDP, as PX4 on TELEM2 (baud default 921600)",
    )
    p.add_argument("--onboard-bind-port", type=int, default=14580)
    p.add_argument("--onboard-port", type=int, default=14540, help="onboard/API link remote port")
    p.add_argument("--gcs-bind-port", type=int, default=18570)
    p.add_argument("--gcs-port", type=int, default=14550, help="GCS link remote port")
    p.add_argument("--lidar-port", type=int, default=7502, help="LiDAR UDP destination port")
    p.add_argument("--no-lidar", action="store_true", help="run without the LiDAR")
    p.add_argument(
        "--lidar-caster",
        choices=CASTERS,
        default="auto",
        help="LiDAR ray caster: analytic (closed forms for the worlds' primitives), mujoco (mj_multiRay, the "
        "reference), auto (analytic where the world allows it; default)",
    )
    p.add_argument(
        "--metadata",
        type=Path,
        default=Path("out/os1_metadata.json"),
        help="where to write the Ouster sensor metadata JSON",
    )
    p.add_argument(
        "--onboard-signing-key",
        type=Path,
        default=None,
        help="32-byte MAVLink 2 signing key file for the onboard link (default: signing off)",
    )
    p.add_argument("--gcs-signing-key", type=Path, default=None, help="signing key file for the GCS link")
    p.add_argument(
        "--perfect-estimate", action="store_true", help="report ground truth (no noise, no latency)"
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="PX4 parameter override at boot, repeatable (e.g. COM_OF_LOSS_T=1.0)",
    )
    p.add_argument(
        "--summary-json",
        type=Path,
        default=None,
        help="write the run summary (collisions, modes, counters) here at shutdown, also on SIGTERM/SIGINT",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def _build_autopilot(sim: Simulator, cfg: MavlinkConfig, args: argparse.Namespace) -> MavlinkAutopilot:
    """Opens the MAVLink links the command line asks for: UDP as PX4 SITL, or the onboard link on a serial line.

    Raises:
        ValueError: a malformed ``--onboard-serial`` or a bad signing key / stream override.
        OSError: a port cannot be bound or the serial device cannot be opened.
        ImportError: a serial link without pyserial installed.
    """
    onboard_link = None
    if args.onboard_serial is not None:
        # Imported here: pyserial is needed only for a serial link.
        from sim_bridge.mavlink.serial_link import SerialMavlinkLink, parse_serial_device

        device, baud = parse_serial_device(args.onboard_serial)
        key = load_signing_key(cfg.onboard_signing_key_path) if cfg.onboard_signing_key_path else None
        onboard_link = SerialMavlinkLink("onboard", device, baud, cfg.sysid, cfg.compid, key, link_id=0)
        _LOG.info("onboard link on serial %s at %d baud", device, baud)
    try:
        mavlink = MavlinkAutopilot(sim, cfg, onboard_link=onboard_link)
    except BaseException:
        if onboard_link is not None:
            onboard_link.close()
        raise
    # Where each UDP link speaks first until a peer talks (PX4's -t partner address), when not --host.
    if onboard_link is None and args.onboard_host:
        mavlink.onboard.default_remote = (args.onboard_host, cfg.onboard_remote_port)
    if mavlink.gcs is not None and args.gcs_host:
        mavlink.gcs.default_remote = (args.gcs_host, cfg.gcs_remote_port)
    return mavlink


def main(argv: list[str] | None = None) -> int:
    """Runs the SITL server until Ctrl-C, SIGTERM or ``--duration``; returns the exit code."""
    args = build_arg_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        lidar_cfg = None if args.no_lidar else LidarConfig()
        sim_cfg = SimConfig(
            lidar=lidar_cfg,
            emit_lidar_packets=lidar_cfg is not None,
            lidar_caster=args.lidar_caster,
            estimator=EstimatorConfig.perfect() if args.perfect_estimate else EstimatorConfig(),
            param_overrides=_parse_params(args.param),
        )
        sim = Simulator(sim_cfg)
        # On the floor the vehicle rests below the spawn point, so only x, y matter (Simulator.reset).
        spawn = None if args.spawn is None else (args.spawn[0], args.spawn[1], 0.0)
        sim.reset(args.world, seed=args.seed, spawn_enu_m=spawn, yaw_enu_rad=math.radians(args.yaw_deg))
        mav_cfg = MavlinkConfig(
            host=args.host,
            onboard_bind_port=args.onboard_bind_port,
            onboard_remote_port=args.onboard_port,
            gcs_bind_port=args.gcs_bind_port,
            gcs_remote_port=args.gcs_port,
            onboard_signing_key_path=args.onboard_signing_key,
            gcs_signing_key_path=args.gcs_signing_key,
        )
        mavlink = _build_autopilot(sim, mav_cfg, args)
    except (ValueError, OSError, ImportError) as exc:
        print(f"latentpilot-sim: {exc}", file=sys.stderr)
        return 2
    sender = None
    if sim.lidar is not None:
        sim.lidar.write_metadata(args.metadata)
        lidar_host = args.lidar_host or args.host
        sender = LidarUdpSender(lidar_host, args.lidar_port)
        _LOG.info(
            "LiDAR metadata written to %s; packets to %s:%d; rays cast by %s",
            args.metadata,
            lidar_host,
            args.lidar_port,
            "the analytic caster" if sim.lidar.caster_name == "analytic" else "mj_multiRay",
        )
    server = SitlServer(sim, mavlink, sender, speed=args.speed)

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        _LOG.info("signal %d: shutting down", signum)
        server.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    _LOG.info("SITL up: world=%s seed=%d speed=%.2fx", args.world, args.seed, args.speed)
    try:
        stats = server.run(args.duration)
    finally:
        mavlink.close()
        if sender is not None:
            sender.close()
        # In the finally: a run that ends in an exception still leaves its summary for the harness.
        summary_written = args.summary_json is None or _write_summary(
            args.summary_json, run_summary(sim, mavlink, server.stats, sender)
        )
    _LOG.info(
        "SITL down: %.1f s sim in %.1f s wall (%.2fx), max lag %.3f s, %d LiDAR packets, collisions: %d",
        stats.sim_time_s,
        stats.wall_time_s,
        stats.realtime_factor,
        stats.max_lag_s,
        stats.lidar_packets_sent,
        len(sim.collisions),
    )
    _LOG.info("MAVLink counters: %s", " ".join(f"{k}={v}" for k, v in sorted(mavlink.counters.items())))
    for c in sim.collisions:
        _LOG.warning(
            "collision at t=%.2f s with %s at %s, %.2f m/s",
            c.time_s,
            c.geom_name,
            c.position_enu_m,
            c.speed_m_s,
        )
    return 0 if summary_written else 1


if __name__ == "__main__":
    sys.exit(main())
