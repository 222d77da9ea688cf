"""The SITL server: the in-process ``Simulator`` paced to wall-clock time, on the wire as PX4 and an OS1.

MAVLink goes out on PX4 SITL's ports (onboard/API link bound on 14580 sending to 14540, GCS link to 14550),
LiDAR packets to UDP 7502 as an Ouster sensor sends them, and the sensor metadata JSON is written to a file
the onboard side reads (a real OS1 serves it over HTTP). Ctrl-C and SIGTERM shut it down cleanly; with
``--summary-json PATH`` it then writes the run's summary (``sim_bridge.summary.SimSummary``: timing,
collisions, the autopilot's mode changes, counters) for harnesses to read instead of its log.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

from sim_bridge.estimator import EstimatorConfig
from sim_bridge.lidar import LidarConfig, LidarUdpSender
from sim_bridge.mavlink import MavlinkAutopilot, load_signing_key
from sim_bridge.px4.modes import NAV_STATE_NAMES
from sim_bridge.server_config import SitlConfig, build_arg_parser, parse_args
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.summary import ModeChange, SimCollision, SimSummary, write_sim_summary

__all__ = ["PacingStats", "SitlConfig", "SitlServer", "build_arg_parser", "main", "run_summary"]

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


def _write_summary(path: Path, summary: SimSummary) -> bool:
    """Writes the run summary; an unwritable path is one error line (and exit status 1), not a traceback."""
    try:
        write_sim_summary(path, summary)
    except OSError as exc:
        print(f"latentpilot-sim: cannot write the summary to {path}: {exc.strerror or exc}", file=sys.stderr)
        return False
    _LOG.info("run summary written to %s", path)
    return True


def _build_simulator(run: SitlConfig) -> Simulator:
    """The simulator the run asks for, booted on the floor of its world in Hold.

    Raises:
        ValueError: a bad parameter override or world.
    """
    lidar_cfg = LidarConfig() if run.lidar else None
    sim = Simulator(
        SimConfig(
            lidar=lidar_cfg,
            emit_lidar_packets=lidar_cfg is not None,
            lidar_caster=run.lidar_caster,
            estimator=EstimatorConfig.perfect() if run.perfect_estimate else EstimatorConfig(),
            param_overrides=dict(run.param_overrides),
        )
    )
    # On the floor the vehicle rests below the spawn point, so only x, y matter (Simulator.reset).
    spawn = None if run.spawn_xy_m is None else (run.spawn_xy_m[0], run.spawn_xy_m[1], 0.0)
    sim.reset(run.world, seed=run.seed, spawn_enu_m=spawn, yaw_enu_rad=math.radians(run.yaw_deg))
    return sim


def _build_autopilot(sim: Simulator, run: SitlConfig) -> MavlinkAutopilot:
    """Opens the MAVLink links the command line asks for: UDP as PX4 SITL, or the onboard link on a serial line.

    Raises:
        ValueError: a malformed ``--onboard-serial`` or a bad signing key / stream override.
        OSError: a port cannot be bound or the serial device cannot be opened.
        ImportError: a serial link without pyserial installed.
    """
    cfg = run.mavlink
    onboard_link = None
    if run.onboard_serial is not None:
        # Imported here: pyserial is needed only for a serial link.
        from sim_bridge.mavlink.serial_link import SerialMavlinkLink, parse_serial_device

        device, baud = parse_serial_device(run.onboard_serial)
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
    if onboard_link is None and run.onboard_host:
        mavlink.onboard.default_remote = (run.onboard_host, cfg.onboard_remote_port)
    if mavlink.gcs is not None and run.gcs_host:
        mavlink.gcs.default_remote = (run.gcs_host, cfg.gcs_remote_port)
    return mavlink


def main(argv: list[str] | None = None) -> int:
    """Runs the SITL server until Ctrl-C, SIGTERM or ``--duration``; returns the exit code."""
    run, log_level = parse_args(argv)
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        sim = _build_simulator(run)
        mavlink = _build_autopilot(sim, run)
    except (ValueError, OSError, ImportError) as exc:
        print(f"latentpilot-sim: {exc}", file=sys.stderr)
        return 2
    sender = None
    if sim.lidar is not None:
        sim.lidar.write_metadata(run.metadata)
        lidar_host = run.lidar_host or run.mavlink.host
        sender = LidarUdpSender(lidar_host, run.lidar_port)
        _LOG.info(
            "LiDAR metadata written to %s; packets to %s:%d; rays cast by %s",
            run.metadata,
            lidar_host,
            run.lidar_port,
            "the analytic caster" if sim.lidar.caster_name == "analytic" else "mj_multiRay",
        )
    server = SitlServer(sim, mavlink, sender, speed=run.speed)

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        _LOG.info("signal %d: shutting down", signum)
        server.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    _LOG.info("SITL up: world=%s seed=%d speed=%.2fx", run.world, run.seed, run.speed)
    try:
        stats = server.run(run.duration_s)
    finally:
        mavlink.close()
        if sender is not None:
            sender.close()
        # In the finally: a run that ends in an exception still leaves its summary for the harness.
        summary_written = run.summary_json is None or _write_summary(
            run.summary_json, run_summary(sim, mavlink, server.stats, sender)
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
