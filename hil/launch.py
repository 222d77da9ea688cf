"""How the loop harnesses start the simulator and the onboard runtime: typed launch specs.

``SimLaunch`` is one ``latentpilot-sim`` process (``python -m sim_bridge.server``), ``OnboardLaunch`` one
``latentpilot-onboard`` process (``python -m onboard.cli``). Each is a frozen dataclass whose fields are the
command-line settings the harnesses use; ``argv()`` is the command line, with the ``hil.pin`` launcher in front
when the spec asks for cores or a niceness, and any further launcher (``ip netns exec NAME``) before that.
A field left at None leaves its flag out, so the program's own default applies. Flags the specs do not
model go in ``extra`` verbatim.

Both programs are started as ``python -m MODULE`` with this interpreter (not their console scripts), so a
harness runs the code of the tree it was started from, and ``argv[1:3] == ["-m", MODULE]`` identifies them.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from hil.pin import pin_command
from hil.procs import spawn
from onboard import deployed
from sim_bridge.summary import SimSummary, read_sim_summary

SIM_MODULE = "sim_bridge.server"
"""``latentpilot-sim``."""
ONBOARD_MODULE = "onboard.cli"
"""``latentpilot-onboard``."""
SIM_PORT_NAMES = ("onboard", "onboard_bind", "gcs", "gcs_bind", "lidar")
"""The simulator's UDP ports, as the harnesses' port dicts name them (``SimLaunch.with_ports``)."""


def _opt(flag: str, value: object) -> list[str]:
    """``[flag, value]``, or ``[flag=value]`` when the value starts with a minus (argparse would take it for
    a flag: a negative coordinate)."""
    text = str(value)
    return [f"{flag}={text}"] if text.startswith("-") else [flag, text]


def _num(value: float) -> str:
    """A float as Python spells it (the shortest text that parses back to the same value)."""
    return repr(float(value))


def _wrap(command: list[str], cores: Sequence[int] | None, nice: int, launcher: Sequence[str]) -> list[str]:
    if cores is not None or nice:
        command = pin_command(cores, command, nice)
    return [*launcher, *command]


@dataclass(frozen=True)
class SimLaunch:
    """One ``latentpilot-sim`` process.

    Attributes:
        world: world kind (``--world``).
        seed: world and noise seed (``--seed``).
        spawn_xy_m: home, ENU m (``--spawn``; None: the world's spawn).
        yaw_deg: initial heading, deg from east, CCW (``--yaw-deg``).
        params: PX4 parameter overrides at boot, ``NAME=VALUE`` each (``--param``, repeated).
        metadata: where the Ouster sensor metadata JSON is written (``--metadata``).
        summary_json: where the run summary is written at shutdown (``--summary-json``;
            ``sim_bridge.summary.read_sim_summary`` reads it).
        host: address the MAVLink links bind to, and the default destination (``--host``).
        onboard_host: where the onboard link speaks first (``--onboard-host``).
        gcs_host: where the GCS link speaks first (``--gcs-host``).
        lidar_host: LiDAR destination (``--lidar-host``).
        onboard_port: onboard/API link remote port (``--onboard-port``).
        onboard_bind_port: onboard link local port (``--onboard-bind-port``).
        gcs_port: GCS link remote port (``--gcs-port``).
        gcs_bind_port: GCS link local port (``--gcs-bind-port``).
        lidar_port: LiDAR UDP destination port (``--lidar-port``).
        onboard_serial: ``DEVICE[,BAUD]``: the onboard link on a serial line (``--onboard-serial``).
        no_lidar: run without the LiDAR (``--no-lidar``).
        extra: further arguments, verbatim, after the ones above.
        cores: CPU cores to pin the process to (``hil.pin``; None: not pinned).
        nice: niceness increment (``hil.pin``; negative needs root or CAP_SYS_NICE).
        launcher: command prefix before everything (``ip netns exec NAME``).
        python: the interpreter.
    """

    MODULE: ClassVar[str] = SIM_MODULE

    world: str = "empty"
    seed: int = 0
    spawn_xy_m: tuple[float, float] | None = None
    yaw_deg: float | None = None
    params: tuple[str, ...] = ()
    metadata: Path | None = None
    summary_json: Path | None = None
    host: str | None = None
    onboard_host: str | None = None
    gcs_host: str | None = None
    lidar_host: str | None = None
    onboard_port: int | None = None
    onboard_bind_port: int | None = None
    gcs_port: int | None = None
    gcs_bind_port: int | None = None
    lidar_port: int | None = None
    onboard_serial: str | None = None
    no_lidar: bool = False
    extra: tuple[str, ...] = ()
    cores: tuple[int, ...] | None = None
    nice: int = 0
    launcher: tuple[str, ...] = ()
    python: str = field(default=sys.executable)

    def with_ports(self, ports: Mapping[str, int]) -> SimLaunch:
        """A copy with the ports of ``ports`` (keys of ``SIM_PORT_NAMES``; others are an error)."""
        unknown = set(ports) - set(SIM_PORT_NAMES)
        if unknown:
            raise ValueError(f"unknown simulator ports {sorted(unknown)} (known: {list(SIM_PORT_NAMES)})")
        return dataclasses.replace(
            self,
            onboard_port=ports.get("onboard", self.onboard_port),
            onboard_bind_port=ports.get("onboard_bind", self.onboard_bind_port),
            gcs_port=ports.get("gcs", self.gcs_port),
            gcs_bind_port=ports.get("gcs_bind", self.gcs_bind_port),
            lidar_port=ports.get("lidar", self.lidar_port),
        )

    def args(self) -> list[str]:
        """The program's arguments (without the interpreter and the launchers)."""
        a = ["--world", self.world, "--seed", str(self.seed)]
        if self.spawn_xy_m is not None:
            a += _opt("--spawn", f"{_num(self.spawn_xy_m[0])},{_num(self.spawn_xy_m[1])}")
        if self.yaw_deg is not None:
            a += _opt("--yaw-deg", _num(self.yaw_deg))
        for param in self.params:
            a += ["--param", param]
        for flag, path in (("--metadata", self.metadata), ("--summary-json", self.summary_json)):
            if path is not None:
                a += [flag, str(path)]
        for flag, value in (
            ("--host", self.host),
            ("--onboard-host", self.onboard_host),
            ("--gcs-host", self.gcs_host),
            ("--lidar-host", self.lidar_host),
            ("--onboard-port", self.onboard_port),
            ("--onboard-bind-port", self.onboard_bind_port),
            ("--gcs-port", self.gcs_port),
            ("--gcs-bind-port", self.gcs_bind_port),
            ("--lidar-port", self.lidar_port),
            ("--onboard-serial", self.onboard_serial),
        ):
            if value is not None:
                a += [flag, str(value)]
        if self.no_lidar:
            a.append("--no-lidar")
        return [*a, *self.extra]

    def argv(self) -> list[str]:
        """The whole command line: launchers, ``hil.pin`` where asked for, ``python -m sim_bridge.server``."""
        return _wrap([self.python, "-m", self.MODULE, *self.args()], self.cores, self.nice, self.launcher)

    def start(self, log_path: Path | None) -> subprocess.Popen[bytes]:
        """Starts the process in its own process group, output to ``log_path`` (``hil.procs.spawn``)."""
        return spawn(self.argv(), log_path)


@dataclass(frozen=True)
class OnboardLaunch:
    """One ``latentpilot-onboard`` process.

    Attributes:
        lidar_metadata: Ouster sensor metadata JSON (``--lidar-metadata``).
        goals: the mission, ENU metres from home, ``x,y,z;x,y,z`` (``--goals``).
        autopilot: pymavlink URL of the autopilot (``--autopilot``; None: the runtime's default).
        lidar_host: local address the LiDAR packets arrive on (``--lidar-host``).
        lidar_port: LiDAR UDP port (``--lidar-port``).
        lidar_clock: "own" or "autopilot" (``--lidar-clock``; "autopilot" for the SITL's packets).
        encoder: encoder.onnx (``--encoder``; None: the shipped one).
        agent: agent.onnx (``--agent``; None: the shipped one).
        decoder: decoder.onnx, checked against the others (``--decoder``).
        map: map file (``--map``).
        reach_radius_m: a goal counts as reached within this, m (``--reach-radius``).
        no_land: hold at the last goal instead of landing (``--no-land``).
        threads: onnxruntime intra-op threads per model (``--threads``).
        rate_hz: control tick rate, Hz (``--rate``; None: the agent contract's).
        collision_guard: False adds ``--no-collision-guard``.
        progress_recovery: False adds ``--no-progress-recovery``.
        record: flight recording to write (``--record``).
        summary_json: where the run summary is written (``--summary-json``).
        duration_s: give up after this many seconds (``--duration``).
        extra: further arguments, verbatim, after the ones above.
        cores: CPU cores to pin the process to (``hil.pin``; None: not pinned).
        nice: niceness increment (``hil.pin``).
        launcher: command prefix before everything (``ip netns exec NAME``).
        python: the interpreter.
    """

    MODULE: ClassVar[str] = ONBOARD_MODULE

    lidar_metadata: Path
    goals: str
    autopilot: str | None = None
    lidar_host: str | None = None
    lidar_port: int | None = None
    lidar_clock: str | None = "autopilot"
    encoder: Path | None = None
    agent: Path | None = None
    decoder: Path | None = None
    map: Path | None = None
    reach_radius_m: float | None = None
    no_land: bool = False
    threads: int | None = None
    rate_hz: float | None = None
    collision_guard: bool = deployed.COLLISION_GUARD
    progress_recovery: bool = deployed.PROGRESS_RECOVERY
    record: Path | None = None
    summary_json: Path | None = None
    duration_s: float | None = None
    extra: tuple[str, ...] = ()
    cores: tuple[int, ...] | None = None
    nice: int = 0
    launcher: tuple[str, ...] = ()
    python: str = field(default=sys.executable)

    def args(self) -> list[str]:
        """The program's arguments (without the interpreter and the launchers)."""
        a: list[str] = []
        for flag, value in (
            ("--autopilot", self.autopilot),
            ("--lidar-host", self.lidar_host),
            ("--lidar-port", self.lidar_port),
            ("--lidar-metadata", self.lidar_metadata),
            ("--lidar-clock", self.lidar_clock),
            ("--encoder", self.encoder),
            ("--agent", self.agent),
            ("--decoder", self.decoder),
        ):
            if value is not None:
                a += [flag, str(value)]
        a += _opt("--goals", self.goals)
        if self.map is not None:
            a += ["--map", str(self.map)]
        if self.reach_radius_m is not None:
            a += ["--reach-radius", _num(self.reach_radius_m)]
        if self.no_land:
            a.append("--no-land")
        if self.threads is not None:
            a += ["--threads", str(self.threads)]
        if self.rate_hz is not None:
            a += ["--rate", _num(self.rate_hz)]
        if not self.collision_guard:
            a.append("--no-collision-guard")
        if not self.progress_recovery:
            a.append("--no-progress-recovery")
        if self.record is not None:
            a += ["--record", str(self.record)]
        if self.summary_json is not None:
            a += ["--summary-json", str(self.summary_json)]
        if self.duration_s is not None:
            a += ["--duration", _num(self.duration_s)]
        return [*a, *self.extra]

    def argv(self) -> list[str]:
        """The whole command line: launchers, ``hil.pin`` where asked for, ``python -m onboard.cli``."""
        return _wrap([self.python, "-m", self.MODULE, *self.args()], self.cores, self.nice, self.launcher)

    def start(self, log_path: Path | None) -> subprocess.Popen[bytes]:
        """Starts the process in its own process group, output to ``log_path`` (``hil.procs.spawn``)."""
        return spawn(self.argv(), log_path)


def sim_summary_or_none(path: Path | None) -> SimSummary | None:
    """The simulator's summary at ``path``, or None when there is none to read (it did not shut down cleanly).

    A summary that exists but does not parse is an error of the simulator, not of the run, and raises.
    """
    if path is None or not path.exists():
        return None
    return read_sim_summary(path)
