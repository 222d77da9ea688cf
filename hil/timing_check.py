"""The timing check (thesis 4.7.1, table 4.2): the onboard pipeline's latency and tick on pinned cores.

1. Records LiDAR frames by flying the in-process simulator through a room (cached in --cache).
2. Replays them through the flying code (onboard.core.PilotCore: TSDF -> occupancy -> encoder -> agent ->
   acceleration-to-attitude) plus the SET_ATTITUDE_TARGET encoding, pinned to the given cores with one
   onnxruntime thread, and reports per-stage and total latency p50/p99/max beside the thesis's table 4.2.
3. Runs the real-time tick: --ticks control ticks at --rate-hz with a scan handed to a perception thread
   every 1/10 s, as the runtime does, and counts missed deadlines.

Uses the shipped models in onboard/models when present, else the test models (fixed-weight encoder, analytic
agent: the same graph shapes as the thesis's, so the timing is representative; it says which it used).

    latentpilot-timing-check --cores 0,1 --scans 1000 --ticks 10000 --budget-p99-ms 8

Live mode (--live) times the runtime as it flies instead: ``latentpilot-onboard`` pinned to the cores
(``hil.pin``), against a SITL it starts on free loopback ports (or a running one: --autopilot,
--lidar-port, --lidar-metadata; or across a veth pair with --netns), for --live-duration-s of a mission. The
figures come from the runtime's own summary: TSDF, encoder, scan received -> latent (queueing + TSDF +
encoder), agent + conversion, the whole tick, the tick-start jitter and the missed deadlines; the total is
scan received -> latent plus the tick that sends the setpoint (each percentile added, an upper estimate).

    latentpilot-timing-check --live --cores 0,1 --live-duration-s 60 --json out/bench/timing_live.json

Passes (exit 0) when the total scan-to-setpoint p99 is within --budget-p99-ms and no 50 Hz deadline was
missed; fails (exit 1) otherwise. Output: a table and, with --json, the figures as JSON. The settings' flags
are derived from ``TimingCheckConfig`` (older spellings such as --rate and --live-seconds still parse).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from configflags import add_config_flags, config_from_args, flag

THESIS_MS = {"tsdf": 32.0, "encoder": 49.0, "agent": 2.4, "total": 83.0}
ARCH4_RECIPE = (
    "export the thesis's encoder architecture #4 with untrained weights (needs torch), "
    'python -c "from training.cvae.export import export_encoder; from training.cvae.model import Cvae; '
    "export_encoder(Cvae(), 'out/bench/arch4_encoder.onnx')\", "
    "then time it with --encoder out/bench/arch4_encoder.onnx"
)
"""How to time the real encoder graph's cost without shipped models: the CVAE lives in training, above hil."""


@dataclass(frozen=True)
class TimingCheckConfig:
    """One timing check (``latentpilot-timing-check``'s flags, but ``--json`` and ``--arch4``).

    Attributes:
        cores: CPU cores to pin to, comma-separated, ranges allowed ('0,1', '2-3'); each must be one this
            process may use.
        scans: recorded LiDAR frames replayed through the pipeline.
        ticks: real-time control ticks after the replay (0 skips the tick loop).
        rate_hz: control rate of the replayed tick loop and of the live runtime, Hz.
        seed: seed of the room flown to record the scans, and of the live SITL's world.
        cache: the recorded scans (.npz): reused when it holds --scans frames, else flown and written.
        record: replay: hand every tick and scan of the tick loop to the flight recorder, as the runtime
            does, writing this .rrd (none: no recorder).
        record_alternate_s: with --record: the recorder on for this long, off for as long, and so on; the
            tick work of each half reported apart, s (none: on throughout).
        budget_p99_ms: pass/fail budget of the total scan-to-setpoint p99, ms.
        max_deadline_misses: missed control deadlines allowed for a pass.
        encoder: replay: time this encoder .onnx (none: the shipped one, or the test encoder where none ships).
        live: time a live flight of the onboard runtime against SITL instead of replayed scans.
        live_duration_s: how long the runtime flies, s.
        world: world kind of the self-started SITL.
        goals: the mission flown (then hover), ENU metres from home, 'x,y,z;x,y,z'.
        netns: run the runtime in its own network namespace behind a veth pair (needs root).
        live_record: the runtime records the flight (latentpilot-onboard --record; into --live-out): its
            cost on the tick.
        autopilot: a running SITL's pymavlink URL (none: one is started on free loopback ports).
        lidar_port: with --autopilot: the running SITL's LiDAR UDP port.
        lidar_metadata: with --autopilot: the running SITL's LiDAR metadata JSON.
        live_out: directory for the live flight's logs, models and summaries.
    """

    cores: str = field(default="0,1", metadata=flag(metavar="CORES"))
    scans: int = 1000
    ticks: int = 10000
    rate_hz: float = field(default=50.0, metadata=flag(aliases=("--rate",)))
    seed: int = 1_100_000
    cache: Path = Path("out/bench/recorded_scans.npz")
    record: Path | None = field(default=None, metadata=flag(metavar="FILE.rrd"))
    record_alternate_s: float | None = field(default=None, metadata=flag(metavar="S"))
    budget_p99_ms: float = 8.0
    max_deadline_misses: int = 0
    encoder: Path | None = field(default=None, metadata=flag(metavar="ENCODER.onnx"))
    live: bool = False
    live_duration_s: float = field(default=30.0, metadata=flag(aliases=("--live-seconds",), metavar="S"))
    world: str = "empty"
    goals: str = "3,0,1.5;0,0,1.5"
    netns: bool = False
    live_record: bool = False
    autopilot: str | None = field(default=None, metadata=flag(metavar="URL"))
    lidar_port: int = 7502
    lidar_metadata: Path | None = field(default=None, metadata=flag(metavar="JSON"))
    live_out: Path = Path("out/bench/timing_live")


