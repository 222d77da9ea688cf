"""``latentpilot-hil``: hardware in the loop on one machine, as the vehicle's two computers would be wired.

The simulator (``latentpilot-sim``) runs on the host as the flight controller and the OS1. The onboard runtime
(``latentpilot-onboard``) runs as on a companion computer: pinned to its own cores (``hil.pin``: CPU affinity
plus thread-pool sizes), and by default inside its own network namespace joined to the host by a veth pair
(``hil.netns``), so every MAVLink and LiDAR packet crosses a network interface. MAVLink goes over UDP across
that link, or over a serial line (``--link serial``: a pty null-modem, ``hil.pty_bridge``, paced to the baud
rate); the LiDAR is always UDP. Inside the namespace the onboard command is the one a companion computer
runs against a real PX4 and OS1: PX4's API port 14540 and Ouster's 7502, no addresses to configure.

    latentpilot-hil --cores 1 --goals "6,0,1.5"                       # netns + UDP MAVLink
    latentpilot-hil --link serial --baud 921600 --no-netns            # MAVLink over a pty pair
    latentpilot-hil --cleanup                                         # remove what a killed run left

Every process, the namespace, the veth pair and the ptys are removed on exit, on Ctrl-C and on SIGTERM. The
run's figures (the onboard summary, the cores each onboard thread was allowed, the bytes across the veth or
the serial line, collisions) go to a table and ``--json``; exit 0 when the mission completed without collision.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Literal

from configflags import add_config_flags, config_from_args, flag
from hil.launch import OnboardLaunch, SimLaunch
from hil.pin import parse_cores
from hil.procs import free_udp_ports, stop_process
from hil.sim_demo import prepare_models, sim_collision_count

if TYPE_CHECKING:
    from hil.netns import VethNamespace
    from hil.pty_bridge import PtyBridge

# PX4 SITL's and Ouster's default ports: inside a namespace of its own the onboard side can always use them.
PX4_PORTS = {"onboard": 14540, "onboard_bind": 14580, "gcs": 14550, "gcs_bind": 18570, "lidar": 7502}
_METADATA_TIMEOUT_S = 60.0
# The onboard runtime loads its models and may compile numba kernels before it gives up on --duration.
_ONBOARD_GRACE_S = 60.0
_TEARDOWN_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _cores_flag(text: str) -> list[int]:
    """``--cores`` / ``--sitl-cores``: ``parse_cores``, its reason in argparse's one-line error."""
    try:
        return parse_cores(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass
class HilConfig:
    """One HIL run (``latentpilot-hil``'s flags, but ``--json`` and ``--cleanup``).

    Attributes:
        out: directory for logs, models, the metadata, the summary and the report.
        link: MAVLink transport between the simulator and the onboard runtime.
        netns: run the onboard runtime in its own network namespace behind a veth pair (needs root).
        cores: CPU cores the onboard runtime is pinned to, '1' or '0,1' (by default the last two usable).
        sitl_cores: cores for the simulator (None: not pinned).
        nice: niceness increment of the simulator and the runtime (negative needs root): real-time
            processes on a machine shared with batch jobs (e.g. -5), so that the stand-in for hardware keeps time.
        baud: serial line rate, bit/s (link "serial").
        world: simulator world kind.
        seed: world seed.
        goals: the mission, ENU metres from home, 'x,y,z;x,y,z'.
        land: land at the last goal (``--no-land``: hover there instead).
        duration_s: the onboard runtime's time limit (its --duration), s.
        free_ports: without a namespace, use OS-assigned free loopback ports instead of PX4's defaults.
        gcs_port: host UDP port the simulator's GCS link sends to (a ground station may listen).
        encoder: encoder model (None: the shipped one, else a test double).
        agent: agent model (None: shipped, else the analytic test agent).
        decoder: decoder model (None: shipped or test double).
        onboard_args: extra arguments for ``latentpilot-onboard`` (``--onboard-arg``, repeatable).
        attach: a running simulator to fly against instead of starting one: keys "autopilot" (pymavlink
            URL), "lidar_port" and "metadata" (path). Only without a namespace.
    """

    out: Path = Path("out/hil")
    link: Literal["udp", "serial"] = "udp"
    netns: bool = True
    cores: list[int] = field(
        default_factory=lambda: default_cores(), metadata=flag(parse=_cores_flag, metavar="CORES")
    )
    sitl_cores: list[int] | None = field(default=None, metadata=flag(parse=_cores_flag, metavar="CORES"))
    nice: int = 0
    baud: int = 921600
    world: str = "empty"
    seed: int = 0
    goals: str = "6,0,1.5"
    land: bool = True
    duration_s: float = field(default=120.0, metadata=flag(name="--duration"))
    free_ports: bool = False
    gcs_port: int = 14550
    encoder: Path | None = None
    agent: Path | None = None
    decoder: Path | None = None
    onboard_args: list[str] = field(default_factory=list, metadata=flag(skip=True))
    attach: dict[str, Any] | None = field(default=None, metadata=flag(skip=True))

    def validate(self) -> None:
        """Raises ValueError on a contradictory or out-of-range configuration."""
        if self.link not in ("udp", "serial"):
            raise ValueError(f"link must be 'udp' or 'serial', got {self.link!r}")
        if self.baud <= 0:
            raise ValueError(f"baud must be positive, got {self.baud}")
        if not self.duration_s > 0:
            raise ValueError(f"duration must be positive, got {self.duration_s}")
        if not self.cores:
            raise ValueError("no cores given for the onboard runtime")
        if self.attach is not None:
            if self.netns or self.link != "udp":
                raise ValueError("attaching to a running simulator works without --netns and over UDP only")
            missing = {"autopilot", "lidar_port", "metadata"} - set(self.attach)
            if missing:
                raise ValueError(f"attach needs {sorted(missing)}")


@dataclass
class HilResult:
    """What a HIL run did; ``ok`` when the mission completed without collision."""

    ok: bool = False
    reason: str = ""
    link: str = ""
    netns: dict[str, str] | None = None
    onboard_exit_code: int | None = None
    onboard_cores: list[int] = field(default_factory=list)
    # Every thread of the onboard process seen during the run, and the cores each was allowed to use.
    onboard_threads_seen: int = 0
    onboard_thread_cores: list[list[int]] = field(default_factory=list)
    onboard_in_own_netns: bool | None = None
    veth_bytes_host_rx_tx: tuple[int, int] | None = None
    serial_bytes_sim_to_onboard: int | None = None
    serial_bytes_onboard_to_sim: int | None = None
    collisions: int = -1
    summary: dict[str, Any] = field(default_factory=dict)
    commands: dict[str, list[str]] = field(default_factory=dict)
    wall_s: float = 0.0


def default_cores() -> list[int]:
    """The onboard budget of the thesis (4.7.1) is 2 cores: the last two this process may use."""
    usable = sorted(os.sched_getaffinity(0))
    return usable[-2:]


def _cpu_list(text: str) -> list[int]:
    cores: list[int] = []
    for part in text.strip().split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        cores.extend(range(int(lo), int(hi or lo) + 1))
    return cores


class _ProcessWatch:
    """Samples which cores each thread of a process may run on, and its network namespace."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.threads: dict[int, list[int]] = {}
        self.netns: str | None = None

    def sample(self) -> None:
        """Records the threads alive now (after the exec into the onboard runtime only)."""
        base = Path("/proc") / str(self.pid)
        try:
            argv = (base / "cmdline").read_bytes().split(b"\0")
            if argv[1:3] != [b"-m", b"onboard.cli"]:
                return  # still a launcher (ip netns exec, hil.pin) before its exec into the runtime
            self.netns = os.readlink(base / "ns" / "net")
            for task in (base / "task").iterdir():
                status = (task / "status").read_text()
                m = re.search(r"^Cpus_allowed_list:\s*(\S+)", status, re.MULTILINE)
                if m:
                    self.threads[int(task.name)] = _cpu_list(m.group(1))
        except OSError:
            return  # the process (or a thread) ended between the reads


@contextlib.contextmanager
def _signals_raise() -> Iterator[None]:
    """Turns SIGTERM (and SIGHUP) into KeyboardInterrupt so that every ``finally`` below tears down."""

    def _raise(signum: int, _frame: FrameType | None) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    old = {s: signal.signal(s, _raise) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def run_hil(cfg: HilConfig, log: Any = print) -> HilResult:
    """Runs the simulator and the onboard runtime as configured and tears everything down.

    Args:
        cfg: the run.
        log: where progress lines go (``print`` or a logger method).

    Returns:
        The result; never raises for a failed flight (``ok`` and ``reason`` say what happened).

    Raises:
        ValueError: bad configuration.
        hil.netns.NetnsError: the namespace could not be made (no root / no iproute2).
        OSError: a pty or a file could not be created.
        KeyboardInterrupt: Ctrl-C or SIGTERM, after the teardown.
    """
    cfg.validate()
    cores = parse_cores(",".join(str(c) for c in cfg.cores))
    sitl_cores = parse_cores(",".join(str(c) for c in cfg.sitl_cores)) if cfg.sitl_cores else None
    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    res = HilResult(link=cfg.link, onboard_cores=cores)
    models = _models(cfg, out, log)
    summary_path = out / "onboard_summary.json"
    summary_path.unlink(missing_ok=True)
    procs: list[subprocess.Popen[bytes]] = []
    with contextlib.ExitStack() as stack:
        # Teardown must not be cut short by a second Ctrl-C: signals wait (blocked) from the moment the
        # children are stopped until the namespace is gone, then arrive.
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, [])
        stack.callback(signal.pthread_sigmask, signal.SIG_SETMASK, old_mask)
        ns = None
        if cfg.netns:
            from hil.netns import VethNamespace

            ns = stack.enter_context(VethNamespace())
            res.netns = asdict(ns.info)
            log(f"netns {ns.name}: host {ns.host_if} {ns.host_ip} <-> {ns.ns_if} {ns.ns_ip}")
        bridge = None
        if cfg.link == "serial":
            from hil.pty_bridge import PtyBridge

            bridge = stack.enter_context(PtyBridge(cfg.baud))
            log(f"serial line {bridge.end_a} (autopilot) <-> {bridge.end_b} (onboard) at {cfg.baud} baud")
        # Stop the children first (the ExitStack then closes the bridge and deletes the namespace).
        stack.callback(_stop_all, procs)
        target = (
            _attach_target(cfg)
            if cfg.attach is not None
            else _start_simulator(cfg, ns, bridge, procs, res, sitl_cores)
        )
        if target is None:
            return _finish(res, t_start)
        onboard_launch = _onboard_launch(cfg, target, models, cores, summary_path, ns)
        res.commands["onboard"] = onboard_launch.argv()
        log(
            f"onboard runtime on cores {cores}: {target.autopilot}, LiDAR on {target.lidar_host}:{target.lidar_port}"
        )
        onboard = onboard_launch.start(out / "onboard.log")
        procs.append(onboard)
        watch = _ProcessWatch(onboard.pid)
        _watch_flight(cfg, onboard, target.sitl, watch, res)
        res.onboard_exit_code = stop_process(onboard)
        if target.sitl is not None:
            stop_process(target.sitl)
            res.collisions = sim_collision_count(out / SIM_SUMMARY)
        if ns is not None:
            res.veth_bytes_host_rx_tx = ns.host_if_bytes()
        if bridge is not None:
            res.serial_bytes_sim_to_onboard = bridge.bytes_a_to_b
            res.serial_bytes_onboard_to_sim = bridge.bytes_b_to_a
        res.onboard_threads_seen = len(watch.threads)
        res.onboard_thread_cores = [list(c) for c in sorted({tuple(c) for c in watch.threads.values()})]
        if watch.netns is not None:
            res.onboard_in_own_netns = watch.netns != os.readlink("/proc/self/ns/net")
    _judge(cfg, res, summary_path)
    return _finish(res, t_start)


SIM_SUMMARY = "sitl_summary.json"
"""The simulator's summary (``latentpilot-sim --summary-json``), in the run's output directory."""


@dataclass(frozen=True)
class _Target:
    """What the onboard runtime flies against: the autopilot's link, the LiDAR and the simulator process."""

    autopilot: str
    lidar_host: str
    lidar_port: int
    metadata: Path
    sitl: subprocess.Popen[bytes] | None


def _models(cfg: HilConfig, out: Path, log: Any) -> tuple[Path, Path, Path | None]:
    """(encoder, agent, decoder): the configured ones, the shipped ones or test doubles for the rest."""
    if cfg.encoder and cfg.agent:
        return cfg.encoder, cfg.agent, cfg.decoder
    enc_d, agent_d, dec_d, which = prepare_models(out)
    log(f"models: {which}")
    return cfg.encoder or enc_d, cfg.agent or agent_d, cfg.decoder or dec_d


def _attach_target(cfg: HilConfig) -> _Target:
    """A running simulator (``cfg.attach``)."""
    assert cfg.attach is not None
    return _Target(
        autopilot=str(cfg.attach["autopilot"]),
        lidar_host="127.0.0.1",
        lidar_port=int(cfg.attach["lidar_port"]),
        metadata=Path(cfg.attach["metadata"]),
        sitl=None,
    )


def _start_simulator(
    cfg: HilConfig,
    ns: VethNamespace | None,
    bridge: PtyBridge | None,
    procs: list[subprocess.Popen[bytes]],
    res: HilResult,
    sitl_cores: list[int] | None,
) -> _Target | None:
    """Starts the simulator and waits for its LiDAR metadata; None (``res.reason`` set) when it did not come up."""
    out = cfg.out
    meta = out / "os1_metadata.json"
    for stale in (meta, out / SIM_SUMMARY):
        stale.unlink(missing_ok=True)
    if ns is not None:
        ports = dict(PX4_PORTS, gcs=cfg.gcs_port)
        sim_host, onboard_addr, lidar_host = ns.host_ip, ns.ns_ip, "0.0.0.0"
    else:
        ports = (
            dict(zip(PX4_PORTS, free_udp_ports(len(PX4_PORTS)), strict=True))
            if cfg.free_ports
            else dict(PX4_PORTS, gcs=cfg.gcs_port)
        )
        sim_host = onboard_addr = lidar_host = "127.0.0.1"
    launch = SimLaunch(
        world=cfg.world,
        seed=cfg.seed,
        metadata=meta,
        summary_json=out / SIM_SUMMARY,
        host=sim_host,
        onboard_host=onboard_addr,
        gcs_host="127.0.0.1",
        lidar_host=onboard_addr,
        onboard_serial=None if bridge is None else f"{bridge.end_a},{cfg.baud}",
        cores=None if sitl_cores is None else tuple(sitl_cores),
        nice=cfg.nice,
    ).with_ports(ports)
    res.commands["sitl"] = launch.argv()
    sitl = launch.start(out / "sitl.log")
    procs.append(sitl)
    deadline = time.monotonic() + _METADATA_TIMEOUT_S
    while not meta.exists() and time.monotonic() < deadline and sitl.poll() is None:
        time.sleep(0.1)
    if not meta.exists():
        res.reason = f"the simulator did not start (exit {sitl.poll()}; log {out / 'sitl.log'})"
        return None
    if bridge is not None:
        autopilot_url = f"{bridge.end_b},{cfg.baud}"
    elif ns is not None:
        autopilot_url = f"udpin:0.0.0.0:{ports['onboard']}"
    else:
        autopilot_url = f"udpin:127.0.0.1:{ports['onboard']}"
    return _Target(autopilot_url, lidar_host, ports["lidar"], meta, sitl)


def _onboard_launch(
    cfg: HilConfig,
    target: _Target,
    models: tuple[Path, Path, Path | None],
    cores: list[int],
    summary_path: Path,
    ns: VethNamespace | None,
) -> OnboardLaunch:
    """The onboard runtime, pinned to its cores (inside the namespace when there is one)."""
    enc, agent, dec = models
    return OnboardLaunch(
        autopilot=target.autopilot,
        lidar_host=target.lidar_host,
        lidar_port=target.lidar_port,
        lidar_metadata=target.metadata,
        encoder=enc,
        agent=agent,
        decoder=dec or None,
        goals=cfg.goals,
        summary_json=summary_path,
        duration_s=cfg.duration_s,
        no_land=not cfg.land,
        extra=tuple(cfg.onboard_args),
        cores=tuple(cores),
        nice=cfg.nice,
        launcher=tuple(ns.exec_prefix()) if ns is not None else (),
    )


def _watch_flight(
    cfg: HilConfig,
    onboard: subprocess.Popen[bytes],
    sitl: subprocess.Popen[bytes] | None,
    watch: _ProcessWatch,
    res: HilResult,
) -> None:
    """Samples the onboard threads until the runtime ends, the simulator dies or the time is up."""
    deadline = time.monotonic() + cfg.duration_s + _ONBOARD_GRACE_S
    while onboard.poll() is None:
        watch.sample()
        if sitl is not None and sitl.poll() is not None:
            res.reason = f"the simulator exited ({sitl.returncode}) during the flight"
            break
        if time.monotonic() > deadline:
            res.reason = (
                f"the onboard runtime did not finish within {cfg.duration_s + _ONBOARD_GRACE_S:.0f} s"
            )
            break
        with contextlib.suppress(subprocess.TimeoutExpired):
            onboard.wait(0.5)


def _judge(cfg: HilConfig, res: HilResult, summary_path: Path) -> None:
    """Reads the onboard summary and decides ``res.ok`` and ``res.reason``."""
    if summary_path.exists():
        res.summary = json.loads(summary_path.read_text())
    if not res.reason:
        res.reason = str(res.summary.get("reason", "the onboard runtime wrote no summary"))
    # Against a running simulator its collision count is not ours to read.
    no_collision = cfg.attach is not None or res.collisions == 0
    res.ok = bool(res.summary.get("ok")) and res.onboard_exit_code == 0 and no_collision
    if res.ok is False and res.collisions > 0:
        res.reason += f"; {res.collisions} collisions"


def _stop_all(procs: list[subprocess.Popen[bytes]]) -> None:
    signal.pthread_sigmask(signal.SIG_BLOCK, _TEARDOWN_SIGNALS)
    for proc in reversed(procs):
        stop_process(proc)


def _finish(res: HilResult, t_start: float) -> HilResult:
    res.wall_s = time.monotonic() - t_start
    return res


def format_result(res: HilResult) -> str:
    """Returns the run as a short table for the terminal."""
    s = res.summary
    tick = s.get("timings_ms", {}).get("tick", {})
    jitter = s.get("timings_ms", {}).get("tick_start_jitter", {})
    lines = [
        f"{'MAVLink link':<26}{res.link}",
        f"{'network':<26}"
        + (
            f"netns {res.netns['name']} ({res.netns['ns_ip']} via {res.netns['host_if']})"
            if res.netns
            else "host loopback"
        ),
        f"{'onboard own netns':<26}{res.onboard_in_own_netns}",
        f"{'onboard cores':<26}{res.onboard_cores}; {res.onboard_threads_seen} threads seen, allowed "
        f"{res.onboard_thread_cores}",
    ]
    if res.veth_bytes_host_rx_tx is not None:
        rx, tx = res.veth_bytes_host_rx_tx
        lines.append(f"{'veth bytes':<26}{tx / 1e6:.2f} MB host->onboard, {rx / 1e6:.3f} MB onboard->host")
    if res.serial_bytes_sim_to_onboard is not None:
        lines.append(
            f"{'serial bytes':<26}{res.serial_bytes_sim_to_onboard / 1e3:.1f} kB autopilot->onboard, "
            f"{(res.serial_bytes_onboard_to_sim or 0) / 1e3:.1f} kB onboard->autopilot"
        )
    lines += [
        f"{'mission':<26}{s.get('reason', '?')}; goals {s.get('goals_reached', 0)}/{s.get('goals_total', 0)}",
        f"{'ticks / deadline misses':<26}{s.get('ticks', 0)} / {s.get('deadline_misses', '?')}",
        f"{'tick work p50/p99 ms':<26}{tick.get('p50', float('nan')):.2f} / {tick.get('p99', float('nan')):.2f}",
        f"{'tick jitter p50/p99 ms':<26}{jitter.get('p50', float('nan')):.2f} / {jitter.get('p99', float('nan')):.2f}",
        f"{'scans integrated':<26}{s.get('scans_integrated', 0)}",
        f"{'collisions':<26}{res.collisions}",
        f"{'wall time':<26}{res.wall_s:.1f} s",
        f"HIL {'OK' if res.ok else 'FAILED'}: {res.reason}",
    ]
    return "\n".join(lines)


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-hil``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-hil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_flags(p, HilConfig)
    p.add_argument(
        "--onboard-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra latentpilot-onboard argument, repeatable (--onboard-arg=--max-jerk --onboard-arg=20)",
    )
    p.add_argument(
        "--json", type=Path, default=None, help="write the result here (default OUT/hil_report.json)"
    )
    p.add_argument(
        "--cleanup", action="store_true", help="remove namespaces and links of killed runs, then exit"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs ``latentpilot-hil``; 0 on a completed mission, 1 on a failed one, 2 on bad arguments or setup."""
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    if args.cleanup:
        from hil.netns import capability_problem, cleanup_stale

        problem = capability_problem()
        if problem:
            print(f"latentpilot-hil: {problem}", file=sys.stderr)
            return 2
        removed = cleanup_stale()
        print(f"removed: {', '.join(removed) if removed else 'nothing'}")
        return 0
    cfg = config_from_args(parser, args, base=HilConfig())
    cfg = dataclasses.replace(cfg, onboard_args=list(args.onboard_arg))
    try:
        cfg.validate()
    except ValueError as exc:
        print(f"latentpilot-hil: {exc}", file=sys.stderr)
        return 2
    from hil.netns import NetnsError

    try:
        with _signals_raise():
            res = run_hil(cfg)
    except NetnsError as exc:
        print(f"latentpilot-hil: cannot make the network namespace: {exc} (try --no-netns)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("latentpilot-hil: interrupted; every process, link and namespace was removed", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"latentpilot-hil: {exc}", file=sys.stderr)
        return 2
    print(format_result(res))
    report = args.json or cfg.out / "hil_report.json"
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(json.dumps(asdict(res), indent=2))
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())
