"""``latentpilot-gcs-report``: a post-flight report from a .tlog.

Reads the log with pymavlink (the same replay MAVExplorer does), folds it through the ground station's state
model where that helps (STATUSTEXT reassembly), and writes PNGs (matplotlib, Agg backend) and a Markdown
summary: the trajectory from above (over the world's obstacles when ``--world KIND --seed N`` names it and
``sim_bridge`` is installed), altitude and speed over time, the setpoint rate (ATTITUDE_TARGET per second), the
onboard computer's timing and health figures over time, the mode timeline, and (with ``--decoder``) the last
latent decoded into a top view. When the flight was recorded onboard (``--recording FLIGHT.rrd``, or a ``.rrd``
with the tlog's stem beside it), the report says where the recording is and gives the ``latentpilot-view``
command that opens it.

This is the only ground-station module that imports matplotlib; it does so lazily, so :func:`load_flight` is
usable without it.

Usage::

    latentpilot-gcs-report out/gcs/flight.tlog --out out/gcs/report [--world room --seed 3] [--decoder d.onnx]
        [--recording out/flight.rrd]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from configflags import add_config_flags, config_from_args, flag
from groundstation.px4 import SEVERITY_NAMES, px4_mode_name, result_name
from groundstation.state import AUTOPILOT_COMPONENT, ONBOARD_COMPONENT, GcsState, StatusText
from groundstation.tlog import read_tlog

FloatArray = npt.NDArray[np.float64]
_MAV_AUTOPILOT_INVALID = 8
_ARMED_FLAG = 128
_IN_AIR = 2
# Figures the onboard runtime reports as timing (seconds) rather than counts.
_TIMING_FIGURES = ("lidar_age", "state_age")


@dataclass(frozen=True, slots=True)
class ModeSegment:
    """A stretch of the flight in one mode.

    Attributes:
        start_s: seconds from the log's start.
        end_s: seconds from the log's start.
        mode: PX4 mode name.
        armed: whether the vehicle was armed.
    """

    start_s: float
    end_s: float
    mode: str
    armed: bool


@dataclass
class FlightLog:
    """The series a report needs, times in seconds from the first message of the log.

    Attributes:
        path: the tlog.
        start_epoch_s: wall-clock time of the first message.
        duration_s: time from the first to the last message.
        t_pos: LOCAL_POSITION_NED times.
        pos_enu_m: (N, 3) positions, ENU.
        vel_enu_m_s: (N, 3) velocities, ENU.
        t_hb: autopilot HEARTBEAT times.
        modes: the decoded mode of each heartbeat.
        armed: the armed flag of each heartbeat.
        t_setpoint: ATTITUDE_TARGET times (from the autopilot).
        health: onboard NAMED_VALUE_FLOAT name -> (times, values).
        statustexts: reassembled STATUSTEXTs (time_s relative to the start).
        commands: the operator's commands in the log: (time, name, result name).
        latent_times: DEBUG_FLOAT_ARRAY latent times.
        last_latent: the newest latent vector, if any.
        t_battery: battery times.
        battery_pct: remaining charge, %.
        message_counts: messages per type (all sources).
        onboard_heartbeats: HEARTBEATs from the onboard computer.
    """

    path: Path
    start_epoch_s: float = math.nan
    duration_s: float = 0.0
    t_pos: FloatArray = field(default_factory=lambda: np.zeros(0))
    pos_enu_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    vel_enu_m_s: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    t_hb: FloatArray = field(default_factory=lambda: np.zeros(0))
    modes: list[str] = field(default_factory=list)
    armed: list[bool] = field(default_factory=list)
    t_setpoint: FloatArray = field(default_factory=lambda: np.zeros(0))
    health: dict[str, tuple[FloatArray, FloatArray]] = field(default_factory=dict)
    statustexts: list[StatusText] = field(default_factory=list)
    commands: list[tuple[float, str, str]] = field(default_factory=list)
    latent_times: FloatArray = field(default_factory=lambda: np.zeros(0))
    last_latent: npt.NDArray[np.float32] | None = None
    last_latent_pos_enu_m: FloatArray | None = None
    t_battery: FloatArray = field(default_factory=lambda: np.zeros(0))
    battery_pct: FloatArray = field(default_factory=lambda: np.zeros(0))
    message_counts: dict[str, int] = field(default_factory=dict)
    onboard_heartbeats: int = 0

    def mode_segments(self) -> list[ModeSegment]:
        """The mode timeline: consecutive heartbeats with the same mode and armed flag merged."""
        out: list[ModeSegment] = []
        for i, t in enumerate(self.t_hb):
            mode, armed = self.modes[i], self.armed[i]
            if out and out[-1].mode == mode and out[-1].armed == armed:
                continue
            if out:
                prev = out[-1]
                out[-1] = ModeSegment(prev.start_s, float(t), prev.mode, prev.armed)
            out.append(ModeSegment(float(t), self.duration_s, mode, armed))
        return out

    def setpoint_rate_per_s(self) -> tuple[FloatArray, FloatArray]:
        """ATTITUDE_TARGET messages in each whole second of the log: (second starts, counts)."""
        n = max(1, math.ceil(self.duration_s))
        counts, edges = np.histogram(self.t_setpoint, bins=n, range=(0.0, float(n)))
        return edges[:-1].astype(np.float64), counts.astype(np.float64)


_COMMAND_NAMES = {400: "arm/disarm", 176: "set mode", 22: "takeoff", 21: "land", 20: "rtl"}


def load_flight(path: str | os.PathLike[str], system_id: int = 1) -> FlightLog:
    """Reads a .tlog into a :class:`FlightLog`.

    Args:
        path: the tlog.
        system_id: the vehicle's system id.

    Returns:
        The series; empty ones where the log has no such messages.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file holds no MAVLink messages.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"tlog {p} not found")
    reader = _FlightReader(FlightLog(p), system_id)
    t0: float | None = None
    last_t = 0.0
    for epoch_s, msg in read_tlog(p):
        if t0 is None:
            t0 = epoch_s
        t = epoch_s - t0
        # Frames are logged as they arrive; max() keeps the duration right if a writer's clock steps back.
        last_t = max(last_t, t)
        reader.take(t, msg)
    if t0 is None:
        raise ValueError(f"{p}: no MAVLink messages in the log")
    return reader.finish(t0, last_t)


