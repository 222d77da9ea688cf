"""``latentpilot-gcs``'s command line: flags (the link's from ``MonitorConfig``), the live or plain view, the
scripted commands, the summary and the exit status. ``groundstation.monitor.main`` runs it (the entry point and
``python -m groundstation.monitor``); the module docstring there shows the usage.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from configflags import add_config_flags, config_from_args
from groundstation.monitor import Monitor, MonitorConfig
from groundstation.operator_commands import COMMANDS, CommandScript, ScriptedCommand

__all__ = ["build_arg_parser", "default_decoder_path", "main"]


@contextlib.contextmanager
def _cbreak(stream: TextIO) -> Iterator[int | None]:
    """Puts a TTY into cbreak mode (single key presses, no echo) and restores it; yields its fd or None."""
    if not stream.isatty():
        yield None
        return
    try:
        import termios
        import tty
    except ImportError:  # not POSIX: no key commands, the view still runs
        yield None
        return
    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield fd
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _read_keys(fd: int | None) -> str:
    if fd is None:
        return ""
    ready, _, _ = select.select([fd], [], [], 0)
    return os.read(fd, 32).decode("utf-8", "ignore") if ready else ""


def default_decoder_path() -> Path | None:
    """The shipped decoder (``onboard/models/decoder.onnx`` of this distribution), if installed.

    Located with ``importlib.util.find_spec`` so the onboard package is not imported (its dependencies are not
    the ground station's).
    """
    spec = importlib.util.find_spec("onboard")
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        p = Path(location) / "models" / "decoder.onnx"
        if p.is_file():
            return p
    return None


# MonitorConfig fields without a flag: the tlog has its own (--tlog, --no-tlog), the rest keep their defaults.
_CLI_EXCLUDED_FIELDS = (
    "tlog_path",
    "target_component",
    "heartbeat_rate_hz",
    "ack_timeout_s",
    "command_attempts",
    "onboard_component",
    "mission_timeout_s",
    "mission_retries",
    "record_sent",
)


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-gcs``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-gcs",
        description=(
            "Ground station on the GCS MAVLink port (as QGroundControl connects): live view of the autopilot "
            "and the onboard computer, the decoded latent, a .tlog recording and operator commands."
        ),
        epilog="keys in the live view: a arm, t takeoff, o offboard, h hold, l land, r rtl, D disarm, "
        "v max/slab view, q quit",
    )
    p.add_argument("--port", type=int, default=14550, help="GCS UDP port to listen on (default 14550)")
    p.add_argument("--host", default="0.0.0.0", help="address to listen on (default 0.0.0.0)")
    p.add_argument(
        "--tlog", type=Path, default=None, help="record to this .tlog (default out/gcs/<time>.tlog)"
    )
    p.add_argument("--no-tlog", action="store_true", help="do not record")
    p.add_argument(
        "--decoder", type=Path, default=None, help="decoder.onnx (default: the shipped one if any)"
    )
    p.add_argument(
        "--view", choices=("max", "slab"), default="max", help="latent top view: max over z or slab"
    )
    p.add_argument("--plain", action="store_true", help="a text line per second instead of the live view")
    p.add_argument("--duration", type=float, default=None, help="exit after this many seconds")
    p.add_argument(
        "--command",
        action="append",
        default=[],
        metavar="NAME[:E,N,U[;E,N,U]][@T]",
        help=f"operator command to send ({', '.join(COMMANDS)}); @T: T s after the first heartbeat; repeatable. "
        "Retasking the onboard computer (component 191) in flight: goto:E,N,U sends one goal, E,N,U = east, "
        "north, up in metres in the vehicle's local frame (as latentpilot-onboard --goals), as COMMAND_INT "
        "MAV_CMD_DO_REPOSITION in MAV_FRAME_LOCAL_NED; mission:E,N,U;E,N,U uploads a goal list with the MAVLink "
        "mission protocol (MAV_CMD_NAV_WAYPOINT items, MAV_FRAME_LOCAL_NED). Each prints ACCEPTED or the refusal "
        "(DENIED, TEMPORARILY_REJECTED; INVALID, UNSUPPORTED, ... for a mission) with the onboard computer's "
        "reason, e.g. a goal outside its map or too far; quote a mission for the shell (';')",
    )
    p.add_argument(
        "--takeoff-alt", type=float, default=None, help="takeoff height above home (default MIS_TAKEOFF_ALT)"
    )
    # The link's settings, declared once in MonitorConfig (--url, --sysid, --signing-key).
    add_config_flags(p, MonitorConfig, exclude=_CLI_EXCLUDED_FIELDS)
    return p


class _StartRefused(Exception):
    """A start-up problem, told to the operator in one line (exit status 2)."""


def _open_decoder(path: Path | None) -> Any:
    """The latent decoder (``--decoder``, else the shipped one if installed), None without one."""
    decoder_path = path or default_decoder_path()
    if decoder_path is None:
        return None
    from groundstation.latent_view import DecoderError, LatentDecoder

    try:
        return LatentDecoder(decoder_path)
    except DecoderError as exc:
        raise _StartRefused(str(exc)) from exc


def _open_monitor(cfg: MonitorConfig, latent_size: int) -> Monitor:
    try:
        return Monitor(cfg, latent_size=latent_size)
    except (PermissionError, ValueError) as exc:
        # The loader's messages name the file and the problem, never the key.
        raise _StartRefused(str(exc)) from exc
    except OSError as exc:
        key = cfg.signing_key_path
        what = "signing key" if key and exc.filename == str(key) else cfg.url
        raise _StartRefused(f"cannot open {what}: {exc}") from exc


def _run_plain(
    mon: Monitor,
    view: Any,
    script: CommandScript,
    stop: threading.Event,
    duration_s: float | None,
    out: TextIO,
) -> None:
    """A text line per second, STATUSTEXTs and events as they come, until ``stop`` or ``duration_s``."""
    from groundstation import display

    mon.on_event = lambda text: print(f"[gcs] {text}", file=out, flush=True)
    start = time.monotonic()
    next_line = start
    printed_texts = 0
    while not stop.is_set():
        now = time.monotonic()
        if duration_s is not None and now - start >= duration_s:
            break
        mon.poll(0.05)
        script.step(mon, now)
        new_texts = mon.state.statustext_count - printed_texts
        if new_texts > 0:
            for st in list(mon.state.statustexts)[-new_texts:]:
                print(display.statustext_line(st), file=out, flush=True)
            printed_texts = mon.state.statustext_count
        if now >= next_line:
            next_line += 1.0
            print(display.plain_line(mon.state, now - start, view, now), file=out, flush=True)


def _report(
    mon: Monitor, script: CommandScript, cfg: MonitorConfig, duration_s: float | None, out: TextIO
) -> int:
    """Prints the summary and each scripted command's outcome; returns the exit status."""
    tlog = cfg.tlog_path
    summary = (
        f"[gcs] done: {mon.received} messages received, {mon.sent} sent"
        + (
            f", {mon.rejected_signature} rejected by signing ({mon.replayed} replayed)"
            if mon.signing_enabled
            else ""
        )
        + (f", tlog {tlog} ({mon.tlog.frames if mon.tlog else 0} frames)" if tlog else "")
    )
    print(summary, file=out, flush=True)
    for h in [*script.done, *([script.current] if script.current else [])]:
        print(f"[gcs] command {h.describe()}", file=out, flush=True)
    if script.items or not script.all_accepted:
        print("[gcs] FAILED: not every scripted command was accepted", file=out, flush=True)
        return 1
    if duration_s is not None and mon.state.autopilot.last_heartbeat_s is None:
        print(f"[gcs] FAILED: no autopilot heartbeat on {cfg.url}", file=out, flush=True)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Runs the ground station until q, Ctrl-C, SIGTERM or ``--duration``.

    Returns:
        0; 1 when a scripted command was not accepted, or (with ``--duration``) no autopilot was ever heard;
        2 for bad arguments or an unusable decoder.
    """
    from groundstation import display

    parser = build_arg_parser()
    args = parser.parse_args(argv)
    tlog = None
    if not args.no_tlog:
        tlog = args.tlog or Path("out/gcs") / time.strftime("flight-%Y%m%d-%H%M%S.tlog")
    cfg = config_from_args(
        parser, args, base=MonitorConfig(url=f"udpin:{args.host}:{args.port}", tlog_path=tlog)
    )
    try:
        script = CommandScript([ScriptedCommand.parse(c) for c in args.command], args.takeoff_alt)
        decoder = _open_decoder(args.decoder)
        mon = _open_monitor(cfg, decoder.info.latent_size if decoder else 50)
    except (ValueError, _StartRefused) as exc:
        print(f"latentpilot-gcs: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    out = sys.stdout
    view = display.LatentCache(decoder, args.view)
    try:
        if not args.plain and out.isatty():
            display.run_dashboard(mon, view, script.step, stop, args.duration, _read_keys, _cbreak)
        else:
            _run_plain(mon, view, script, stop, args.duration, out)
    finally:
        for signum, handler in old.items():
            signal.signal(signum, handler)
        mon.close()
    return _report(mon, script, cfg, args.duration, out)