LIVE_FIELDS = (
    "live",
    "live_duration_s",
    "world",
    "goals",
    "netns",
    "live_record",
    "autopilot",
    "lidar_port",
    "lidar_metadata",
    "live_out",
)
"""The settings of live mode (their own section of ``--help``); the others are the replay's and the budget's."""


def record(n_scans: int, cache: Path, seed: int) -> dict[str, np.ndarray]:
    """Flies the simulator and returns ranges, vehicle poses and velocities at each frame's mid time."""
    if cache.exists():
        data = dict(np.load(cache))
        if data["ranges"].shape[0] >= n_scans:
            return data
    from sim_bridge.lidar import LidarConfig
    from sim_bridge.simulator import SimConfig, Simulator
    from sim_bridge.state import PositionSetpoint

    sim = Simulator(SimConfig(lidar=LidarConfig()))
    sim.reset("room", seed=seed, airborne=True)
    world = sim.world
    assert world is not None
    rng = np.random.default_rng(seed)
    ranges: list[np.ndarray] = []
    positions: list[np.ndarray] = []
    quats: list[np.ndarray] = []
    velocities: list[np.ndarray] = []
    target = sim.true_state.position_enu_m.copy()
    while len(ranges) < n_scans:
        here = sim.true_state.position_enu_m
        for _ in range(50):
            cand = here + rng.uniform(-2.5, 2.5, 3) * np.array([1.0, 1.0, 0.2])
            cand[2] = np.clip(cand[2], 1.0, 2.0)
            if world.segment_is_free(here, cand, 0.6):
                target = cand
                break
        for _ in range(20):
            sim.step(PositionSetpoint(position_enu_m=target, yaw_enu_rad=0.0), duration_s=0.1)
            for f in sim.take_lidar_frames():
                ranges.append(f.range_m_destaggered)
                s = sim.true_state
                positions.append(s.position_enu_m)
                quats.append(s.quat_enu_flu)
                velocities.append(s.velocity_enu_m_s)
    data = {
        "ranges": np.array(ranges[:n_scans], dtype=np.float32),
        "positions": np.array(positions[:n_scans]),
        "quats": np.array(quats[:n_scans]),
        "velocities": np.array(velocities[:n_scans]),
        "metadata": np.array(sim.lidar.metadata_json() if sim.lidar is not None else ""),
    }
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(cache, **data)
    return data