class _FlightReader:
    """Collects a tlog's series message by message (``load_flight``'s loop body)."""

    def __init__(self, log: FlightLog, system_id: int) -> None:
        self.log = log
        self.system_id = system_id
        self.t_pos: list[float] = []
        self.pos: list[tuple[float, float, float]] = []
        self.vel: list[tuple[float, float, float]] = []
        self.t_hb: list[float] = []
        self.t_sp: list[float] = []
        self.t_lat: list[float] = []
        self.t_bat: list[float] = []
        self.bat: list[float] = []
        self.health: dict[str, tuple[list[float], list[float]]] = {}
        self.pending_cmds: dict[int, tuple[float, str]] = {}
        self.state = GcsState(clock=lambda: 0.0, system_id=system_id, statustext_max=10_000)

    def take(self, t: float, msg: Any) -> None:
        """One message, ``t`` seconds from the log's start."""
        log = self.log
        kind = msg.get_type()
        log.message_counts[kind] = log.message_counts.get(kind, 0) + 1
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "COMMAND_LONG" and src != self.system_id:
            # What the ground station sent; the ACK below closes it (retries keep the first send's time).
            self.pending_cmds.setdefault(
                int(msg.command), (t, _COMMAND_NAMES.get(int(msg.command), str(msg.command)))
            )
            return
        if src != self.system_id:
            return
        self.state.update(msg, t)
        if comp == AUTOPILOT_COMPONENT:
            self._from_autopilot(kind, t, msg)
        elif comp == ONBOARD_COMPONENT:
            self._from_onboard(kind, t, msg)

    def _from_autopilot(self, kind: str, t: float, msg: Any) -> None:
        log = self.log
        if kind == "LOCAL_POSITION_NED":
            self.t_pos.append(t)
            self.pos.append((msg.y, msg.x, -msg.z))
            self.vel.append((msg.vy, msg.vx, -msg.vz))
        elif kind == "HEARTBEAT" and int(msg.autopilot) != _MAV_AUTOPILOT_INVALID:
            self.t_hb.append(t)
            log.modes.append(px4_mode_name(int(msg.custom_mode)))
            log.armed.append(bool(int(msg.base_mode) & _ARMED_FLAG))
        elif kind == "ATTITUDE_TARGET":
            self.t_sp.append(t)
        elif kind == "BATTERY_STATUS" and msg.battery_remaining >= 0:
            self.t_bat.append(t)
            self.bat.append(float(msg.battery_remaining))
        elif kind == "COMMAND_ACK" and int(msg.command) in self.pending_cmds:
            sent_t, name = self.pending_cmds.pop(int(msg.command))
            log.commands.append((sent_t, name, result_name(int(msg.result))))

    def _from_onboard(self, kind: str, t: float, msg: Any) -> None:
        if kind == "NAMED_VALUE_FLOAT":
            ts, vs = self.health.setdefault(str(msg.name).split("\x00", 1)[0], ([], []))
            ts.append(t)
            vs.append(float(msg.value))
        elif kind == "DEBUG_FLOAT_ARRAY" and self.state.latent_time_s == t:
            self.t_lat.append(t)
            if self.pos:
                self.log.last_latent_pos_enu_m = np.array(self.pos[-1])
        elif kind == "HEARTBEAT":
            self.log.onboard_heartbeats += 1

    def finish(self, t0: float, last_t: float) -> FlightLog:
        """The log, its series as arrays; commands never acknowledged as ``NO_ACK``."""
        log = self.log
        for cmd_t, name in self.pending_cmds.values():
            log.commands.append((cmd_t, name, "NO_ACK"))
        log.commands.sort()
        log.start_epoch_s = t0
        log.duration_s = last_t
        log.t_pos = np.asarray(self.t_pos, dtype=np.float64)
        log.pos_enu_m = np.asarray(self.pos, dtype=np.float64).reshape(-1, 3)
        log.vel_enu_m_s = np.asarray(self.vel, dtype=np.float64).reshape(-1, 3)
        log.t_hb = np.asarray(self.t_hb, dtype=np.float64)
        log.t_setpoint = np.asarray(self.t_sp, dtype=np.float64)
        log.latent_times = np.asarray(self.t_lat, dtype=np.float64)
        log.last_latent = self.state.latent
        log.t_battery = np.asarray(self.t_bat, dtype=np.float64)
        log.battery_pct = np.asarray(self.bat, dtype=np.float64)
        log.health = {k: (np.asarray(ts), np.asarray(vs)) for k, (ts, vs) in self.health.items()}
        log.statustexts = list(self.state.statustexts)
        return log


