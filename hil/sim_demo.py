"""The SITL demo: the simulator, flown first by a plain PX4 client, then by the onboard runtime.

Part 1 is what a PX4 user does first with a new setup: wait for health, check the autopilot refuses Offboard
without a setpoint stream, arm, stream attitude setpoints, switch to Offboard, climb and hover on a
client-side altitude loop, fly a roll manoeuvre, stop streaming and watch the offboard-loss failsafe take over
(Hold), land and see the auto-disarm, then check arming is refused in Land.

Part 2 is the product's wire path: a fresh SITL, the onboard runtime (``latentpilot-onboard``) with the models
in onboard/models (test doubles for any that is missing: a fixed-weight encoder, an analytic go-to-goal agent)
flying a mission of goals, the ground station recording a tlog, and its post-flight report.
Every process is stopped at the end; the exit code says whether everything passed. The flags are derived from
``DemoConfig``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from configflags import add_config_flags, config_from_args
from hil.launch import OnboardLaunch, SimLaunch, sim_summary_or_none
from hil.procs import free_udp_ports, spawn, stop_process
from hil.px4_client import PX4_AUTO_SUB, PX4_MAIN_MODE, Px4Client
from onboard.recording import rerun_available
from sim_bridge.worlds import make_world

_ACCEPTED = 0
_ON_GROUND = 1


@dataclass
class FlightReport:
    """What the demo flight observed; ``ok`` when every check passed."""

    checks: dict[str, bool] = field(default_factory=dict)
    hover_altitude_error_max_m: float = math.nan
    roll_max_deg: float = math.nan
    failsafe_mode: str = ""
    failsafe_detect_s: float = math.nan
    statustext: list[str] = field(default_factory=list)
    error: str = ""

    @property
    def ok(self) -> bool:
        """True when the flight completed and every check passed."""
        return not self.error and bool(self.checks) and all(self.checks.values())


class _AttitudeStreamer:
    """Streams SET_ATTITUDE_TARGET at 20 Hz (MAVSDK's rate) with a client-side altitude hold."""

    def __init__(self, client: Px4Client, hover_thrust: float = 0.5) -> None:
        self.client = client
        self.hover = hover_thrust
        self.altitude_ref_m = 0.0
        self.roll_rad = 0.0
        self.enabled = True
        self._next = 0.0

    def tick(self) -> None:
        now = time.monotonic()
        if not self.enabled or now < self._next:
            return
        self._next = now + 0.05
        tel = self.client.tel
        z_up = -tel.position_ned_m[2]
        vz_up = -tel.velocity_ned_m_s[2]
        if math.isfinite(z_up) and math.isfinite(vz_up):
            thrust = self.hover * (1.0 + 0.35 * (self.altitude_ref_m - z_up) - 0.45 * vz_up)
        else:
            thrust = self.hover
        thrust /= max(math.cos(self.roll_rad), 0.5)
        yaw = tel.yaw_rad if math.isfinite(tel.yaw_rad) else 0.0
        self.client.send_attitude(self.roll_rad, 0.0, yaw, min(max(thrust, 0.0), 1.0))


SITL_START_TIMEOUT_S = 120.0
"""How long the demo waits for the SITL it started: the simulator compiles its numba kernels (or loads them from
numba's cache) before it serves anything, which on the first start after an install takes tens of seconds."""


def fly_attitude_demo(client: Px4Client, altitude_m: float = 1.5, hover_s: float = 5.0) -> FlightReport:
    """Flies the demo over ``client``; never raises, the report says what went wrong."""
    rep = FlightReport()
    tel = client.tel
    stream = _AttitudeStreamer(client)
    try:
        client.wait_healthy(SITL_START_TIMEOUT_S)
        rep.checks["boots_in_hold"] = tel.mode == "AUTO.LOITER" and not tel.armed
        rep.checks["arm_accepted"] = client.arm(True) == _ACCEPTED
        client.wait(lambda: tel.armed, 3.0, "armed heartbeat")
        rep.checks["offboard_refused_without_stream"] = client.set_mode(PX4_MAIN_MODE["OFFBOARD"]) not in (
            _ACCEPTED,
            None,
        )
        # Stream first, as PX4 requires, then switch.
        stream.altitude_ref_m = 0.0
        for _ in range(10):
            stream.tick()
            client.pump(0.05)
        rep.checks["offboard_accepted"] = (
            client.set_mode(PX4_MAIN_MODE["OFFBOARD"], tick=stream.tick) == _ACCEPTED
        )
        client.wait(lambda: tel.mode == "OFFBOARD", 3.0, "OFFBOARD in the heartbeat", tick=stream.tick)
        stream.altitude_ref_m = altitude_m
        client.wait(lambda: -tel.position_ned_m[2] > altitude_m - 0.1, 10.0, "climb", tick=stream.tick)
        _run_for(client, 2.0, stream.tick)
        rep.checks["disarm_refused_in_air"] = client.arm(False, tick=stream.tick) not in (_ACCEPTED, None)
        errors: list[float] = []
        _run_for(
            client, hover_s, stream.tick, lambda: errors.append(abs(-tel.position_ned_m[2] - altitude_m))
        )
        rep.hover_altitude_error_max_m = max(errors)
        rep.checks["hover_within_0.2m"] = rep.hover_altitude_error_max_m < 0.2
        rolls: list[float] = []
        for roll_deg in (15.0, -15.0, 0.0):
            stream.roll_rad = math.radians(roll_deg)
            _run_for(client, 1.0, stream.tick, lambda: rolls.append(math.degrees(tel.roll_rad)))
        rep.roll_max_deg = max(abs(r) for r in rolls)
        rep.checks["roll_manoeuvre_tracked"] = max(rolls) > 12.0 and min(rolls) < -12.0
        _run_for(client, 1.0, stream.tick)
        stream.enabled = False
        lost = time.monotonic()
        client.wait(lambda: tel.mode != "OFFBOARD", 5.0, "the offboard-loss failsafe")
        rep.failsafe_detect_s = time.monotonic() - lost
        rep.failsafe_mode = tel.mode
        _run_for(client, 0.5, None)
        rep.checks["failsafe_to_hold_critical"] = tel.mode == "AUTO.LOITER" and tel.critical_seen
        rep.checks["land_accepted"] = client.command_long(21) == _ACCEPTED
        client.wait(lambda: tel.landed_state == _ON_GROUND, 20.0, "touchdown")
        client.wait(lambda: not tel.armed, 6.0, "auto-disarm after landing")
        rep.checks["auto_disarmed"] = not tel.armed
        client.set_mode(PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB["LAND"])
        rep.checks["arm_refused_in_land"] = client.arm(True) not in (_ACCEPTED, None)
    except TimeoutError as exc:
        rep.error = str(exc)
    rep.statustext = list(tel.statustext)
    return rep


def _run_for(client: Px4Client, seconds: float, tick: object, sample: object = None) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if callable(tick):
            tick()
        client.pump(0.02)
        if callable(sample):
            sample()


def start_sitl(
    world: str = "empty",
    seed: int = 0,
    ports: dict[str, int] | None = None,
    extra: list[str] | None = None,
    log_path: Path | None = None,
) -> subprocess.Popen[bytes]:
    """Starts ``latentpilot-sim`` as a child process (its own process group, so it can be stopped whole)."""
    launch = SimLaunch(world=world, seed=seed, extra=tuple(extra or ())).with_ports(ports or {})
    return launch.start(log_path)


def prepare_models(out: Path) -> tuple[Path, Path, Path, str]:
    """Returns (encoder, agent, decoder, description): the shipped models, test doubles where none ships."""
    from onboard.testing_models import build_go_to_goal_agent, build_test_decoder, build_test_encoder

    shipped = Path(__file__).resolve().parents[1] / "onboard" / "models"
    d = out / "models"
    d.mkdir(parents=True, exist_ok=True)
    used: list[str] = []
    paths = []
    for name, build in (
        ("encoder.onnx", build_test_encoder),
        ("agent.onnx", build_go_to_goal_agent),
        ("decoder.onnx", build_test_decoder),
    ):
        if (shipped / name).exists():
            paths.append(shipped / name)
            used.append(f"{name} shipped")
        else:
            build(d / name)
            paths.append(d / name)
            used.append(f"{name} test double")
    return paths[0], paths[1], paths[2], ", ".join(used)


TEST_LAYOUT_SEED = 1_100_000
"""The first test-split room layout (sim_bridge.worlds.SEED_RANGES): the demo's default world."""


def evaluation_test_episode(world_kind: str, seed: int, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """(spawn, goal) ENU m of the evaluation harness's test-set episode ``episode`` on this layout.

    The harness (training/evaluation/harness.py) draws episode e of the test set with the generator
    ``default_rng([0, 2, e])`` (its seed 0, split index 2) and the world's thesis 4.5.2 sampler; the demo draws
    the same pair, so its flight can be read against that episode's in-process outcome.
    """
    world = make_world(world_kind, seed)
    return world.sample_spawn_goal(np.random.default_rng([0, 2, episode]))


def evaluation_test_mission(
    world_kind: str, seed: int, episode: int, n_goals: int
) -> tuple[np.ndarray, list[np.ndarray]]:
    """(spawn, goals) of a mission: the test episode, then goals drawn from each previous goal (thesis 4.5.2).

    The first leg is exactly the evaluation harness's test episode ``episode``; every later goal is sampled
    from the one before by the same distance and clearance rules, with its own seeded generator.
    """
    world = make_world(world_kind, seed)
    spawn, goal = evaluation_test_episode(world_kind, seed, episode)
    goals = [goal]
    for leg in range(1, n_goals):
        goals.append(world.sample_next_goal(np.random.default_rng([0, 2, episode, leg]), goals[-1]))
    return spawn, goals


def demo_ports(free: bool) -> dict[str, int]:
    """PX4 SITL's default ports, or free loopback ports (CI, or beside another SITL on the machine)."""
    names = ("onboard", "onboard_bind", "gcs", "gcs_bind", "lidar")
    if free:
        return dict(zip(names, free_udp_ports(len(names)), strict=True))
    return dict(zip(names, (14540, 14580, 14550, 18570, 7502), strict=True))


def fly_onboard_mission(
    world: str,
    seed: int,
    goals: str,
    out: Path,
    ports: dict[str, int] | None = None,
    onboard_duration_s: float = 120.0,
    spawn_xy_m: tuple[float, float] | None = None,
    record: bool = False,
) -> tuple[bool, str]:
    """Part 2: SITL + onboard runtime + ground station; returns (ok, summary text).

    Args:
        world: world kind.
        seed: world seed.
        goals: the mission, ENU metres from home, 'x,y,z;x,y,z'.
        out: directory for logs, the tlog, the summary and the report.
        ports: the SITL's ports (``demo_ports``); None: PX4's defaults.
        onboard_duration_s: the onboard runtime's time limit.
        spawn_xy_m: where the vehicle boots (ENU, m); None: the world's default spawn.
        record: the onboard runtime records the flight to ``out/flight.rrd`` (needs rerun-sdk).
    """
    ports = ports or demo_ports(free=False)
    encoder, agent, decoder, which = prepare_models(out)
    meta = out / "os1_metadata.json"
    sim_summary_path = out / "sitl_mission_summary.json"
    summary_path = out / "onboard_summary.json"
    for stale in (meta, sim_summary_path):
        stale.unlink(missing_ok=True)
    spawn_xy = None if spawn_xy_m is None else (round(spawn_xy_m[0], 3), round(spawn_xy_m[1], 3))
    sitl_launch = SimLaunch(
        world=world, seed=seed, spawn_xy_m=spawn_xy, metadata=meta, summary_json=sim_summary_path
    ).with_ports(ports)
    sitl = sitl_launch.start(out / "sitl_mission.log")
    procs: list[subprocess.Popen[bytes]] = [sitl]
    try:
        deadline = time.monotonic() + SITL_START_TIMEOUT_S
        while not meta.exists() and time.monotonic() < deadline and sitl.poll() is None:
            time.sleep(0.1)
        if not meta.exists():
            return False, "the SITL did not write its LiDAR metadata"
        tlog = out / "flight.tlog"
        gcs_cmd = [
            sys.executable,
            "-m",
            "groundstation.monitor",
            "--plain",
            "--port",
            str(ports["gcs"]),
            "--duration",
            str(onboard_duration_s + 30),
            "--tlog",
            str(tlog),
            "--decoder",
            str(decoder),
        ]
        procs.append(spawn(gcs_cmd, out / "gcs.log"))
        recording = out / "flight.rrd"
        recording.unlink(missing_ok=True)
        onboard_launch = OnboardLaunch(
            autopilot=f"udpin:127.0.0.1:{ports['onboard']}",
            lidar_host="127.0.0.1",
            lidar_port=ports["lidar"],
            lidar_metadata=meta,
            encoder=encoder,
            agent=agent,
            decoder=decoder,
            goals=goals,
            summary_json=summary_path,
            duration_s=onboard_duration_s,
            record=recording if record else None,
        )
        onboard = onboard_launch.start(out / "onboard.log")
        procs.append(onboard)
        # Model loading and start-up come before the runtime's own --duration clock starts.
        limit_s = onboard_duration_s + 30
        try:
            code = onboard.wait(limit_s)
        except subprocess.TimeoutExpired:
            return False, f"the onboard runtime did not finish in {limit_s:.0f} s"
    finally:
        for proc in reversed(procs):
            stop_process(proc)
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    collisions = sim_collision_count(sim_summary_path)
    from groundstation.report import build_report

    report = build_report(tlog, out / "report", world_kind=world, world_seed=seed, decoder=decoder)
    tick = summary.get("timings_ms", {}).get("tick", {})
    text = (
        f"models: {which}\n"
        f"onboard: {summary.get('reason', '?')}; goals {summary.get('goals_reached', 0)}/{summary.get('goals_total', 0)}, "
        f"{summary.get('scans_integrated', 0)} scans integrated, {summary.get('ticks', 0)} ticks, "
        f"{summary.get('deadline_misses', '?')} missed deadlines, tick p50/p99 {tick.get('p50', float('nan')):.2f}/"
        f"{tick.get('p99', float('nan')):.2f} ms; collision guard active on {summary.get('guarded_ticks', 0)} "
        f"ticks, stuck recovery on {summary.get('recovery_ticks', 0)}; collisions: {collisions}\n"
        f"report: {out / 'report' / 'report.md'} ({len(report.figures)} figures), tlog: {tlog}"
    )
    rec = summary.get("recording") or {}
    if rec:
        dropped = sum(rec.get("dropped", {}).values()) + sum(rec.get("dropped_by_writer", {}).values())
        text += (
            f"\nrecording: {rec.get('path')} ({rec.get('bytes', 0) / 1e6:.1f} MB, {dropped} records dropped"
            f"{', writer error: ' + rec['writer_error'] if rec.get('writer_error') else ''})"
            f"\nsee what the vehicle saw: latentpilot-view {rec.get('path')}"
        )
    ok = code == 0 and collisions == 0 and summary.get("ok", False)
    return ok, text


def sim_collision_count(summary_path: Path) -> int:
    """The collision count of the simulator's summary, or -1 when it wrote none (it crashed)."""
    summary = sim_summary_or_none(summary_path)
    return -1 if summary is None else summary.collision_count


@dataclass(frozen=True)
class DemoConfig:
    """One demo run (``latentpilot-demo``'s flags).

    Attributes:
        world: world kind (none: room, a test-split layout; empty with --short).
        seed: world seed (none: 1100000, the first test-split layout, for room and corridor; else 0).
        episode: room/corridor without --goals: fly the evaluation harness's test episode with this index (its
            spawn and goal by the thesis 4.5.2 rules).
        goals: part 2's mission, ENU metres from home, 'x,y,z;x,y,z' (none: the test episode's goal and legs
            on room/corridor; other worlds: 3 fixed goals; --short: 1).
        mission_goals: room/corridor without --goals: goals in the mission (the test episode, then legs from
            each goal).
        skip_client_checks: run part 2 only.
        short: CI mode: a shorter hover in part 1, one goal 3 m away in part 2, bounded time, free ports.
        free_ports: free loopback ports instead of PX4's (implied by --short).
        record: record part 2's flight to OUT/flight.rrd when rerun-sdk is installed (--no-record: do not).
        out: directory for the logs, the reports, the tlog and the recording.
    """

    world: str | None = None
    seed: int | None = None
    episode: int = 0
    goals: str | None = None
    mission_goals: int = 3
    skip_client_checks: bool = False
    short: bool = False
    free_ports: bool = False
    record: bool = True
    out: Path = Path("out/demo")

    @property
    def world_kind(self) -> str:
        """The world flown: ``world``, else room (empty with ``short``: CI tests the plumbing, not the policy)."""
        if self.world is not None:
            return self.world
        return "empty" if self.short else "room"

    @property
    def world_seed(self) -> int:
        """The world's seed: ``seed``, else the first test-split layout for room and corridor, else 0."""
        if self.seed is not None:
            return self.seed
        return TEST_LAYOUT_SEED if self.world_kind in ("room", "corridor") else 0


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-demo`` (its flags from ``DemoConfig``)."""
    p = argparse.ArgumentParser(
        prog="latentpilot-demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_flags(p, DemoConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs the demo; exits 0 when every check passed, 1 with the reason otherwise."""
    parser = build_arg_parser()
    config = config_from_args(parser, parser.parse_args(argv), base=DemoConfig())
    config.out.mkdir(parents=True, exist_ok=True)
    goals, spawn_xy = demo_mission(config)
    if not config.skip_client_checks:
        code = _client_checks(config)
        if code:
            return code
    print("part 2: the onboard runtime flies a mission over the wire, the ground station records")
    ok, text = fly_onboard_mission(
        config.world_kind,
        config.world_seed,
        goals,
        config.out,
        ports=demo_ports(free=config.short or config.free_ports),
        onboard_duration_s=60.0 if config.short else 120.0,
        spawn_xy_m=spawn_xy,
        record=config.record and rerun_available(),
    )
    print(text)
    print("demo OK" if ok else f"demo FAILED (logs in {config.out})")
    return 0 if ok else 1


def demo_mission(config: DemoConfig) -> tuple[str, tuple[float, float] | None]:
    """Part 2's mission ('x,y,z;...') and where the vehicle boots (ENU m; None: the world's default spawn).

    On room and corridor without ``goals``: the evaluation harness's test episode, then legs from each goal.
    """
    world, seed = config.world_kind, config.world_seed
    if config.goals is None and world in ("room", "corridor"):
        spawn_enu, goal_list = evaluation_test_mission(world, seed, config.episode, config.mission_goals)
        goals = ";".join(",".join(f"{v:.3f}" for v in g) for g in goal_list)
        print(
            f"{world} layout {seed} (test split), test episode {config.episode} and "
            f"{len(goal_list) - 1} more legs: spawn ({spawn_enu[0]:.2f}, {spawn_enu[1]:.2f}) m, goals {goals}"
        )
        return goals, (float(spawn_enu[0]), float(spawn_enu[1]))
    return config.goals or ("3,0,1.5" if config.short else "6,0,1.5;6,6,2.0;0,4,1.5"), None


def _client_checks(config: DemoConfig) -> int:
    print("part 1: a plain pymavlink client flies the SITL")
    ports = demo_ports(free=config.short or config.free_ports)
    out = config.out
    launch = SimLaunch(world=config.world_kind, seed=config.world_seed, metadata=out / "os1_metadata.json")
    sitl = launch.with_ports(ports).start(out / "sitl.log")
    client = Px4Client(port=ports["onboard"])
    client.abort_reason = lambda: (
        f"the SITL exited with code {sitl.returncode}" if sitl.poll() is not None else None
    )
    try:
        report = fly_attitude_demo(client, hover_s=2.0 if config.short else 5.0)
    finally:
        client.close()
        code = stop_process(sitl)
    (out / "report.json").write_text(json.dumps(asdict(report), indent=2))
    for name, passed in report.checks.items():
        print(f"  {'PASS' if passed else 'FAIL'}  {name}")
    print(
        f"hover altitude error max {report.hover_altitude_error_max_m:.3f} m, roll max {report.roll_max_deg:.1f} deg,"
        f" failsafe -> {report.failsafe_mode} after {report.failsafe_detect_s:.2f} s; SITL exit code {code}"
    )
    if not report.ok:
        print(f"demo FAILED: {report.error or 'a check failed'} (log: {out / 'sitl.log'})")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