def make_core(metadata_json: str, model_dir: Path, encoder: Path | None = None) -> tuple[Any, str]:
    """Returns the PilotCore to time and what it runs: each shipped model where one exists, else a stand-in.

    Args:
        metadata_json: the recorded scans' LiDAR metadata.
        model_dir: where stand-in models are built.
        encoder: an encoder.onnx to time instead of the shipped one (``--encoder``).
    """
    from onboard.core import PilotCore
    from onboard.perception.lidar_geometry import LidarGeometry
    from onboard.policy import load_models
    from onboard.testing_models import build_go_to_goal_agent, build_test_encoder

    shipped = Path(__file__).resolve().parents[1] / "onboard" / "models"
    if encoder is not None:
        enc, enc_which = encoder, f"encoder {encoder}"
    elif (shipped / "encoder.onnx").exists():
        enc, enc_which = shipped / "encoder.onnx", "shipped encoder"
    else:
        enc, enc_which = model_dir / "encoder.onnx", "test encoder"
        build_test_encoder(enc)
    if (shipped / "agent.onnx").exists():
        agent, agent_which = shipped / "agent.onnx", "shipped agent"
    else:
        agent, agent_which = model_dir / "agent.onnx", "analytic test agent"
        build_go_to_goal_agent(agent)
    core = PilotCore(load_models(enc, agent, threads=1), LidarGeometry.from_metadata_json(metadata_json))
    core.warm_up()  # as the onboard runtime does before arming: no compile in the timed samples
    return core, f"{enc_which} + {agent_which}"


