"""The simulator demo: start the SITL server, fly it with a plain pymavlink client, report, clean up.

The flight is what a PX4 user does first with a new setup: wait for health, check the autopilot refuses
Offboard without a setpoint stream, arm, stream attitude setpoints, switch to Offboard, climb and hover on a
client-side altitude loop, fly a roll manoeuvre, stop streaming and watch the offboard-loss failsafe take over
(Hold), land and see the auto-disarm, then check arming is refused in Land.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from hil.px4_client import PX4_AUTO_SUB, PX4_MAIN_MODE, Px4Client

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


def fly_attitude_demo(client: Px4Client, altitude_m: float = 1.5, hover_s: float = 5.0) -> FlightReport:
    """Flies the demo over ``client``; never raises, the report says what went wrong."""
    rep = FlightReport()
    tel = client.tel
    stream = _AttitudeStreamer(client)
    try:
        client.wait_healthy()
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
    ports = ports or {}
    cmd = [sys.executable, "-m", "sim_bridge.server", "--world", world, "--seed", str(seed)]
    for flag, key in (
        ("--onboard-port", "onboard"),
        ("--onboard-bind-port", "onboard_bind"),
        ("--gcs-port", "gcs"),
        ("--gcs-bind-port", "gcs_bind"),
        ("--lidar-port", "lidar"),
    ):
        if key in ports:
            cmd += [flag, str(ports[key])]
    cmd += extra or []
    out = open(log_path, "wb") if log_path else subprocess.DEVNULL  # noqa: SIM115
    return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def main(argv: list[str] | None = None) -> int:
    """Runs the demo; exits 0 when every check passed, 1 with the reason otherwise."""
    p = argparse.ArgumentParser(prog="latentpilot-demo", description=__doc__)
    p.add_argument("--world", default="empty")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    sitl = start_sitl(
        args.world,
        args.seed,
        extra=["--metadata", str(args.out / "os1_metadata.json")],
        log_path=args.out / "sitl.log",
    )
    client = Px4Client()
    client.abort_reason = lambda: (
        f"the SITL exited with code {sitl.returncode}" if sitl.poll() is not None else None
    )
    try:
        report = fly_attitude_demo(client)
    finally:
        client.close()
        code = stop_process(sitl)
    (args.out / "report.json").write_text(json.dumps(asdict(report), indent=2))
    for name, passed in report.checks.items():
        print(f"  {'PASS' if passed else 'FAIL'}  {name}")
    print(
        f"hover altitude error max {report.hover_altitude_error_max_m:.3f} m, roll max {report.roll_max_deg:.1f} deg,"
        f" failsafe -> {report.failsafe_mode} after {report.failsafe_detect_s:.2f} s; SITL exit code {code}"
    )
    if not report.ok:
        print(f"demo FAILED: {report.error or 'a check failed'} (log: {args.out / 'sitl.log'})")
        return 1
    print(f"demo OK (report: {args.out / 'report.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
