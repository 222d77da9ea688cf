"""The SITL stack under test: ``latentpilot-sim`` and ``latentpilot-onboard`` as processes, wired through
fault proxies, watched from the ground-station port.

```
 latentpilot-sim --onboard-port A --lidar-port L1        latentpilot-onboard --autopilot udpin:B --lidar-port L2
        | MAVLink (onboard link)                                 ^
        +--> A [UdpFaultProxy "mavlink"] far ------------------> B   (and back: B -> far -> A -> sim)
        | LiDAR packets
        +--> L1 [UdpFaultProxy "lidar"] far ------------------> L2
        | GCS link (PX4 forwards the onboard component's messages)
        +--> G  Observer (pymavlink, what QGroundControl would see; also the operator's commands)
```

The ``Observer`` pumps the GCS link on a thread and timestamps everything on arrival (monotonic clock), so
detect and safe-state times are measured where an operator would see them: the onboard computer's
STATUSTEXT and NAMED_VALUE_FLOAT health figures, and the autopilot's HEARTBEAT (1 Hz: the safe-state time is
quantised by up to a second), LOCAL_POSITION_NED and ATTITUDE (50 Hz in SITL). Collisions come from the
simulator's summary file at shutdown (``latentpilot-sim --summary-json``), attributed to scenarios by sim time.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.faults.proxy import UdpFaultProxy
from hil.launch import OnboardLaunch, SimLaunch, sim_summary_or_none
from hil.procs import free_udp_ports, stop_process

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from hil.px4_client import px4_mode_name
from onboard.io.px4_modes import PX4_MODES

ONBOARD_COMPID = 191
# Onboard phases in which the runtime takes the vehicle into Offboard itself (onboard/flight_phase.py Phase).
_ONBOARD_STARTUP_PHASES = frozenset({"arming", "takeoff", "enter_offboard"})
MAV_CMD_MISSION_START = 300


@dataclass
class Sample:
    """One kinematic sample seen on the GCS link (local monotonic time)."""

    t: float
    altitude_m: float
    speed_m_s: float
    east_m: float
    north_m: float
    east_m_s: float = 0.0


class Observer:
    """The ground station's view of the vehicle, pumped on a thread; also sends the operator's commands.

    Args:
        port: the GCS port the SITL sends to.
    """

    def __init__(self, port: int) -> None:
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common"
        )
        self._lock = threading.Lock()
        self.mode = ""
        self.armed = False
        self.landed_state = 0
        self.heartbeat_t = -math.inf
        self.time_boot_s = math.nan
        self.modes: list[tuple[float, str, bool]] = []  # (t, mode, armed) on every change
        self.onboard_texts: list[tuple[float, str]] = []
        self.onboard_phase = ""  # from the runtime's last "phase NAME: why" STATUSTEXT (one may be lost)
        self.autopilot_texts: list[tuple[float, str]] = []
        self.named: dict[str, float] = {}
        self.named_changes: list[tuple[float, str, float]] = []
        self.samples: list[Sample] = []
        self.tilts: list[tuple[float, float]] = []  # (t, tilt deg)
        self.acks: list[tuple[float, int, int, int]] = []  # (t, command, result, source component)
        # (t, autopilot boot time s) a few times a second: how fast the SITL's clock runs against ours.
        self.boot_clock: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-observer", daemon=True)
        self._thread.start()

    def _quiet_streams(self) -> None:
        """Asks for only what the checks use, at 20 Hz: the 50 Hz SITL extras cost a loaded 2-core machine."""
        for msg_id, interval_us in ((32, 50_000), (30, 50_000), (33, -1), (31, -1), (83, -1), (36, -1)):
            self.conn.mav.command_long_send(1, 1, 511, 0, msg_id, interval_us, 0, 0, 0, 0, 0)

    def _run(self) -> None:
        next_quiet = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_quiet and self.heartbeat_t > now - 2.0:
                # Again every few seconds: a restarted autopilot has forgotten the request.
                self._quiet_streams()
                next_quiet = now + 3.0
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except Exception:  # a malformed frame or a closed socket: keep watching until stopped
                continue
            if msg is None:
                continue
            self._handle(msg, time.monotonic())

    def _handle(self, msg: Any, t: float) -> None:
        kind = msg.get_type()
        comp = msg.get_srcComponent()
        with self._lock:
            if hasattr(msg, "time_boot_ms") and comp == 1:
                self.time_boot_s = msg.time_boot_ms * 1e-3
                if not self.boot_clock or t - self.boot_clock[-1][0] >= 0.25:
                    self.boot_clock.append((t, self.time_boot_s))
            if kind == "HEARTBEAT" and comp == 1:
                mode, armed = px4_mode_name(msg.custom_mode), bool(msg.base_mode & 128)
                if (mode, armed) != (self.mode, self.armed):
                    self.modes.append((t, mode, armed))
                self.mode, self.armed, self.heartbeat_t = mode, armed, t
            elif kind == "EXTENDED_SYS_STATE" and comp == 1:
                self.landed_state = int(msg.landed_state)
            elif kind == "LOCAL_POSITION_NED" and comp == 1:
                speed = math.sqrt(msg.vx**2 + msg.vy**2 + msg.vz**2)
                self.samples.append(Sample(t, -msg.z, speed, msg.y, msg.x, msg.vy))
            elif kind == "ATTITUDE" and comp == 1:
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(msg.roll) * math.cos(msg.pitch)))))
                self.tilts.append((t, tilt))
            elif kind == "STATUSTEXT":
                (self.onboard_texts if comp == ONBOARD_COMPID else self.autopilot_texts).append((t, msg.text))
                if comp == ONBOARD_COMPID and msg.text.startswith("phase "):
                    self.onboard_phase = msg.text[6:].split(":", 1)[0].strip()
            elif kind == "NAMED_VALUE_FLOAT" and comp == ONBOARD_COMPID:
                name = msg.name if isinstance(msg.name, str) else msg.name.decode()
                name = name.rstrip("\x00")
                if self.named.get(name) != msg.value:
                    self.named_changes.append((t, name, float(msg.value)))
                self.named[name] = float(msg.value)
            elif kind == "COMMAND_ACK":
                self.acks.append((t, int(msg.command), int(msg.result), comp))

    # --- queries ------------------------------------------------------------------------------------------

    def first_text(self, pattern: str, since: float, onboard: bool = True) -> float | None:
        """Time of the first STATUSTEXT matching ``pattern`` (regex) at or after ``since``."""
        rx = re.compile(pattern)
        with self._lock:
            texts = list(self.onboard_texts if onboard else self.autopilot_texts)
        return next((t for t, text in texts if t >= since and rx.search(text)), None)

    def first_mode(self, modes: tuple[str, ...], since: float) -> float | None:
        """Time the autopilot's HEARTBEAT first reported one of ``modes`` at or after ``since``."""
        with self._lock:
            changes = list(self.modes)
            current = (self.mode, self.heartbeat_t)
        hit = next((t for t, m, _ in changes if t >= since and m in modes), None)
        if hit is None and current[0] in modes and current[1] >= since:
            # Already in that mode before ``since``: the first heartbeat after it confirms it.
            return current[1]
        return hit

    def first_named_increase(self, name: str, since: float) -> float | None:
        """Time a NAMED_VALUE_FLOAT counter first rose above its value at ``since``."""
        with self._lock:
            changes = list(self.named_changes)
        before = [v for t, n, v in changes if n == name and t < since]
        base = before[-1] if before else 0.0
        return next((t for t, n, v in changes if n == name and t >= since and v > base), None)

    def counter(self, name: str) -> float:
        """Latest value of an onboard NAMED_VALUE_FLOAT (NaN if never seen)."""
        with self._lock:
            return self.named.get(name, math.nan)

    def window(self, t0: float, t1: float) -> tuple[list[Sample], list[float]]:
        """Kinematic samples and tilts (deg) seen between ``t0`` and ``t1``."""
        with self._lock:
            samples = [s for s in self.samples if t0 <= s.t <= t1]
            tilts = [v for t, v in self.tilts if t0 <= t <= t1]
        return samples, tilts

    def realtime_factor(self, t0: float, t1: float) -> float | None:
        """Autopilot (SITL) seconds per local second between ``t0`` and ``t1``; None under 2 s of data.

        The onboard estimator maps the autopilot's clock to its own assuming both run at the same rate
        (onboard/estimation.py); a SITL that falls behind real time on a loaded machine makes every sample
        look older than it is, so this figure says whether a run tested the product or the machine.
        """
        with self._lock:
            pts = [(t, b) for t, b in self.boot_clock if t0 <= t <= t1]
        # Only the last boot: a restarted autopilot's clock starts again from zero.
        for i in range(len(pts) - 1, 0, -1):
            if pts[i][1] < pts[i - 1][1]:
                pts = pts[i:]
                break
        if len(pts) < 2 or pts[-1][0] - pts[0][0] < 2.0:
            return None
        return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0])

    def peak_tilt(self, t0: float, t1: float) -> tuple[float, float] | None:
        """(time, tilt deg) of the largest tilt seen between ``t0`` and ``t1``."""
        with self._lock:
            return max(((t, v) for t, v in self.tilts if t0 <= t <= t1), key=lambda tv: tv[1], default=None)

    def mode_at(self, t: float) -> str:
        """The autopilot mode the HEARTBEATs reported at time ``t`` ("" before the first)."""
        with self._lock:
            return next((m for tm, m, _ in reversed(self.modes) if tm <= t), "")

    def latest(self) -> Sample | None:
        """The newest kinematic sample."""
        with self._lock:
            return self.samples[-1] if self.samples else None

    def wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Polls ``predicate`` every 20 ms for at most ``timeout_s``; returns whether it held."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.02)
        return predicate()

    # --- the operator -------------------------------------------------------------------------------------

    def set_mode(self, main: int, sub: int = 0) -> None:
        """DO_SET_MODE to the autopilot, as QGroundControl sends it."""
        self.conn.mav.command_long_send(1, 1, 176, 0, 1 | (128 if self.armed else 0), main, sub, 0, 0, 0, 0)

    def command_onboard(self, command: int, *params: float) -> None:
        """COMMAND_LONG to the onboard computer (PX4 forwards it from the GCS link)."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.conn.mav.command_long_send(1, ONBOARD_COMPID, command, 0, *p)

    def close(self) -> None:
        """Stops the thread and closes the socket."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