def _stats(values_s: list[float]) -> dict[str, float]:
    v = np.asarray(values_s) * 1e3
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def latency(core: Any, data: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Replays every recorded scan through the pipeline and times each stage."""
    from pymavlink.dialects.v20 import common as mavlink2

    from onboard.control.accel_to_attitude import accel_to_attitude, attitude_command_to_mavlink

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    goal = np.array([0.0, 8.0, 1.5])
    stages: dict[str, list[float]] = {
        "tsdf": [],
        "encoder": [],
        "agent": [],
        "guard": [],
        "convert_and_encode": [],
        "total": [],
    }
    for k in range(data["ranges"].shape[0]):
        t0 = time.perf_counter()
        upd = core.integrate_scan(data["ranges"][k], data["positions"][k], data["quats"][k])
        t1 = time.perf_counter()
        accel = core.policy.act(
            core.latents,
            goal,
            data["positions"][k],
            data["velocities"][k],
            core.near_field(data["positions"][k]),
        )
        t2 = time.perf_counter()
        if core.guard is not None:
            accel, _ = core.guard.filter(
                accel, data["positions"][k], data["velocities"][k], core.policy.agent.a_max_m_s2
            )
        t2g = time.perf_counter()
        cmd = accel_to_attitude(accel, 0.0, core.config.attitude)
        q, thrust, yaw_rate, mask = attitude_command_to_mavlink(cmd)
        mav.set_attitude_target_encode(0, 1, 1, mask, q, 0.0, 0.0, yaw_rate, thrust).pack(mav)
        t3 = time.perf_counter()
        stages["tsdf"].append(upd.tsdf_s)
        stages["encoder"].append(upd.encode_s)
        stages["agent"].append(t2 - t1)
        stages["guard"].append(t2g - t2)
        stages["convert_and_encode"].append(t3 - t2g)
        stages["total"].append(t3 - t0)
    return {name: _stats(v) for name, v in stages.items()}


def tick_loop(
    core: Any,
    data: dict[str, np.ndarray],
    ticks: int,
    rate_hz: float,
    recorder: Any = None,
    alternate_s: float | None = None,
) -> dict[str, Any]:
    """Runs the fixed-rate tick in real time with perception on a worker thread; counts missed deadlines.

    With a started ``onboard.recording.FlightRecorder``, each tick and scan is handed to it as the runtime
    does (``onboard.recording.taps``), inside the timed tick work. With ``alternate_s`` as well, the recorder
    is on for ``alternate_s`` and off for the next ``alternate_s``, and the tick work is reported for each
    half apart (``tick_work_recorder_on_ms`` / ``_off_ms``): a paired comparison within one run, which the
    drift of a shared machine between two runs cannot blur.
    """
    from onboard.control.accel_to_attitude import attitude_command_to_mavlink
    from onboard.recording.taps import scan_record, tick_record

    period = 1.0 / rate_hz
    scan_every = max(1, round(rate_hz / 10.0))
    jobs: list[int] = []
    cv = threading.Condition()
    done = threading.Event()

    def worker() -> None:
        while not done.is_set():
            with cv:
                while not jobs and not done.is_set():
                    cv.wait(0.1)
                if done.is_set():
                    return
                k = jobs.pop()
                jobs.clear()
            upd = core.integrate_scan(data["ranges"][k], data["positions"][k], data["quats"][k])
            if recorder is not None and recording_now[0]:
                scans_done[0] += 1
                recorder.scan(
                    scan_record(
                        time.perf_counter() - t0,
                        data["ranges"][k],
                        core,
                        data["positions"][k],
                        data["quats"][k],
                        upd,
                        with_voxels=scans_done[0] % recorder.config.voxels_every_n_scans == 1,
                    )
                )

    scans_done = [0]
    recording_now = [recorder is not None]
    on_work: list[float] = []
    off_work: list[float] = []
    per_window = max(1, round((alternate_s or 1.0) * rate_hz))
    t0 = time.perf_counter()
    th = threading.Thread(target=worker, daemon=True)
    th.start()
    goal = np.array([0.0, 8.0, 1.5])
    misses = 0
    late: list[float] = []
    work: list[float] = []
    n = data["ranges"].shape[0]
    next_tick = time.perf_counter()
    for i in range(ticks):
        now = time.perf_counter()
        while now < next_tick:
            time.sleep(max(0.0, next_tick - now - 0.0005))
            now = time.perf_counter()
        lateness = now - next_tick
        late.append(lateness)
        if lateness > period:
            misses += 1
        k = (i // scan_every) % n
        if recorder is not None and alternate_s is not None:
            recording_now[0] = (i // per_window) % 2 == 0
        if i % scan_every == 0:
            with cv:
                jobs.append(k)
                cv.notify()
        action = core.act(data["positions"][k], data["velocities"][k], 0.0, goal)
        attitude_command_to_mavlink(action.command)
        if recording_now[0]:
            recorder.tick(
                tick_record(
                    now - t0,
                    "mission",
                    data["positions"][k],
                    data["velocities"][k],
                    data["quats"][k],
                    0.0,
                    goal,
                    core,
                    action,
                    action.command,
                    False,
                    0,
                )
            )
        work.append(time.perf_counter() - now)
        if alternate_s is not None:
            (on_work if recording_now[0] else off_work).append(work[-1])
        next_tick += period
    done.set()
    with cv:
        cv.notify()
    th.join(2.0)
    return {
        "ticks": ticks,
        "rate_hz": rate_hz,
        "deadline_misses": misses,
        "start_lateness_ms": _stats(late),
        "tick_work_ms": _stats(work),
    } | (
        {"tick_work_recorder_on_ms": _stats(on_work), "tick_work_recorder_off_ms": _stats(off_work)}
        if alternate_s is not None
        else {}
    )


def _replay(
    config: TimingCheckConfig, cores: list[int]
) -> tuple[dict[str, dict[str, float]], dict[str, Any] | None, str]:
    """Replays recorded scans through the pipeline and (--ticks) the real-time tick; returns (latency, ticks, models)."""
    data = record(config.scans, config.cache, config.seed)
    data = {k: (v[: config.scans] if k != "metadata" else v) for k, v in data.items()}
    os.sched_setaffinity(0, cores)
    with tempfile.TemporaryDirectory() as tmp:
        core, which = make_core(str(data["metadata"]), Path(tmp), config.encoder)
        core.integrate_scan(data["ranges"][0], data["positions"][0], data["quats"][0])  # warm-up (numba)
        lat = latency(core, data)
        recorder = _replay_recorder(config.record, core) if config.record is not None else None
        ticks = (
            tick_loop(core, data, config.ticks, config.rate_hz, recorder, config.record_alternate_s)
            if config.ticks
            else None
        )
        if recorder is not None:
            rec = recorder.close()
            dropped = sum(rec.dropped.values()) + sum(rec.dropped_by_writer.values())
            print(
                f"flight recorder on: {rec.path}, {rec.bytes / 1e6:.1f} MB, written {rec.written}, {dropped} dropped"
            )
            if ticks is not None and "tick_work_recorder_on_ms" in ticks:
                on, off = ticks["tick_work_recorder_on_ms"], ticks["tick_work_recorder_off_ms"]
                print(
                    f"tick work with the recorder on / off (alternating every {config.record_alternate_s:g} s): "
                    f"p50 {on['p50']:.3f} / {off['p50']:.3f} ms, p99 {on['p99']:.3f} / {off['p99']:.3f} ms"
                )
    print(
        f"onboard pipeline on cores {sorted(cores)}, {data['ranges'].shape[0]} recorded scans, models: {which}"
    )
    return lat, ticks, which


def _replay_recorder(path: Path, core: Any) -> Any:
    """A started flight recorder for the replayed tick loop, writing ``path`` (``--record``)."""
    from onboard.recording import FlightRecorder, RecorderConfig
    from onboard.recording.taps import static_info

    recorder = FlightRecorder(RecorderConfig(path), static_info(core, 1.0))
    recorder.start()
    return recorder


def judge(
    lat: dict[str, dict[str, float]], ticks: dict[str, Any] | None, budget_p99_ms: float, max_misses: int
) -> tuple[bool, str]:
    """Applies the budget: the total p99 within ``budget_p99_ms`` and at most ``max_misses`` missed deadlines.

    Returns:
        (passed, the verdict line).
    """
    total_p99 = lat["total"]["p99"]
    misses = int(ticks["deadline_misses"]) if ticks else 0
    passed = total_p99 <= budget_p99_ms and misses <= max_misses
    verdict = (
        f"{'PASS' if passed else 'FAIL'}: total p99 {total_p99:.2f} ms (budget {budget_p99_ms:.2f} ms), "
        f"{misses} missed deadlines (allowed {max_misses})"
    )
    return passed, verdict


def live_latency(summary: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per-stage latency of a flight from the onboard runtime's summary, and the scan-to-setpoint total.

    Args:
        summary: ``latentpilot-onboard --summary-json`` output.

    Returns:
        Stage name -> {"p50", "p99", "max", "mean"} in ms; "total" adds scan received -> latent and the tick
        percentile by percentile (the sum of the p99s bounds the p99 of the sum from above in practice).

    Raises:
        ValueError: the flight integrated no scan or ran no tick, so there is nothing to time.
    """
    t = summary.get("timings_ms", {})
    rows = {
        "tsdf": t.get("tsdf", {}),
        "encoder": t.get("encoder", {}),
        "scan_to_latent": t.get("scan_received_to_latent", {}),
        "agent_and_convert": t.get("agent_and_convert", {}),
        "tick": t.get("tick", {}),
    }
    empty = [name for name, r in rows.items() if not r.get("n")]
    if empty:
        raise ValueError(
            f"the flight gave no samples for {', '.join(empty)} (phase {summary.get('phase', '?')}: "
            f"{summary.get('reason', '?')}); nothing to time"
        )
    out = {name: {k: float(r[k]) for k in ("p50", "p99", "max", "mean")} for name, r in rows.items()}
    out["total"] = {k: out["scan_to_latent"][k] + out["tick"][k] for k in ("p50", "p99", "max", "mean")}
    return out


def _live(
    config: TimingCheckConfig, cores: list[int]
) -> tuple[dict[str, dict[str, float]], dict[str, Any], str, dict[str, Any]]:
    """Flies the onboard runtime for --live-duration-s; returns (latency, ticks, models, flight)."""
    from hil.hil_run import HilConfig, run_hil
    from hil.sim_demo import prepare_models

    attach = None
    if config.autopilot is not None:
        if config.lidar_metadata is None:
            raise ValueError("--autopilot (a running SITL) needs --lidar-metadata and --lidar-port")
        attach = {
            "autopilot": config.autopilot,
            "lidar_port": config.lidar_port,
            "metadata": config.lidar_metadata,
        }
    out = config.live_out
    enc, agent, dec, which = prepare_models(out)
    cfg = HilConfig(
        out=out,
        link="udp",
        netns=config.netns,
        cores=cores,
        world=config.world,
        seed=config.seed,
        goals=config.goals,
        land=False,
        duration_s=config.live_duration_s,
        free_ports=True,
        encoder=enc,
        agent=agent,
        decoder=dec,
        onboard_args=["--rate", str(config.rate_hz)]
        + (["--record", str(out / "timing_flight.rrd")] if config.live_record else []),
        attach=attach,
    )
    res = run_hil(cfg, log=lambda line: print(f"  {line}"))
    summary = res.summary
    if not summary:
        raise ValueError(f"the live flight produced no summary: {res.reason} (logs in {out})")
    lat = live_latency(summary)
    t = summary["timings_ms"]
    ticks = {
        "ticks": int(summary.get("ticks", 0)),
        "rate_hz": config.rate_hz,
        "deadline_misses": int(summary.get("deadline_misses", 0)),
        "start_lateness_ms": t.get("tick_start_jitter", {}),
        "tick_work_ms": t.get("tick", {}),
    }
    flight = {
        "phase": summary.get("phase"),
        "reason": summary.get("reason"),
        "scans_received": summary.get("scans_received"),
        "scans_integrated": summary.get("scans_integrated"),
        "scans_dropped_busy": summary.get("scans_dropped_busy"),
        "fault_events": summary.get("fault_events"),
        "onboard_thread_cores": res.onboard_thread_cores,
        "onboard_in_own_netns": res.onboard_in_own_netns,
        "collisions": res.collisions,
        "recording": summary.get("recording") or None,
    }
    return lat, ticks, which, flight


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-timing-check`` (the settings' flags from ``TimingCheckConfig``)."""
    p = argparse.ArgumentParser(
        prog="latentpilot-timing-check",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(p, TimingCheckConfig, exclude=LIVE_FIELDS)
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the figures here as JSON")
    p.add_argument("--arch4", action="store_true", help=f"replaced by --encoder: {ARCH4_RECIPE}")
    live = p.add_argument_group("live mode: the onboard runtime flying against SITL")
    others = [f.name for f in fields(TimingCheckConfig) if f.name not in LIVE_FIELDS]
    add_config_flags(live, TimingCheckConfig, exclude=others)
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs the timing check; 0 when it passes the budget, 1 when not, 2 on bad arguments."""
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    from hil.pin import parse_cores

    if args.arch4:
        print(
            f"latentpilot-timing-check: --arch4 is gone (hil does not import training): {ARCH4_RECIPE}",
            file=sys.stderr,
        )
        return 2
    config = config_from_args(parser, args, base=TimingCheckConfig())
    try:
        cores = parse_cores(config.cores)
        if config.live and not (config.live_duration_s > 0):
            raise ValueError(f"--live-duration-s must be positive, got {config.live_duration_s}")
    except ValueError as exc:
        print(f"latentpilot-timing-check: {exc}", file=sys.stderr)
        return 2
    flight: dict[str, Any] | None = None
    ticks: dict[str, Any] | None
    if config.live:
        try:
            lat, ticks, which, flight = _live(config, cores)
        except ValueError as exc:
            print(f"latentpilot-timing-check: FAIL: {exc}", file=sys.stderr)
            return 1
        _print_flight(config, cores, which, flight, ticks)
    else:
        lat, ticks, which = _replay(config, cores)
    _print_table(lat, ticks)
    passed, verdict = judge(lat, ticks, config.budget_p99_ms, config.max_deadline_misses)
    print(verdict)
    out = {
        "mode": "live" if config.live else "replay",
        "cores": sorted(cores),
        "models": which,
        "flight": flight,
        "latency_ms": lat,
        "ticks": ticks,
        "passed": passed,
        "budget_p99_ms": config.budget_p99_ms,
    }
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0 if passed else 1


def _print_flight(
    config: TimingCheckConfig, cores: list[int], which: str, flight: dict[str, Any], ticks: dict[str, Any]
) -> None:
    """The live flight's line, and the flight recorder's when it recorded."""
    print(
        f"onboard runtime live on cores {cores} for {config.live_duration_s:.0f} s "
        f"({flight['scans_integrated']} scans integrated, {flight['reason']}), models: {which}"
    )
    rec = flight["recording"]
    if rec:
        dropped = sum(rec["dropped"].values()) + sum(rec["dropped_by_writer"].values())
        print(
            f"flight recorder on: {rec['path']}, {rec['bytes'] / 1e6:.1f} MB "
            f"({rec['bytes'] / 1e6 / max(ticks['ticks'] / config.rate_hz / 60.0, 1e-9):.1f} MB per minute of "
            "flight), "
            f"written {rec['written']}, {dropped} dropped"
        )


def _print_table(lat: dict[str, dict[str, float]], ticks: dict[str, Any] | None) -> None:
    """The per-stage latency table beside the thesis's, and the tick loop's line."""
    print(f"{'stage':<22}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'thesis ms':>11}")
    for name, s in lat.items():
        thesis = THESIS_MS.get(name, math.nan)
        print(f"{name:<22}{s['p50']:>9.2f}{s['p99']:>9.2f}{s['max']:>9.2f}{thesis:>11.1f}")
    if ticks:
        late = ticks["start_lateness_ms"]
        print(
            f"{ticks['ticks']} ticks at {ticks['rate_hz']:.0f} Hz: {ticks['deadline_misses']} missed deadlines; "
            f"tick start jitter p50/p99/max {late.get('p50', math.nan):.2f}/{late.get('p99', math.nan):.2f}/"
            f"{late.get('max', math.nan):.2f} ms, tick work p99 {ticks['tick_work_ms'].get('p99', math.nan):.2f} ms"
        )


if __name__ == "__main__":
    sys.exit(main())
