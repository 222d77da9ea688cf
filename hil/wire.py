"""Episodes over the full SITL wire path: ``latentpilot-sim`` and ``latentpilot-onboard`` as separate processes.

The in-process harness flies the onboard core inside the training process; this module flies the *same*
episode (layout kind + seed, spawn, goal) the way the vehicle does: the SITL server boots disarmed on the
floor at the episode's spawn, the onboard runtime arms, takes off to the spawn altitude (PX4 Takeoff,
``MIS_TAKEOFF_ALT``), enters Offboard and flies to the goal over MAVLink, fed by the Ouster LiDAR packets.
A ground-station listener on the GCS link records what an operator sees: the autopilot's estimated
position (``LOCAL_POSITION_NED``, 50 Hz with PX4 SITL's extras) and the onboard computer's STATUSTEXT.

The episode clock starts when the onboard runtime reports the mission phase (Offboard accepted), in sim
time (``time_boot_ms`` of the telemetry), so it compares with the in-process episode, which starts hovering
at the spawn. The outcome uses the in-process classes and rules:

* ``goal``: the estimated position within ``goal_radius_m`` of the goal;
* ``timeout``: 3 s per metre of spawn-goal distance (or ``max_time_s``) of sim time after the mission start;
* ``collision``: the SITL's summary (``latentpilot-sim --summary-json``) lists a collision, with its sim
  time, before the goal or the timeout. It is *unattributed*: the thesis 4.5.4 encoder-vs-agent rule needs the occupancy neighbourhood
  the encoder saw and the latents of the last 5 scans, which stay inside the onboard process (the summary
  has timings and counters only, and the latent on the GCS link has no grid to compare it with).
* ``wire_error``: the stack itself failed (a process refused to start or died, the mission never started,
  the onboard runtime stopped mid-mission without a collision, or sim time stalled). Never silently merged
  into the other classes.

The wire path is paced to wall-clock time, so a loaded machine changes it (the SITL's real-time factor and
maximum lag are recorded with the onboard runtime's tick statistics); and its noise seed is the layout seed
(the server has one ``--seed``), not the in-process episode's ``sim_seed``. Paths therefore agree in shape,
not bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from hil.launch import OnboardLaunch, SimLaunch, sim_summary_or_none
from hil.procs import free_udp_ports, stop_process
from hil.px4_client import px4_mode_name
from hil.wire_compare import (
    PathComparison,
    compare,
    hausdorff_m,
    max_time_aligned_distance_m,
    path_length_m,
    wire_markdown,
)
from onboard import deployed
from onboard.frames import ned_to_enu
from sim_bridge.airframe import AirframeConfig
from sim_bridge.summary import SimSummary

__all__ = [
    "WIRE_OUTCOMES",
    "PathComparison",
    "WireConfig",
    "WireEpisode",
    "compare",
    "fly_wire_episode",
    "hausdorff_m",
    "max_time_aligned_distance_m",
    "path_length_m",
    "sitl_collisions",
    "sitl_stats",
    "wire_markdown",
]

FloatArray = npt.NDArray[np.float64]

WIRE_OUTCOMES: tuple[str, ...] = ("goal", "collision", "timeout", "wire_error")
"""Outcome classes of a wire episode ("collision" is unattributed; "wire_error" is the stack failing)."""
_ONBOARD_COMPID = 191
_AUTOPILOT_COMPID = 1


@dataclass(frozen=True)
class WireConfig:
    """How a wire episode is flown and judged.

    Attributes:
        goal_radius_m: goal reached within this distance (thesis 4.5.4: 1 m; also the onboard reach radius).
        timeout_s_per_m: sim time allowed per metre of spawn-goal distance after the mission start.
        max_time_s: optional cap on that time (as the in-process ``RolloutConfig.max_time_s``).
        startup_timeout_s: wall time allowed from launching the processes to the mission start (imports,
            kernels from the numba cache, the first LiDAR frames, arming, the takeoff, the Offboard switch).
        stall_factor: the mission may take this many times its sim-time limit in wall time (plus 10 s)
            before the episode is called stalled: a SITL far below real time is a wire error, not a timeout.
        control_rate_hz: onboard tick rate (None: the agent contract's).
        collision_guard: the onboard runtime's collision guard on (its default) or off.
        progress_recovery: the onboard runtime's stuck recovery on (its default) or off.
        threads: onnxruntime intra-op threads per model in the onboard runtime.
        host: loopback address of every link.
        ports: (onboard, onboard_bind, gcs, gcs_bind, lidar) UDP ports; None picks free ones per episode.
        hover_at_end_wait_s: wall time the onboard runtime gets to finish its end-of-mission hover and Hold
            after the goal before it is stopped (its summary then says "mission complete, holding").
        nice: niceness increment of both processes (negative: higher priority, needs root). Both must keep
            real time; on a shared, loaded machine ``-5`` keeps batch jobs from starving them
            (``hil.pin``'s use case).
        max_lag_s: a wire episode whose SITL fell further behind real time than this, or ran below
            ``min_realtime_factor``, or whose onboard runtime braked on a stale-input fault, is flagged
            ``degraded``: it tells about the machine, not about the policy.
        min_realtime_factor: see ``max_lag_s``.
        start_retries: how many times an episode whose mission never started (a ``wire_error`` before
            Offboard: on a loaded machine the SITL can fall so far behind real time that the onboard runtime
            never sees a fresh state) is flown again from scratch. Nothing that happened after the mission
            start is ever retried.
    """

    goal_radius_m: float = 1.0
    timeout_s_per_m: float = 3.0
    max_time_s: float | None = None
    startup_timeout_s: float = 90.0
    stall_factor: float = 3.0
    control_rate_hz: float | None = None
    collision_guard: bool = deployed.COLLISION_GUARD
    progress_recovery: bool = deployed.PROGRESS_RECOVERY
    threads: int = 1
    host: str = "127.0.0.1"
    ports: tuple[int, int, int, int, int] | None = None
    hover_at_end_wait_s: float = 15.0
    start_retries: int = 1
    nice: int = 0
    max_lag_s: float = 0.3
    min_realtime_factor: float = 0.95

    def __post_init__(self) -> None:
        """Validates the limits."""
        for name in ("goal_radius_m", "timeout_s_per_m", "startup_timeout_s", "stall_factor"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.max_time_s is not None and not self.max_time_s > 0.0:
            raise ValueError(f"max_time_s must be positive, got {self.max_time_s}")
        if self.start_retries < 0:
            raise ValueError(f"start_retries must be >= 0, got {self.start_retries}")


@dataclass
class WireEpisode:
    """One episode flown over the wire.

    Attributes:
        outcome: one of ``WIRE_OUTCOMES``.
        reason: why it ended (the rule that fired, or what failed).
        time_s: sim time from the mission start to the outcome.
        timeout_s: the episode's limit.
        distance_m: spawn-goal distance.
        final_goal_distance_m: distance from the last recorded position to the goal.
        collision_geoms: geoms the SITL logged a collision with, up to the outcome.
        takeoff_s: sim time from the SITL's boot to the mission start (arming, takeoff, Offboard).
        mission_start_offset_m: distance from the spawn to where the mission started (takeoff drift).
        times_s: (T,) sim time since the mission start of each recorded position.
        positions_enu_m: (T, 3) the autopilot's estimated positions from the mission start to the outcome.
        wall_s: wall time of the whole episode (start-up and shutdown included).
        onboard: the onboard runtime's summary (reason, ticks, deadline misses, timings in ms ...).
        sitl: the SITL's pacing figures (real-time factor, max lag) and its collision count.
        exit_codes: exit codes of the "sitl" and "onboard" processes (every process is reaped).
        log_dir: where the processes' logs and their summaries are (of the last attempt).
        attempts: how many times the episode was started (see ``WireConfig.start_retries``).
        degraded: why the wire run cannot stand for the deployed path ("" when it can): the SITL lagged
            behind real time or the onboard runtime braked on stale inputs (see ``WireConfig.max_lag_s``).
    """

    outcome: str
    reason: str
    time_s: float
    timeout_s: float
    distance_m: float
    final_goal_distance_m: float
    collision_geoms: list[str]
    takeoff_s: float
    mission_start_offset_m: float
    times_s: FloatArray
    positions_enu_m: FloatArray
    wall_s: float
    onboard: dict[str, Any] = field(default_factory=dict)
    sitl: dict[str, Any] = field(default_factory=dict)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    log_dir: str = ""
    attempts: int = 1
    degraded: str = ""

    @property
    def path_length_m(self) -> float:
        """Length of the recorded path."""
        return path_length_m(self.positions_enu_m)

    def as_dict(self, every: int = 5) -> dict[str, Any]:
        """JSON-ready, with every ``every``-th position (10 Hz at the default: plenty for a plot)."""
        d = asdict(self)
        d["times_s"] = [round(float(t), 3) for t in self.times_s[::every]]
        d["positions_enu_m"] = [[round(float(c), 3) for c in p] for p in self.positions_enu_m[::every]]
        d["path_length_m"] = self.path_length_m
        return d


# ------------------------------------------------------------------------------------------- flying


class _GcsRecorder:
    """The GCS-link listener: sim time, estimated positions, the autopilot's mode, the onboard's STATUSTEXT."""

    def __init__(self, host: str, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=255, dialect="common")
        self.sim_time_s = math.nan  # the newest time_boot_ms seen: the SITL's sim clock
        self.samples: list[tuple[float, float, float, float]] = []  # (sim time, east, north, up)
        self.mode = ""
        self.armed = False
        self.mission_start_s: float | None = None
        self.texts: list[str] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            msg = self.conn.recv_match(blocking=True, timeout=max(0.0, min(0.02, end - time.monotonic())))
            if msg is not None:
                self._handle(msg)
            if time.monotonic() >= end:
                return

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None and msg.get_srcComponent() == _AUTOPILOT_COMPID:
            self.sim_time_s = boot_ms / 1000.0
        if kind == "LOCAL_POSITION_NED":
            e, n, u = ned_to_enu((msg.x, msg.y, msg.z))
            self.samples.append((msg.time_boot_ms / 1000.0, float(e), float(n), float(u)))
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == _AUTOPILOT_COMPID:
            self.mode = px4_mode_name(msg.custom_mode)
            self.armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.mode == "OFFBOARD" and self.armed:
                self._start()
        elif kind == "STATUSTEXT" and msg.get_srcComponent() == _ONBOARD_COMPID:
            self.texts.append(msg.text)
            # The runtime's "phase mission: Offboard accepted" comes within a tick of the ACK, the 1 Hz
            # heartbeat up to a second later: whichever is first starts the clock.
            if msg.text.startswith("phase mission"):
                self._start()

    def _start(self) -> None:
        if self.mission_start_s is None and math.isfinite(self.sim_time_s):
            self.mission_start_s = self.sim_time_s

    def close(self) -> None:
        self.conn.close()


def sitl_stats(summary: SimSummary | None) -> dict[str, Any]:
    """The SITL's pacing figures and collision count, as ``WireEpisode.sitl`` holds them ({} without one)."""
    if summary is None:
        return {}
    return {
        "sim_s": summary.sim_time_s,
        "wall_s": summary.wall_s,
        "realtime_factor": summary.real_time_factor,
        "max_lag_s": summary.max_lag_s,
        "lidar_packets": summary.lidar_packets,
        "collisions": summary.collision_count,
    }


def sitl_collisions(summary: SimSummary | None) -> list[tuple[float, str]]:
    """The SITL's collisions as (sim time, geom), in time order ([] without a summary)."""
    return [] if summary is None else sorted((c.t_s, c.geom) for c in summary.collisions)


_METADATA = "os1_metadata.json"
_SIM_SUMMARY = "sitl_summary.json"  # latentpilot-sim --summary-json
_ONBOARD_SUMMARY = "onboard_summary.json"  # latentpilot-onboard --summary-json
_SUMMARY_KEYS = (
    "phase",
    "ok",
    "reason",
    "goals_reached",
    "ticks",
    "deadline_misses",
    "scans_received",
    "scans_integrated",
    "scans_dropped_busy",
    "scans_unregistered",
    "fault_events",
    "brake_ticks",
    "tick_errors",
    "timings_ms",
)


def fly_wire_episode(
    world_kind: str,
    layout_seed: int,
    spawn_enu_m: npt.ArrayLike,
    goal_enu_m: npt.ArrayLike,
    encoder_path: str | os.PathLike[str],
    agent_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: WireConfig | None = None,
    decoder_path: str | os.PathLike[str] | None = None,
    log: Callable[[str], None] | None = None,
) -> WireEpisode:
    """Flies one episode with the SITL server and the onboard runtime as separate processes.

    Every process started here is stopped and reaped before this returns, whatever happened. An episode whose
    mission never started is flown again up to ``config.start_retries`` times (logs of attempt k > 1 in
    ``out_dir/attempt_k``).

    Args:
        world_kind: layout family (``latentpilot-sim --world``).
        layout_seed: layout seed (``--seed``; the world is a pure function of kind and seed).
        spawn_enu_m: (3,) spawn: the SITL boots on the floor below it, the takeoff climbs to its altitude.
        goal_enu_m: (3,) goal, in the world frame (the SITL's local frame is the world frame).
        encoder_path: encoder.onnx for the onboard runtime.
        agent_path: agent.onnx for the onboard runtime.
        out_dir: where the logs, the metadata and the two summaries go (created).
        config: limits and ports.
        decoder_path: optional decoder.onnx (the onboard runtime checks it against the others).
        log: optional callable taking one progress line.

    Returns:
        The episode.
    """
    cfg = config or WireConfig()
    say = log or (lambda msg: None)
    spawn_p = np.asarray(spawn_enu_m, dtype=np.float64).reshape(3)
    goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
    models = _Models(
        Path(encoder_path), Path(agent_path), None if decoder_path is None else Path(decoder_path)
    )
    attempt = 1
    while True:
        out = Path(out_dir) if attempt == 1 else Path(out_dir) / f"attempt_{attempt}"
        episode = _fly_once(world_kind, layout_seed, spawn_p, goal, models, out, cfg, say)
        episode.attempts = attempt
        if episode.outcome != "wire_error" or math.isfinite(episode.takeoff_s) or attempt > cfg.start_retries:
            return episode
        attempt += 1
        say(f"wire: the mission never started ({episode.reason}); attempt {attempt}")


@dataclass(frozen=True)
class _Models:
    encoder: Path
    agent: Path
    decoder: Path | None


@dataclass(frozen=True)
class _Leg:
    """The episode's geometry and its sim-time limit."""

    world_kind: str
    layout_seed: int
    spawn_enu_m: FloatArray
    goal_enu_m: FloatArray
    distance_m: float
    timeout_s: float

    @property
    def label(self) -> str:
        return f"{self.world_kind} {self.layout_seed}"


class _EpisodeOver(Exception):
    """The wire stack failed before the mission could be judged (the message is the reason)."""


@dataclass
class _Flight:
    """What the flight loop found: the outcome so far, why, and the sim time it ended (NaN: never judged)."""

    outcome: str = "wire_error"
    reason: str = ""
    end_s: float = math.nan


def _wire_launches(
    leg: _Leg, models: _Models, out: Path, cfg: WireConfig
) -> tuple[SimLaunch, OnboardLaunch, int]:
    """The two processes of one episode, and the GCS port the recorder listens on."""
    ob, ob_bind, gcs, gcs_bind, lidar = cfg.ports or free_udp_ports(5, cfg.host)
    spawn_p, goal = leg.spawn_enu_m, leg.goal_enu_m
    # PX4 climbs MIS_TAKEOFF_ALT above home, and home is the body centre resting on the floor.
    rest_z_m = AirframeConfig().body_size_m[2] / 2.0
    takeoff_alt_m = max(float(spawn_p[2]) - rest_z_m, 0.5)
    meta = out / _METADATA
    sitl = SimLaunch(
        world=leg.world_kind,
        seed=leg.layout_seed,
        spawn_xy_m=(round(float(spawn_p[0]), 4), round(float(spawn_p[1]), 4)),
        yaw_deg=0.0,  # the in-process episode spawns at yaw 0
        params=(f"MIS_TAKEOFF_ALT={takeoff_alt_m:.4f}",),
        metadata=meta,
        summary_json=out / _SIM_SUMMARY,
        host=cfg.host,
        onboard_port=ob,
        onboard_bind_port=ob_bind,
        gcs_port=gcs,
        gcs_bind_port=gcs_bind,
        lidar_port=lidar,
        nice=cfg.nice,  # hil.pin sets it before the exec: every thread the process starts inherits it
    )
    onboard = OnboardLaunch(
        autopilot=f"udpin:{cfg.host}:{ob}",
        lidar_host=cfg.host,
        lidar_port=lidar,
        lidar_metadata=meta,
        encoder=models.encoder,
        agent=models.agent,
        decoder=models.decoder,
        goals=f"{goal[0]:.4f},{goal[1]:.4f},{goal[2]:.4f}",
        reach_radius_m=cfg.goal_radius_m,
        no_land=True,  # the in-process episode ends at the goal; a landing adds nothing to compare
        threads=cfg.threads,
        rate_hz=cfg.control_rate_hz,
        collision_guard=cfg.collision_guard,
        progress_recovery=cfg.progress_recovery,
        summary_json=out / _ONBOARD_SUMMARY,
        # A backstop only: this module stops the runtime itself.
        duration_s=float(round(cfg.startup_timeout_s + cfg.stall_factor * leg.timeout_s + 60.0)),
        nice=cfg.nice,
    )
    return sitl, onboard, gcs


def _fly_once(
    world_kind: str,
    layout_seed: int,
    spawn_p: FloatArray,
    goal: FloatArray,
    models: _Models,
    out: Path,
    cfg: WireConfig,
    say: Callable[[str], None],
) -> WireEpisode:
    out.mkdir(parents=True, exist_ok=True)
    distance_m = float(np.linalg.norm(goal - spawn_p))
    timeout_s = cfg.timeout_s_per_m * distance_m
    if cfg.max_time_s is not None:
        timeout_s = min(timeout_s, cfg.max_time_s)
    leg = _Leg(world_kind, layout_seed, spawn_p, goal, distance_m, timeout_s)
    sitl, onboard, gcs_port = _wire_launches(leg, models, out, cfg)
    for stale in (_METADATA, _SIM_SUMMARY, _ONBOARD_SUMMARY):  # a previous run's must not pass for this run's
        (out / stale).unlink(missing_ok=True)
    wall0 = time.monotonic()
    recorder = _GcsRecorder(cfg.host, gcs_port)  # listening before the SITL speaks first: nothing is missed
    procs: dict[str, subprocess.Popen[bytes]] = {}
    flight = _Flight()
    try:
        start_s = _start_mission(
            sitl, onboard, recorder, procs, out, (wall0, cfg.startup_timeout_s), say, leg
        )
        flight = _fly_mission(recorder, procs, leg, cfg, start_s, say)
    except _EpisodeOver as exc:
        flight.reason = str(exc)
    finally:
        exit_codes = _stop_stack(
            procs, recorder, cfg.hover_at_end_wait_s if flight.outcome == "goal" else 0.0
        )
    sim_summary = sim_summary_or_none(out / _SIM_SUMMARY)
    episode = _judge(leg, flight, recorder, sim_summary, _onboard_summary(out / _ONBOARD_SUMMARY), cfg)
    episode.wall_s = time.monotonic() - wall0
    episode.exit_codes = exit_codes
    episode.log_dir = str(out)
    say(
        f"wire: {leg.label} -> {episode.outcome} ({episode.reason}) in {episode.time_s:.1f} s, "
        f"wall {episode.wall_s:.0f} s"
    )
    return episode


def _start_mission(
    sitl: SimLaunch,
    onboard: OnboardLaunch,
    recorder: _GcsRecorder,
    procs: dict[str, subprocess.Popen[bytes]],
    out: Path,
    startup: tuple[float, float],
    say: Callable[[str], None],
    leg: _Leg,
) -> float:
    """Starts the SITL, then the onboard runtime once the LiDAR metadata exists; returns the mission start.

    Raises:
        _EpisodeOver: a process died, or the mission did not start within ``startup`` (monotonic start, s).
    """
    meta = out / _METADATA
    deadline = startup[0] + startup[1]
    procs["sitl"] = sitl.start(out / "sitl.log")
    while not meta.exists() and procs["sitl"].poll() is None and time.monotonic() < deadline:
        recorder.pump(0.1)
    if not meta.exists():
        raise _EpisodeOver("the SITL did not write its LiDAR metadata")
    procs["onboard"] = onboard.start(out / "onboard.log")
    say(f"wire: {leg.label}: SITL and onboard runtime started, waiting for Offboard")
    while recorder.mission_start_s is None:
        recorder.pump(0.1)
        for name, proc in procs.items():
            if proc.poll() is not None:
                raise _EpisodeOver(f"{name} exited with code {proc.returncode} before the mission started")
        if time.monotonic() > deadline:
            raise _EpisodeOver(f"the mission did not start within {startup[1]:.0f} s")
    return recorder.mission_start_s


def _fly_mission(
    recorder: _GcsRecorder,
    procs: dict[str, subprocess.Popen[bytes]],
    leg: _Leg,
    cfg: WireConfig,
    start_s: float,
    say: Callable[[str], None],
) -> _Flight:
    """Watches the mission until the goal, the timeout, a process's end or a stalled sim clock."""
    timeout_s = leg.timeout_s
    mission_wall0 = time.monotonic()
    stall_wall_s = cfg.stall_factor * timeout_s + 10.0
    say(f"wire: mission started at sim t={start_s:.2f} s; timeout {timeout_s:.1f} s")
    checked = 0
    while True:
        recorder.pump(0.05)
        for t, *p in recorder.samples[checked:]:
            if t >= start_s and float(np.linalg.norm(leg.goal_enu_m - np.asarray(p))) <= cfg.goal_radius_m:
                return _Flight("goal", f"within {cfg.goal_radius_m:g} m of the goal", t)
        checked = len(recorder.samples)
        if recorder.sim_time_s - start_s >= timeout_s - 1e-9:
            return _Flight("timeout", f"{timeout_s:.1f} s elapsed", start_s + timeout_s)
        for name, who in (("onboard", "the onboard runtime"), ("sitl", "the SITL")):
            if procs[name].poll() is not None:
                # For the onboard runtime, a collision in the SITL's summary still turns this into "collision".
                reason = f"{who} exited with code {procs[name].returncode} mid-mission"
                return _Flight("wire_error", reason, recorder.sim_time_s)
        if time.monotonic() - mission_wall0 > stall_wall_s:
            reason = f"sim time stalled: {recorder.sim_time_s - start_s:.1f} s in {stall_wall_s:.0f} s wall"
            return _Flight("wire_error", reason, recorder.sim_time_s)


def _stop_stack(
    procs: dict[str, subprocess.Popen[bytes]], recorder: _GcsRecorder, hover_wait_s: float
) -> dict[str, int | None]:
    """Stops and reaps every process (the onboard runtime first) and closes the recorder; the exit codes.

    After a goal the onboard runtime gets ``hover_wait_s`` to finish its end-of-mission hover and Hold, so
    that its summary is a completed mission.
    """
    onboard = procs.get("onboard")
    if onboard is not None and hover_wait_s > 0.0:
        until = time.monotonic() + hover_wait_s
        while onboard.poll() is None and time.monotonic() < until:
            recorder.pump(0.1)
    exit_codes: dict[str, int | None] = {
        name: stop_process(procs[name]) for name in ("onboard", "sitl") if name in procs
    }
    recorder.close()
    return exit_codes


def _onboard_summary(path: Path) -> dict[str, Any]:
    """The onboard runtime's summary, the keys a wire episode keeps ({} when it wrote none)."""
    if not path.exists():
        return {}
    full = json.loads(path.read_text())
    return {k: full[k] for k in _SUMMARY_KEYS if k in full}


def _degraded(sitl: dict[str, Any], onboard: dict[str, Any], cfg: WireConfig) -> list[str]:
    """Why the run cannot stand for the deployed path: the SITL lagged, or the runtime braked on stale inputs."""
    degraded = []
    if sitl and sitl["max_lag_s"] > cfg.max_lag_s:
        degraded.append(f"SITL lagged {sitl['max_lag_s']:.1f} s behind real time")
    if sitl and sitl["realtime_factor"] < cfg.min_realtime_factor:
        degraded.append(f"SITL at {sitl['realtime_factor']:.2f}x real time")
    if onboard.get("fault_events"):
        faults = ", ".join(f"{k} x{v}" for k, v in onboard["fault_events"].items())
        degraded.append(f"onboard braked on {faults}")
    return degraded


def _judge(
    leg: _Leg,
    flight: _Flight,
    recorder: _GcsRecorder,
    sim_summary: SimSummary | None,
    onboard: dict[str, Any],
    cfg: WireConfig,
) -> WireEpisode:
    """The episode from what the recorder saw and the two summaries (wall time, exit codes, log dir unset)."""
    outcome, reason, end_s = flight.outcome, flight.reason, flight.end_s
    sitl = sitl_stats(sim_summary)
    collisions = sitl_collisions(sim_summary)
    mission_s = recorder.mission_start_s
    if mission_s is not None and math.isfinite(end_s):
        # The first event ends the episode, as in process: a collision before the goal or the timeout wins.
        hits = [(t, g) for t, g in collisions if t <= end_s]
        if hits:
            end_s = hits[0][0]
            outcome = "collision"
            reason = f"collision with {hits[0][1]}" + (" during the takeoff" if end_s < mission_s else "")
    geoms = [g for t, g in collisions if math.isfinite(end_s) and t <= end_s]
    samples = np.asarray(recorder.samples, dtype=np.float64).reshape(-1, 4)
    if mission_s is not None:
        keep = (samples[:, 0] >= mission_s) & (samples[:, 0] <= (end_s if math.isfinite(end_s) else math.inf))
        seg = samples[keep]
    else:
        seg = samples[:0]
    times = seg[:, 0] - (mission_s or 0.0)
    positions = seg[:, 1:]
    if outcome == "wire_error":
        # Say what each side saw: the runtime's own reason and whether the SITL kept real time.
        reason += f"; onboard: {onboard.get('reason', 'no summary')}"
        if sitl:
            reason += f"; SITL at {sitl['realtime_factor']:.2f}x real time, max lag {sitl['max_lag_s']:.1f} s"
    judged = mission_s is not None and math.isfinite(end_s)
    return WireEpisode(
        outcome=outcome,
        reason=reason,
        time_s=float(max(end_s - mission_s, 0.0)) if judged and mission_s is not None else math.nan,
        timeout_s=leg.timeout_s,
        distance_m=leg.distance_m,
        final_goal_distance_m=float(np.linalg.norm(leg.goal_enu_m - positions[-1]))
        if len(positions)
        else math.nan,
        collision_geoms=geoms,
        takeoff_s=float(mission_s) if mission_s is not None else math.nan,
        mission_start_offset_m=float(np.linalg.norm(positions[0] - leg.spawn_enu_m))
        if len(positions)
        else math.nan,
        times_s=times,
        positions_enu_m=positions,
        wall_s=math.nan,
        onboard=onboard,
        sitl=sitl,
        degraded="; ".join(_degraded(sitl, onboard, cfg)),
    )