@dataclass
class SimRun:
    """One ``latentpilot-sim`` process, where its log goes and where it writes its summary at shutdown."""

    proc: subprocess.Popen[bytes]
    log: Path
    summary: Path
    started_boot_offset_s: float = 0.0
    up_t: float = math.nan  # local time of its first HEARTBEAT on the GCS link


@dataclass
class StackConfig:
    """What the stack flies.

    Attributes:
        world: simulator world kind.
        seed: world and noise seed.
        goals: the long mission the in-flight scenarios interrupt ("x,y,z;..." ENU m from home).
        out: where logs, models and summaries go.
        sim_nice: scheduling priority of the SITL where permitted (niceness increment on top of the
            campaign's, and the nice value of its session's autogroup). The SITL stands for hardware
            (autopilot, airframe, sensor) that never waits for a busy computer, and the onboard clock mapping
            assumes it keeps real time.
        onboard_nice: nice value of each onboard runtime's session autogroup, where permitted (its threads
            inherit the campaign's niceness): on a vehicle it has a computer of its own.
    """

    world: str = "pillar"
    seed: int = 0
    goals: str = ";".join(["6,0,1.5;-6,0,1.5"] * 30)
    out: Path = field(default_factory=lambda: Path("out/faults"))
    sim_nice: int = -5
    onboard_nice: int = -5