# ------------------------------------------------------------------------------------------- numbers


def summarize(log: FlightLog) -> dict[str, Any]:
    """The report's headline numbers (also written into the Markdown)."""
    s: dict[str, Any] = {"duration_s": log.duration_s, "position_samples": len(log.t_pos)}
    if len(log.t_pos):
        up = log.pos_enu_m[:, 2]
        speed = np.linalg.norm(log.vel_enu_m_s, axis=1)
        horiz = np.linalg.norm(np.diff(log.pos_enu_m[:, :2], axis=0), axis=1)
        s.update(
            max_altitude_m=float(np.max(up)),
            min_altitude_m=float(np.min(up)),
            max_speed_m_s=float(np.max(speed)),
            mean_speed_m_s=float(np.mean(speed)),
            horizontal_path_m=float(np.sum(horiz)),
            start_enu_m=[float(v) for v in log.pos_enu_m[0]],
            end_enu_m=[float(v) for v in log.pos_enu_m[-1]],
        )
    segs = log.mode_segments()
    s["modes"] = [seg.mode for seg in segs]
    s["armed_s"] = float(sum(seg.end_s - seg.start_s for seg in segs if seg.armed))
    _, counts = log.setpoint_rate_per_s()
    s["setpoints_total"] = len(log.t_setpoint)
    armed_counts = _armed_rates(log, counts)
    s["setpoint_rate_hz_median_armed"] = float(np.median(armed_counts)) if armed_counts.size else math.nan
    s["setpoint_rate_hz_min_armed"] = float(np.min(armed_counts)) if armed_counts.size else math.nan
    s["latents_received"] = len(log.latent_times)
    s["latent_rate_hz"] = (
        float((len(log.latent_times) - 1) / (log.latent_times[-1] - log.latent_times[0]))
        if len(log.latent_times) > 1 and log.latent_times[-1] > log.latent_times[0]
        else math.nan
    )
    s["onboard_heartbeats"] = log.onboard_heartbeats
    onboard: dict[str, dict[str, float]] = {}
    for name, (_, vs) in sorted(log.health.items()):
        finite = vs[np.isfinite(vs) & (vs >= 0)] if name in _TIMING_FIGURES else vs[np.isfinite(vs)]
        if finite.size:
            onboard[name] = {"last": float(vs[-1]), "min": float(finite.min()), "max": float(finite.max())}
    s["onboard"] = onboard
    s["commands"] = [f"{name}: {res}" for _, name, res in log.commands]
    s["statustext_warnings"] = sum(1 for st in log.statustexts if st.severity <= 4)
    if len(log.battery_pct):
        s["battery_used_pct"] = float(log.battery_pct[0] - log.battery_pct[-1])
    return s