def set_autogroup_nice(pid: int, nice: int) -> bool:
    """Sets the nice value of the scheduler autogroup of ``pid``'s session; True when it took.

    With ``kernel.sched_autogroup_enabled`` (the default of most distributions) CPU time is shared between
    sessions first, and a process's own niceness only counts inside its session: every process ``spawn``
    starts is a session of its own, so this is what gives it a larger share of a busy machine.
    """
    try:
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")
    except OSError:  # no autogroups, not permitted, or the process is gone
        return False
    return True


def autogroup_nice(pid: int) -> int | None:
    """The nice value of ``pid``'s autogroup ("/autogroup-N nice V"), None without autogroups."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None


def may_raise_priority() -> bool:
    """True when this process may lower niceness (root or CAP_SYS_NICE): probed, then put back."""
    before = os.getpriority(os.PRIO_PROCESS, 0)
    if before <= -20:
        return False
    try:
        os.setpriority(os.PRIO_PROCESS, 0, before - 1)
    except PermissionError:
        return False
    os.setpriority(os.PRIO_PROCESS, 0, before)
    return True


class Stack:
    """Starts, restarts and stops the processes and owns the proxies and the observer."""

    def __init__(self, config: StackConfig) -> None:
        self.config = config
        out = config.out
        out.mkdir(parents=True, exist_ok=True)
        ports = free_udp_ports(7)
        self.port_mav_near, self.port_onboard, self.port_sim_bind = ports[0], ports[1], ports[2]
        self.port_gcs, self.port_gcs_bind, self.port_lidar_near, self.port_lidar_far = ports[3:7]
        self.metadata = out / "os1_metadata.json"
        self.encoder, self.agent = out / "encoder.onnx", out / "agent.onnx"
        self.map_file = out / "map.json"
        self.sims: list[SimRun] = []
        self.onboards: list[tuple[subprocess.Popen[bytes], Path, Path]] = []
        self._exits_reported: set[int] = set()
        self.mav = UdpFaultProxy(self.port_mav_near, self.port_onboard, name="mavlink", seed=1)
        self.lidar = UdpFaultProxy(self.port_lidar_near, self.port_lidar_far, name="lidar", seed=2)
        self.observer = Observer(self.port_gcs)
        self._build_models_and_map()

    # --- files --------------------------------------------------------------------------------------------

    def _build_models_and_map(self) -> None:
        from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
        from sim_bridge.worlds import make_world

        build_test_encoder(self.encoder)
        build_go_to_goal_agent(self.agent, a_max_m_s2=3.0)
        world = make_world(self.config.world, self.config.seed)
        # Home is the spawn on the floor: goals are metres from there (the autopilot's local frame).
        hx, hy = world.default_spawn_enu_m[0], world.default_spawn_enu_m[1]
        lo, hi = world.interior_min_enu_m, world.interior_max_enu_m
        margin = 0.5
        keep_out = []
        for prim in world.obstacles:
            bmin, bmax = _aabb(prim)
            keep_out.append(
                {
                    "name": str(getattr(prim, "name", "obstacle")),
                    "min_enu_m": [bmin[0] - hx - margin, bmin[1] - hy - margin, max(0.0, bmin[2] - margin)],
                    "max_enu_m": [bmax[0] - hx + margin, bmax[1] - hy + margin, bmax[2] + margin],
                }
            )
        doc = {
            "bounds_enu_m": [
                [lo[0] - hx + margin, lo[1] - hy + margin, lo[2] + margin],
                [hi[0] - hx - margin, hi[1] - hy - margin, hi[2] - margin],
            ],
            "keep_out": keep_out,
        }
        self.map_file.write_text(json.dumps(doc, indent=2))
        self.world = world

    # --- the simulator ------------------------------------------------------------------------------------

    def start_sim(self, timeout_s: float = 60.0) -> SimRun:
        """Starts ``latentpilot-sim`` and waits (bounded) for its first HEARTBEAT on the GCS link."""
        n = len(self.sims)
        log, summary = self.config.out / f"sitl_{n}.log", self.config.out / f"sitl_{n}_summary.json"
        summary.unlink(missing_ok=True)
        launch = SimLaunch(
            world=self.config.world,
            seed=self.config.seed,
            onboard_port=self.port_mav_near,
            onboard_bind_port=self.port_sim_bind,
            gcs_port=self.port_gcs,
            gcs_bind_port=self.port_gcs_bind,
            lidar_port=self.port_lidar_near,
            metadata=self.metadata,
            summary_json=summary,
            nice=self.config.sim_nice if self.config.sim_nice and may_raise_priority() else 0,
        )
        since = time.monotonic()
        run = SimRun(launch.start(log), log, summary)
        if self.config.sim_nice:
            set_autogroup_nice(run.proc.pid, 2 * self.config.sim_nice)
        self.sims.append(run)
        ok = self.observer.wait(
            lambda: self.observer.heartbeat_t > since or run.proc.poll() is not None, timeout_s
        )
        if not ok or run.proc.poll() is not None:
            raise RuntimeError(f"the SITL did not come up (log {log}): {log.read_text()[-2000:]}")
        run.up_t = self.observer.heartbeat_t
        return run

    def stop_sim(self, run: SimRun | None = None) -> None:
        """Stops a simulator (SIGTERM: it logs its collisions on the way down)."""
        run = run or self.sims[-1]
        stop_process(run.proc)

    def collisions(self) -> list[tuple[int, float, str]]:
        """(sim index, sim time, geom) of every collision in the stopped simulators' summaries."""
        out = []
        for i, run in enumerate(self.sims):
            summary = sim_summary_or_none(run.summary)
            for c in summary.collisions if summary is not None else ():
                out.append((i, c.t_s, c.geom))
        return out

    def sim_logged_counts(self) -> list[int | None]:
        """The collision count of each simulator's summary (None if it did not shut down cleanly yet)."""
        summaries = [sim_summary_or_none(run.summary) for run in self.sims]
        return [None if s is None else s.collision_count for s in summaries]

    # --- the onboard runtime ------------------------------------------------------------------------------

    def onboard_launch(
        self,
        *,
        goals: str | None = None,
        encoder: Path | None = None,
        agent: Path | None = None,
        decoder: Path | None = None,
        metadata: Path | None = None,
        extra: tuple[str, ...] = (),
        summary: Path | None = None,
    ) -> OnboardLaunch:
        """The ``latentpilot-onboard`` process of this stack (the defaults fly the long mission)."""
        return OnboardLaunch(
            autopilot=f"udpin:127.0.0.1:{self.port_onboard}",
            lidar_host="127.0.0.1",
            lidar_port=self.port_lidar_far,
            lidar_metadata=metadata or self.metadata,
            encoder=encoder or self.encoder,
            agent=agent or self.agent,
            decoder=decoder,
            goals=goals or self.config.goals,
            map=self.map_file,
            no_land=True,
            summary_json=summary or self.config.out / f"onboard_{len(self.onboards)}.json",
            extra=extra,
        )

    def start_onboard(self, launch: OnboardLaunch | None = None) -> subprocess.Popen[bytes]:
        """Starts an onboard runtime (its own process group), logging to out/onboard_N.log."""
        n = len(self.onboards)
        launch = launch or self.onboard_launch()
        assert launch.summary_json is not None  # the stack's launches always ask for one
        log = self.config.out / f"onboard_{n}.log"
        proc = launch.start(log)
        if self.config.onboard_nice:
            set_autogroup_nice(proc.pid, self.config.onboard_nice)
        self.onboards.append((proc, log, launch.summary_json))
        return proc

    @property
    def onboard(self) -> subprocess.Popen[bytes] | None:
        """The newest onboard process, if it is still running."""
        if not self.onboards:
            return None
        proc = self.onboards[-1][0]
        return proc if proc.poll() is None else None

    def kill_onboard(self) -> None:
        """SIGKILLs the newest onboard process (a crash: no summary, no goodbye)."""
        proc = self.onboard
        if proc is not None:
            proc.kill()
            proc.wait(10)

    def onboard_exit_reasons(self) -> list[str]:
        """Why the onboard runtimes that ended since the last call ended (their "onboard down" log line)."""
        reasons = []
        for i, (proc, log, _) in enumerate(self.onboards):
            if i in self._exits_reported or proc.poll() is None:
                continue
            self._exits_reported.add(i)
            text = log.read_text(errors="replace") if log.exists() else ""
            lines = [ln for ln in text.splitlines() if "onboard down:" in ln]
            reason = lines[-1].split("onboard down: ", 1)[1] if lines else f"exit code {proc.returncode}"
            reasons.append(f"#{i}: {reason[:160]}")
        return reasons

    def stop_onboard(self) -> None:
        """Stops the newest onboard process cleanly (it writes its summary)."""
        if self.onboards:
            stop_process(self.onboards[-1][0])

    # --- the flight ---------------------------------------------------------------------------------------

    def ensure_mission(self, timeout_s: float = 60.0) -> bool:
        """Gets the vehicle flying the mission in Offboard and under way; the operator's part included.

        Starts an onboard runtime if none runs; if the vehicle hovers in Hold (after a failsafe), switches it
        to Offboard once the runtime streams again (the switch is refused until then, and retried). Not while
        the runtime is in its own start-up (arming, takeoff, entering Offboard): it switches by itself then,
        and an operator does not take that over.
        """
        obs = self.observer
        if self.onboard is None:
            self.start_onboard()
        deadline = time.monotonic() + timeout_s
        last_switch = -math.inf
        while time.monotonic() < deadline:
            if self.onboard is None:
                return False
            airborne = obs.armed and obs.landed_state == 2
            if obs.mode == "OFFBOARD":
                s = obs.latest()
                if s is not None and s.speed_m_s > 0.5:
                    return True
            elif (
                airborne
                and obs.mode == "AUTO.LOITER"
                and obs.onboard_phase not in _ONBOARD_STARTUP_PHASES
                and time.monotonic() - last_switch > 1.0
            ):
                obs.set_mode(*PX4_MODES["OFFBOARD"])
                last_switch = time.monotonic()
            time.sleep(0.05)
        return False

    def close(self) -> None:
        """Stops every process, the proxies and the observer."""
        for proc, _, _ in reversed(self.onboards):
            stop_process(proc)
        for run in reversed(self.sims):
            stop_process(run.proc)
        self.observer.close()
        self.mav.close()
        self.lidar.close()


def _aabb(prim: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Axis-aligned bounds of a world obstacle (Box, Cylinder or Sphere of ``sim_bridge.worlds``)."""
    c = tuple(float(v) for v in prim.center_enu_m)
    if hasattr(prim, "half_size_m"):
        he = prim.half_size_m
        r = math.hypot(he[0], he[1])  # a yawed box stays inside its circumscribed square
        return (c[0] - r, c[1] - r, c[2] - he[2]), (c[0] + r, c[1] + r, c[2] + he[2])
    r = float(prim.radius_m)
    hh = float(getattr(prim, "half_height_m", r))
    return (c[0] - r, c[1] - r, c[2] - hh), (c[0] + r, c[1] + r, c[2] + hh)