def _armed_rates(log: FlightLog, counts: FloatArray) -> FloatArray:
    """Per-second setpoint counts for the whole seconds the vehicle was armed throughout."""
    segs = [seg for seg in log.mode_segments() if seg.armed]
    keep = [c for i, c in enumerate(counts) if any(seg.start_s <= i and i + 1 <= seg.end_s for seg in segs)]
    return np.asarray(keep, dtype=np.float64)


# ------------------------------------------------------------------------------------------ figures


def _world_obstacles(kind: str, seed: int) -> Any:
    """Builds the world with ``sim_bridge.worlds`` if it is installed (the report's only optional import)."""
    try:
        from sim_bridge.worlds import make_world
    except ImportError:
        return None
    return make_world(kind, seed)


def _shade_modes(ax: Any, log: FlightLog) -> None:
    colours = _mode_colours(log)
    for seg in log.mode_segments():
        ax.axvspan(seg.start_s, seg.end_s, color=colours[seg.mode], alpha=0.12, lw=0)


def _mode_colours(log: FlightLog) -> dict[str, Any]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    names = list(dict.fromkeys(seg.mode for seg in log.mode_segments()))
    return {n: cmap(i % 10) for i, n in enumerate(names)}


def _plot_trajectory(log: FlightLog, path: Path, world: Any) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    pts = log.pos_enu_m
    if world is not None:
        lo = np.array(world.interior_min_enu_m[:2]) - 0.5
        hi = np.array(world.interior_max_enu_m[:2]) + 0.5
        if len(pts):
            lo = np.minimum(lo, pts[:, :2].min(axis=0) - 0.5)
            hi = np.maximum(hi, pts[:, :2].max(axis=0) + 0.5)
        airborne = pts[pts[:, 2] > 0.5, 2] if len(pts) else np.zeros(0)
        z = float(np.median(airborne)) if airborne.size else 1.5
        step = max(float(np.max(hi - lo)) / 400.0, 0.02)
        xs = np.arange(lo[0], hi[0], step)
        ys = np.arange(lo[1], hi[1], step)
        gx, gy = np.meshgrid(xs, ys)
        q = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
        solid = (world.signed_distance(q) < 0.0).reshape(gx.shape)
        ax.contourf(gx, gy, solid.astype(float), levels=[0.5, 1.5], colors=["0.35"])
        ax.set_title(f"trajectory over {world.kind} seed {world.seed} (obstacles at z = {z:.1f} m)")
    else:
        ax.set_title("trajectory (top view)")
    if len(pts):
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=log.t_pos, s=3, cmap="viridis")
        ax.plot(pts[0, 0], pts[0, 1], "go", label="start")
        ax.plot(pts[-1, 0], pts[-1, 1], "rs", label="end")
        fig.colorbar(sc, ax=ax, label="time (s)")
        ax.legend(loc="best")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_series(log: FlightLog, path: Path, kind: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    _shade_modes(ax, log)
    if kind == "altitude":
        if len(log.t_pos):
            ax.plot(log.t_pos, log.pos_enu_m[:, 2], lw=1.2)
        ax.set_ylabel("altitude (m, up)")
        ax.set_title("altitude (background: mode)")
    elif kind == "speed":
        if len(log.t_pos):
            ax.plot(log.t_pos, np.linalg.norm(log.vel_enu_m_s, axis=1), lw=1.2, label="|v|")
            ax.plot(log.t_pos, np.linalg.norm(log.vel_enu_m_s[:, :2], axis=1), lw=0.8, label="horizontal")
            ax.legend(loc="best")
        ax.set_ylabel("speed (m/s)")
        ax.set_title("speed")
    elif kind == "setpoint_rate":
        starts, counts = log.setpoint_rate_per_s()
        ax.step(starts, counts, where="post")
        ax.set_ylabel("ATTITUDE_TARGET / s")
        ax.set_title("setpoint rate seen by the ground station")
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_health(log: FlightLog, path: Path) -> None:
    import matplotlib.pyplot as plt

    names = sorted(log.health)
    fig, axes = plt.subplots(
        max(1, len(names)), 1, figsize=(8, 1.6 * max(1, len(names)) + 0.8), sharex=True, squeeze=False
    )
    if not names:
        axes[0, 0].text(
            0.5,
            0.5,
            "no onboard health figures (NAMED_VALUE_FLOAT from 1/191) in this log",
            ha="center",
            va="center",
            transform=axes[0, 0].transAxes,
        )
        axes[0, 0].set_axis_off()
    for ax, name in zip(axes[:, 0], names, strict=False):
        ts, vs = log.health[name]
        _shade_modes(ax, log)
        ax.plot(ts, vs, ".-", ms=2, lw=0.8)
        unit = " (s)" if name in _TIMING_FIGURES else (" (m)" if name == "goal_dist" else "")
        ax.set_ylabel(name + unit, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle("onboard timing and health (NAMED_VALUE_FLOAT)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_modes(log: FlightLog, path: Path) -> None:
    import matplotlib.pyplot as plt

    colours = _mode_colours(log)
    fig, ax = plt.subplots(figsize=(8, 2.2))
    for seg in log.mode_segments():
        ax.barh(1, seg.end_s - seg.start_s, left=seg.start_s, color=colours[seg.mode], edgecolor="k", lw=0.3)
        ax.barh(0, seg.end_s - seg.start_s, left=seg.start_s, color="tab:red" if seg.armed else "0.85", lw=0)
        if seg.end_s - seg.start_s > 0.08 * max(log.duration_s, 1e-9):
            ax.text(0.5 * (seg.start_s + seg.end_s), 1, seg.mode, ha="center", va="center", fontsize=7)
    for t, name, res in log.commands:
        ax.axvline(t, color="k", lw=0.6, ls="--")
        ax.text(t, 1.55, f"{name} {res}", rotation=30, fontsize=6, va="bottom")
    ax.set_yticks([0, 1], ["armed", "mode"])
    ax.set_ylim(-0.6, 2.4)
    ax.set_xlim(0, max(log.duration_s, 1e-3))
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_latent(log: FlightLog, path: Path, decoder_path: Path) -> None:
    import matplotlib.pyplot as plt

    from groundstation.latent_view import LatentDecoder, top_view

    assert log.last_latent is not None
    dec = LatentDecoder(decoder_path)
    grid = dec.decode(log.last_latent[: dec.info.latent_size])
    ext_x, ext_y = dec.info.extent_m
    centre = log.last_latent_pos_enu_m if log.last_latent_pos_enu_m is not None else np.zeros(3)
    extent = (centre[0] - ext_x / 2, centre[0] + ext_x / 2, centre[1] - ext_y / 2, centre[1] + ext_y / 2)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.4))
    for ax, mode in zip(axes, ("max", "slab"), strict=True):
        im = ax.imshow(top_view(grid, mode), origin="lower", extent=extent, vmin=0, vmax=1, cmap="gray_r")
        ax.plot(centre[0], centre[1], "r+", ms=10)
        ax.set_title("max over z" if mode == "max" else "slab at the vehicle")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    fig.colorbar(im, ax=axes, label="occupancy probability", shrink=0.8)
    fig.suptitle("last latent decoded (what the vehicle saw)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ the report


@dataclass
class Report:
    """What :func:`build_report` wrote.

    Attributes:
        summary: the headline numbers.
        figures: figure name -> PNG path.
        markdown: the Markdown file.
    """

    summary: dict[str, Any]
    figures: dict[str, Path]
    markdown: Path


def _fmt(v: Any, spec: str = ".2f") -> str:
    if isinstance(v, float):
        return f"{v:{spec}}" if math.isfinite(v) else "n/a"
    return str(v)


def build_report(
    tlog: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    world_kind: str | None = None,
    world_seed: int = 0,
    decoder: str | os.PathLike[str] | None = None,
    recording: str | os.PathLike[str] | None = None,
) -> Report:
    """Writes the post-flight report of a tlog.

    Args:
        tlog: the recorded flight.
        out_dir: where to write the PNGs and ``report.md`` (created).
        world_kind: the sim_bridge world kind flown in, for the obstacles under the trajectory.
        world_seed: its seed.
        decoder: decoder.onnx, to draw the last latent.
        recording: the onboard flight recording (rerun ``.rrd``) of the same flight; the report says where it
            is and how to open it (``latentpilot-view``). When None, ``<tlog stem>.rrd`` beside the tlog is
            used if it exists.

    Returns:
        The summary and the files.

    Raises:
        FileNotFoundError: ``recording`` was given and does not exist.
    """
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = load_flight(tlog)
    summary = summarize(log)
    notes: list[str] = []
    world = None
    if world_kind is not None:
        world = _world_obstacles(world_kind, world_seed)
        if world is None:
            notes.append(f"world {world_kind!r} not drawn: sim_bridge is not installed")
    figures = {
        name: out / f"{name}.png"
        for name in ("trajectory", "altitude", "speed", "setpoint_rate", "onboard_health", "modes")
    }
    _plot_trajectory(log, figures["trajectory"], world)
    for kind in ("altitude", "speed", "setpoint_rate"):
        _plot_series(log, figures[kind], kind)
    _plot_health(log, figures["onboard_health"])
    _plot_modes(log, figures["modes"])
    if decoder is not None and log.last_latent is not None:
        figures["latent"] = out / "latent.png"
        _plot_latent(log, figures["latent"], Path(decoder))
    elif decoder is not None:
        notes.append("no latent (DEBUG_FLOAT_ARRAY) in the log: latent view not drawn")
    rrd = find_recording(tlog, recording)
    md = out / "report.md"
    text = _markdown(log, summary, figures, notes, world_kind, world_seed)
    if rrd is not None:
        summary["recording"] = str(rrd)
        text += _recording_markdown(rrd)
    md.write_text(text)
    return Report(summary, figures, md)


def find_recording(
    tlog: str | os.PathLike[str], recording: str | os.PathLike[str] | None = None
) -> Path | None:
    """The flight recording a report links to: ``recording`` if given, else ``<tlog stem>.rrd`` beside the tlog.

    Raises:
        FileNotFoundError: ``recording`` was given and does not exist.
    """
    if recording is not None:
        p = Path(recording)
        if not p.is_file():
            raise FileNotFoundError(f"recording {p} not found")
        return p.resolve()
    beside = Path(tlog).with_suffix(".rrd")
    return beside.resolve() if beside.is_file() else None


def _recording_markdown(rrd: Path) -> str:
    """The report's section on the flight recording: where it is, the command that opens it, what it holds."""
    import shlex

    quoted = shlex.quote(str(rrd))
    lines = [
        "",
        "## Flight recording",
        "",
        f"Recording: `{rrd}` ({rrd.stat().st_size / 1e6:.1f} MB, rerun .rrd).",
        "",
        "Open it in rerun's viewer, the latent decoded beside the world (needs rerun-sdk, the `record` extra):",
        "",
        "```",
        f"latentpilot-view {quoted}",
        "```",
        "",
        f"Without a display: `latentpilot-view {quoted} --web` serves the web viewer; "
        f"`latentpilot-view {quoted} --summary` prints what it holds.",
    ]
    # The summary needs rerun-sdk, which the ground station does not otherwise need; without it, or with a file
    # rerun cannot read, the report still links the recording and says why it has no summary.
    try:
        from groundstation.recording_reader import summarize

        s = summarize(rrd)
    except Exception as exc:
        lines += ["", f"(Not summarised here: {exc}.)"]
    else:
        first, last = s.span_s
        span = f"{first:.1f} to {last:.1f} s" if math.isfinite(first) else "no timed data"
        lines += [
            "",
            f"It holds {s.ticks} ticks and {s.scans} scans ({s.voxel_frames} with voxels), flight time {span}, "
            f"{len(s.events)} events; decoded latents: "
            + ("yes" if s.has_decoded else "not yet (latentpilot-view decodes them when it opens the file)")
            + ".",
        ]
    return "\n".join(lines) + "\n"


def _markdown(
    log: FlightLog,
    s: dict[str, Any],
    figures: dict[str, Path],
    notes: list[str],
    world_kind: str | None,
    world_seed: int,
) -> str:
    lines = [f"# Flight report: {log.path.name}", ""]
    if world_kind is not None:
        lines += [f"World: `{world_kind}` seed {world_seed}.", ""]
    lines += ["| figure | value |", "|---|---|"]
    rows = [
        ("duration", f"{_fmt(s['duration_s'], '.1f')} s"),
        ("max altitude", f"{_fmt(s.get('max_altitude_m', math.nan))} m"),
        ("max speed", f"{_fmt(s.get('max_speed_m_s', math.nan))} m/s"),
        ("mean speed", f"{_fmt(s.get('mean_speed_m_s', math.nan))} m/s"),
        ("horizontal path", f"{_fmt(s.get('horizontal_path_m', math.nan))} m"),
        ("time armed", f"{_fmt(s['armed_s'], '.1f')} s"),
        (
            "setpoint rate while armed (median / min)",
            f"{_fmt(s['setpoint_rate_hz_median_armed'], '.0f')} / {_fmt(s['setpoint_rate_hz_min_armed'], '.0f')} Hz",
        ),
        ("latents received", f"{s['latents_received']} ({_fmt(s['latent_rate_hz'], '.1f')} Hz)"),
        ("onboard heartbeats", str(s["onboard_heartbeats"])),
        ("battery used", f"{_fmt(s.get('battery_used_pct', math.nan), '.0f')} %"),
        ("warnings (STATUSTEXT severity <= WARNING)", str(s["statustext_warnings"])),
    ]
    if "start_enu_m" in s:
        rows.append(("start / end ENU", f"{_xyz(s['start_enu_m'])} / {_xyz(s['end_enu_m'])} m"))
    lines += [f"| {a} | {b} |" for a, b in rows]
    lines += ["", "## Modes", "", "| from (s) | to (s) | mode | armed |", "|---|---|---|---|"]
    lines += [
        f"| {seg.start_s:.1f} | {seg.end_s:.1f} | {seg.mode} | {'yes' if seg.armed else 'no'} |"
        for seg in log.mode_segments()
    ]
    if log.commands:
        lines += ["", "## Operator commands", "", "| time (s) | command | result |", "|---|---|---|"]
        lines += [f"| {t:.1f} | {name} | {res} |" for t, name, res in log.commands]
    lines += ["", "## Onboard figures", ""]
    if s["onboard"]:
        lines += ["| name | last | min | max |", "|---|---|---|---|"]
        lines += [
            f"| {name} | {v['last']:.3f} | {v['min']:.3f} | {v['max']:.3f} |"
            for name, v in s["onboard"].items()
        ]
    else:
        lines.append("No NAMED_VALUE_FLOAT from the onboard computer in this log.")
    lines += ["", "## Figures", ""]
    lines += [f"![{name}]({p.name})" for name, p in figures.items()]
    if log.statustexts:
        lines += ["", "## STATUSTEXT (last 40)", "", "```"]
        comp_names = {AUTOPILOT_COMPONENT: "autopilot", ONBOARD_COMPONENT: "onboard"}
        for st in log.statustexts[-40:]:
            lines.append(
                f"{st.time_s:7.1f} s  {comp_names.get(st.component, st.component)} "
                f"{SEVERITY_NAMES.get(st.severity, st.severity)}: {st.text}"
            )
        lines.append("```")
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _xyz(v: list[float]) -> str:
    return "(" + ", ".join(f"{c:.2f}" for c in v) + ")"


@dataclass(frozen=True)
class ReportConfig:
    """What ``latentpilot-gcs-report`` draws beside the tlog (its flags are derived from this).

    Attributes:
        out_dir: output folder (none: <tlog stem>_report next to the tlog)
        world_kind: sim_bridge world kind flown in (draws its obstacles)
        world_seed: world seed
        decoder_path: decoder.onnx, to draw the last latent
        recording_path: the flight's recording (.rrd) to link to (none: <tlog stem>.rrd beside the tlog, if any)
    """

    out_dir: Path | None = field(default=None, metadata=flag(name="--out", metavar="OUT"))
    world_kind: str | None = field(default=None, metadata=flag(name="--world", metavar="WORLD"))
    world_seed: int = field(default=0, metadata=flag(name="--seed", metavar="SEED"))
    decoder_path: Path | None = field(default=None, metadata=flag(name="--decoder", metavar="DECODER"))
    recording_path: Path | None = field(default=None, metadata=flag(name="--recording", metavar="RECORDING"))


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-gcs-report``."""
    p = argparse.ArgumentParser(prog="latentpilot-gcs-report", description="Post-flight report from a .tlog.")
    p.add_argument("tlog", type=Path)
    add_config_flags(p, ReportConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns 0, or 1 with a message when the log cannot be read."""
    p = build_arg_parser()
    args = p.parse_args(argv)
    cfg = config_from_args(p, args, base=ReportConfig())
    out = cfg.out_dir or args.tlog.with_name(args.tlog.stem + "_report")
    try:
        rep = build_report(
            args.tlog, out, cfg.world_kind, cfg.world_seed, cfg.decoder_path, cfg.recording_path
        )
    except (OSError, ValueError) as exc:
        print(f"latentpilot-gcs-report: {exc}", file=sys.stderr)
        return 1
    s = rep.summary
    print(
        f"report: {rep.markdown} ({len(rep.figures)} figures); {s['duration_s']:.1f} s, max altitude "
        f"{_fmt(s.get('max_altitude_m', math.nan))} m, max speed {_fmt(s.get('max_speed_m_s', math.nan))} m/s, "
        f"modes {' -> '.join(dict.fromkeys(s['modes']))}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
