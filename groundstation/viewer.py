"""``latentpilot-view``: a flight recording (rerun ``.rrd``) in rerun's viewer, with the latent decoded.

Three uses::

    latentpilot-view out/flight.rrd [--decoder d.onnx]   # decode the latents, open the viewer with the layout
    latentpilot-view out/flight.rrd --summary            # channels, counts, time span, events: no display
    latentpilot-view --live [--port 9876]                # a viewer waiting for latentpilot-onboard --record-live

**Recorded file.** The onboard recorder (``onboard.recording``) stores the encoder's latent at every scan
(``perception/latent``) but usually not what it means: decoding costs the flying computer time, so it is left
to the ground. When the recording has no ``world/decoded`` data, each latent is decoded with decoder.onnx
(``groundstation.latent_view.LatentDecoder``, onnxruntime only); the surface of its occupied voxels
(``onboard.recording.writer.decoded_surface``) is drawn as boxes at ``world/decoded``, at the latent's
``flight_time``. The decoder's grid is vehicle-centred and world-axis-aligned (axes z, y, x, ENU): voxel
(k, j, i) of a latent has its centre at ``(origin_index_xyz + (i, j, k) + 0.5) * voxel_size_m``, with the
grid origin (corner voxel index, ``perception/grid_origin_index``) that the recorder writes at the same scan;
a latent without one (recordings from before the origin was written at every scan) is placed at the origin
recorded nearest in time, and counted. The boxes go to a companion file ``FLIGHT.decoded.rrd`` (rewritten at each opening)
with the flight's application id and recording id, so that rerun's viewer merges the two files into one
recording; the companion also carries the layout (``onboard.recording.layout.blueprint``) as the active
blueprint. The viewer is rerun's own (the ``rerun``
binary of rerun-sdk, run as a child process); ``--web`` serves rerun's web viewer instead, for a machine
without a display, and ``--no-open`` writes the companion and prints the command that opens both files.

**Live flight.** ``--live`` starts rerun's viewer listening for the recorder's gRPC stream with the layout
loaded, and prints the address for ``latentpilot-onboard --record-live URL``
(``RecorderConfig.live_url``). The live stream carries no decoded latents unless the recorder decodes them
(``RecorderConfig.decoder_path``).

**Summary.** ``--summary`` prints what a recording holds (``groundstation.recording_reader.summarize``).

Expected failures (a missing or unreadable file, rerun-sdk or onnxruntime not installed, no decoder, a
decoder that does not fit the recording) print one line on stderr and exit with 2.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from configflags import add_config_flags, config_from_args, flag
from groundstation.recording_reader import (
    INSTALL_HINT,
    PROG,
    RecordingContents,
    ViewerError,
    companion_path,
    format_summary,
    import_rerun,
    read_contents,
    summarize,
)
from onboard.recording import layout as L

DEFAULT_GRPC_PORT = 9876  # rerun's viewer listens here by default
DEFAULT_WEB_PORT = 9090  # rerun's web viewer's HTTP port by default
DEFAULT_BIND = "127.0.0.1"


@dataclass(frozen=True)
class ViewerConfig:
    """How ``latentpilot-view`` decodes, opens and serves a recording (its flags are derived from this).

    Attributes:
        decoder_path: decoder.onnx for the recorded latents (none: the shipped onboard/models/decoder.onnx)
        decode: decode the recorded latents into FLIGHT.decoded.rrd first (--no-decode: open the recording as
            it is)
        decode_every: decode every N-th latent only (a smaller companion file for a long flight; 1: all)
        open_viewer: open the viewer (--no-open: write FLIGHT.decoded.rrd and print the command that opens it)
        web: serve rerun's web viewer instead of opening a window
        grpc_port: the viewer's gRPC port (none: rerun's default, 9876)
        web_port: the web viewer's HTTP port
        bind: address the live or web servers listen on (loopback; 0.0.0.0 to serve other machines)
    """

    decoder_path: Path | None = field(default=None, metadata=flag(name="--decoder", metavar="DECODER"))
    decode: bool = True
    decode_every: int = field(default=1, metadata=flag(metavar="N"))
    open_viewer: bool = field(default=True, metadata=flag(name="--open"))
    web: bool = False
    grpc_port: int | None = field(default=None, metadata=flag(name="--port", metavar="PORT"))
    web_port: int = field(default=DEFAULT_WEB_PORT, metadata=flag(metavar="WEB_PORT"))
    bind: str = field(default=DEFAULT_BIND, metadata=flag(metavar="BIND"))


@dataclass(frozen=True, slots=True)
class CompanionResult:
    """What :func:`write_companion` wrote.

    Attributes:
        path: the companion file.
        recording_id: the flight's recording id, which the companion shares.
        decoded: ``world/decoded`` entries written (one per recorded latent).
        voxels: boxes drawn over all of them.
        origin_from_nearest_scan: latents with no grid origin recorded at their own time, placed at the
            origin recorded nearest in time (the recorder writes the origin only with the voxels, every
            ``voxels_every_n_scans``-th scan); 0 when every scan has its origin.
        non_finite: latents with non-finite values, written as an empty decoded grid.
    """

    path: Path
    recording_id: str
    decoded: int
    voxels: int
    origin_from_nearest_scan: int
    non_finite: int


def default_decoder() -> Path | None:
    """The shipped decoder (``onboard/models/decoder.onnx``), found as ``latentpilot-gcs`` finds it."""
    from groundstation.gcs_cli import default_decoder_path

    return default_decoder_path()


def _load_decoder(path: Path) -> Any:
    try:
        from groundstation.latent_view import DecoderError, LatentDecoder
    except ImportError as exc:  # onnxruntime
        raise ViewerError(f"decoding needs onnxruntime ({exc})") from None
    try:
        return LatentDecoder(path)
    except (DecoderError, ImportError) as exc:
        raise ViewerError(str(exc)) from None


def _check_decoder_fits(decoder: Any, c: RecordingContents, path: Path) -> float:
    """The voxel edge to place boxes with, once the decoder is known to describe the recorded grid."""
    info = decoder.info
    recorded_shape = c.properties.get("grid_shape_zyx")
    if recorded_shape is not None and tuple(int(v) for v in recorded_shape) != tuple(info.grid_shape):
        raise ViewerError(
            f"{decoder.path}: decodes a {tuple(info.grid_shape)} grid, {path} recorded "
            f"{tuple(int(v) for v in recorded_shape)}: not the decoder of the models that flew"
        )
    voxel_m = float(c.properties.get("voxel_size_m", info.voxel_size_m))
    if not math.isclose(voxel_m, info.voxel_size_m, rel_tol=1e-6):
        raise ViewerError(
            f"{decoder.path}: voxels of {info.voxel_size_m} m, {path} recorded {voxel_m} m voxels"
        )
    sizes = {int(z.shape[0]) for _, z in c.latents}
    if sizes - {info.latent_size}:
        raise ViewerError(
            f"{path}: latents of {sorted(sizes)} values, {decoder.path} takes {info.latent_size}"
            + (f" (models that flew: {c.properties['models']})" if c.properties.get("models") else "")
        )
    return voxel_m


def _origin_at(
    t_ns: int, origins: dict[int, tuple[int, int, int]], times: npt.NDArray[np.int64]
) -> tuple[tuple[int, int, int], bool]:
    """The grid origin recorded at ``t_ns``, else the one recorded nearest in time; and whether it was exact."""
    exact = origins.get(t_ns)
    if exact is not None:
        return exact, True
    i = int(np.searchsorted(times, t_ns))
    candidates = [k for k in (i - 1, i) if 0 <= k < times.size]
    nearest = min(candidates, key=lambda k: abs(int(times[k]) - t_ns))
    return origins[int(times[nearest])], False


def write_companion(
    path: str | os.PathLike[str],
    decoder_path: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    batch_latents: int = 64,
    every_n: int = 1,
) -> CompanionResult:
    """Decodes the recorded latents into ``world/decoded`` boxes, in a companion file of the same recording.

    The boxes are those the recorder's own decoding draws (``onboard.recording.writer.decoded_surface``: the
    occupied voxels with a free neighbour, its colour, half a voxel each way), sent as columns on ``flight_time`` only: logged one
    by one, each would also be stamped on rerun's ``log_time`` with the time of decoding.

    Args:
        path: the flight's ``.rrd``.
        decoder_path: decoder.onnx (the one of the encoder that flew).
        out: the companion file; ``FLIGHT.decoded.rrd`` beside the flight by default.
        batch_latents: latents per ``send_columns`` call (bounds the memory of a long flight).
        every_n: decode every n-th latent only (the first, then every n-th after it), for a smaller companion
            (its size: docs/results/flight_recorder.md).

    Returns:
        What was written.

    Raises:
        ViewerError: unreadable recording, no grid origin recorded, a decoder that does not load or does not
            fit the recording, rerun-sdk or onnxruntime missing.
    """
    from onboard.recording import writer

    rr = import_rerun()
    p = Path(path)
    target = Path(out) if out is not None else companion_path(p)
    contents = read_contents(p, with_latents=True)
    if contents.latents and not contents.origins:
        raise ViewerError(f"{p}: latents but no grid origin ({L.GRID_ORIGIN}) recorded: cannot place them")
    decoder = _load_decoder(Path(decoder_path))
    voxel_m = _check_decoder_fits(decoder, contents, p)
    origin_times = np.array(sorted(contents.origins), dtype=np.int64)
    if every_n < 1:
        raise ViewerError(f"decode every n-th latent: n must be at least 1, got {every_n}")
    latents = sorted(contents.latents, key=lambda item: item[0])[::every_n]
    target.parent.mkdir(parents=True, exist_ok=True)
    # Written beside the target and renamed at the end: a companion that exists is a complete one.
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial.rrd")
    rec = rr.RecordingStream(
        contents.application_id, recording_id=contents.recording_id, send_properties=False
    )
    nearest = non_finite = voxels = 0
    try:
        rec.save(str(partial))
        rec.send_blueprint(L.blueprint(with_decoded=True), make_active=True, make_default=True)
        # One size and colour for every box, static: the viewer repeats a single instance over all of them.
        rec.log(
            L.DECODED,
            rr.Boxes3D.from_fields(half_sizes=[[0.5 * voxel_m] * 3], colors=[writer.DECODED_RGBA]),
            static=True,
        )
        for start in range(0, len(latents), max(1, batch_latents)):
            times_ns: list[int] = []
            centres: list[npt.NDArray[np.float32]] = []
            for t_ns, z in latents[start : start + max(1, batch_latents)]:
                origin, exact = _origin_at(t_ns, contents.origins, origin_times)
                nearest += not exact
                if np.all(np.isfinite(z)):
                    mask = writer.decoded_surface(decoder.decode(z))
                    centres.append(writer.voxel_centres_enu_m(mask, origin, voxel_m))
                else:
                    # An empty grid rather than none: the viewer would otherwise keep showing the previous one.
                    centres.append(np.zeros((0, 3), dtype=np.float32))
                    non_finite += 1
                times_ns.append(t_ns)
            counts = [int(c.shape[0]) for c in centres]
            voxels += sum(counts)
            rec.send_columns(
                L.DECODED,
                indexes=[rr.TimeColumn(L.TIMELINE, duration=np.array(times_ns, dtype="timedelta64[ns]"))],
                columns=rr.Boxes3D.columns(centers=np.concatenate(centres)).partition(counts),
            )
        rec.flush()
        rec.disconnect()
        os.replace(partial, target)
    except BaseException:
        with contextlib.suppress(Exception):
            rec.disconnect()
        partial.unlink(missing_ok=True)
        raise
    return CompanionResult(target, contents.recording_id, len(latents), voxels, nearest, non_finite)


# ------------------------------------------------------------------------------------------ the viewer


def rerun_executable() -> str:
    """The ``rerun`` viewer binary of the installed rerun-sdk (its ``rerun_cli`` package), else on PATH.

    Raises:
        ViewerError: neither exists.
    """
    spec = importlib.util.find_spec("rerun_cli")
    name = "rerun.exe" if sys.platform.startswith("win") else "rerun"
    for location in (spec.submodule_search_locations or []) if spec is not None else []:
        candidate = Path(location) / name
        if candidate.is_file():
            return str(candidate)
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError(f"rerun's viewer is not installed: {INSTALL_HINT}")
    return found


def _url_host(bind: str) -> str:
    """The host a client on this machine dials for a server bound to ``bind``."""
    return "127.0.0.1" if bind in ("0.0.0.0", "", "::") else bind


def live_url(port: int = DEFAULT_GRPC_PORT, host: str = "127.0.0.1") -> str:
    """The gRPC address of a viewer, as the recorder takes it (``RecorderConfig.live_url``)."""
    netloc = f"[{host}]" if ":" in host else host
    return f"rerun+http://{netloc}:{port}/proxy"


def web_viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The web viewer's address, pointed at the gRPC server it is served with."""
    netloc = f"[{host}]" if ":" in host else host
    return f"http://{netloc}:{web_port}/?url={urllib.parse.quote(live_url(grpc_port, host), safe='')}"


def open_command(
    files: Sequence[str | os.PathLike[str]],
    *,
    web: bool = False,
    port: int | None = None,
    web_port: int = DEFAULT_WEB_PORT,
    bind: str = DEFAULT_BIND,
    executable: str | None = None,
) -> list[str]:
    """The command line that opens recordings in rerun's viewer (or serves them to its web viewer).

    Args:
        files: ``.rrd`` (and ``.rbl``) files; files of one recording id are merged by the viewer.
        web: serve the web viewer over HTTP (and the files over gRPC) instead of opening a window.
        port: the gRPC port (rerun's default when None).
        web_port: the web viewer's HTTP port.
        bind: the address the servers listen on with ``web`` (loopback by default; ``0.0.0.0`` for others).
        executable: the rerun binary; :func:`rerun_executable` when None.
    """
    cmd = [executable or rerun_executable()]
    if web:
        cmd += ["--serve-web", "--bind", bind, "--port", str(port or DEFAULT_GRPC_PORT)]
        cmd += ["--web-viewer-port", str(web_port)]
    elif port is not None:
        cmd += ["--port", str(port)]
    return cmd + [str(f) for f in files]


def live_command(
    layout_rbl: str | os.PathLike[str],
    *,
    port: int = DEFAULT_GRPC_PORT,
    web: bool = False,
    web_port: int = DEFAULT_WEB_PORT,
    bind: str = DEFAULT_BIND,
    executable: str | None = None,
) -> list[str]:
    """The command line of a viewer that waits for a live flight's gRPC stream, with the layout loaded.

    Args:
        layout_rbl: the layout as a rerun blueprint file (:func:`write_layout`).
        port: the gRPC port the recorder streams to.
        web: serve the web viewer (and a gRPC server) instead of opening a window.
        web_port: the web viewer's HTTP port.
        bind: the address to listen on: loopback for a SITL on this machine, ``0.0.0.0`` (or this machine's
            address) for a vehicle on the network.
        executable: the rerun binary; :func:`rerun_executable` when None.
    """
    cmd = [executable or rerun_executable(), "--bind", bind, "--port", str(port)]
    if web:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    return [*cmd, str(layout_rbl)]


def write_layout(path: str | os.PathLike[str], application_id: str = "latentpilot") -> Path:
    """Writes the viewer layout (``onboard.recording.layout.blueprint()``) as a rerun blueprint file (.rbl)."""
    import_rerun()
    p = Path(path)
    L.blueprint(with_decoded=True).save(application_id, str(p))
    return p


def _require_display() -> None:
    """Fails early, before any decoding, where rerun's native viewer cannot open a window (Linux without X or
    Wayland); elsewhere the viewer itself reports it."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ViewerError("no display (DISPLAY, WAYLAND_DISPLAY) for rerun's viewer: use --web, or --no-open")


def _viewer_env() -> dict[str, str]:
    # RERUN_APP_ONLY tells the binary it runs as an app (no analytics opt-in prompt), as rerun.spawn does. Only
    # the child gets it: with it in its environment, a Python process fails to import rerun-sdk (0.31 and 0.41).
    return {**os.environ, "RERUN_APP_ONLY": "true"}


def _spawn(command: Sequence[str]) -> subprocess.Popen[bytes]:
    # A session of its own: Ctrl-C reaches this process, which then stops the viewer (and nothing else).
    return subprocess.Popen(list(command), env=_viewer_env(), start_new_session=True)


def wait_listening(host: str, port: int, process: Any, timeout_s: float) -> bool:
    """Waits until something accepts TCP connections on (host, port); False if ``process`` exits or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            return False
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.5):
            return True
        time.sleep(0.1)
    return False


def stop(process: Any, timeout_s: float = 5.0) -> int:
    """Stops a viewer this module started (SIGINT, as Ctrl-C would; then kill); returns its exit code."""
    if process.poll() is None:
        with contextlib.suppress(OSError):
            process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=timeout_s)
    return int(process.returncode)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP raise KeyboardInterrupt meanwhile: the viewer runs in a session of its own, and a
    server left behind by a killed ``latentpilot-view`` would hold its ports."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run_foreground(process: Any) -> int:
    """Waits for the viewer to be closed; Ctrl-C (or SIGTERM) stops it. Returns 0, or 1 if the viewer failed."""
    try:
        with _terminate_as_interrupt():
            code = int(process.wait())
    except KeyboardInterrupt:
        stop(process)
        return 0
    if code != 0:
        print(f"{PROG}: rerun's viewer exited with code {code} (no display here? try --web)", file=sys.stderr)
        return 1
    return 0


# ------------------------------------------------------------------------------------------ CLI


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-view``."""
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Opens a flight recording (.rrd from the onboard recorder) in rerun's viewer with the latent decoded "
            "beside the world, waits for a live flight (--live), or summarises a recording as text (--summary)."
        ),
        epilog=(
            "live: latentpilot-view --live, then latentpilot-onboard --record-live URL with the URL it prints. "
            "Files of one recording id are merged by the viewer: FLIGHT.rrd and its FLIGHT.decoded.rrd open as one."
        ),
    )
    p.add_argument("recording", nargs="?", type=Path, help="the flight's .rrd")
    p.add_argument("--live", action="store_true", help="start a viewer waiting for a live flight's stream")
    p.add_argument("--summary", action="store_true", help="print what the recording holds; no viewer")
    add_config_flags(p, ViewerConfig)
    return p


def _open_recording(path: Path, cfg: ViewerConfig) -> int:
    files = [path]
    summary = summarize(path, with_companion=False)
    if not (cfg.web or not cfg.open_viewer):
        _require_display()
    if summary.decoded == 0 and summary.scans > 0 and cfg.decode:
        decoder_path = cfg.decoder_path or default_decoder()
        if decoder_path is None:
            raise ViewerError(
                "no decoder: pass --decoder decoder.onnx (the shipped onboard/models/decoder.onnx is not "
                "installed), or --no-decode"
            )
        result = write_companion(path, decoder_path, every_n=cfg.decode_every)
        files.append(result.path)
        print(
            f"wrote {result.path}: {result.decoded} decoded latents ({result.voxels} voxels), decoder {decoder_path}"
        )
        if result.origin_from_nearest_scan:
            print(
                f"  no grid origin recorded at {result.origin_from_nearest_scan} of {result.decoded} scans: "
                "their latents are placed at the origin recorded nearest in time"
            )
        if result.non_finite:
            print(f"  not finite: {result.non_finite} of {result.decoded} latents, drawn empty")
    command = open_command(files, web=cfg.web, port=cfg.grpc_port, web_port=cfg.web_port, bind=cfg.bind)
    if not cfg.open_viewer:
        print(f"open with: {shlex.join(command)}")
        return 0
    process = _spawn(command)
    if cfg.web:
        port = cfg.grpc_port or DEFAULT_GRPC_PORT
        print(f"web viewer: {web_viewer_url(cfg.web_port, port, _url_host(cfg.bind))} (Ctrl-C stops it)")
    sys.stdout.flush()  # the address, before blocking on the viewer (stdout may be a pipe to a log)
    return _run_foreground(process)


def _live(cfg: ViewerConfig) -> int:
    port = cfg.grpc_port or DEFAULT_GRPC_PORT
    host = _url_host(cfg.bind)
    if not cfg.web:
        _require_display()
    with tempfile.TemporaryDirectory(prefix="latentpilot-view-") as tmp:
        layout = write_layout(Path(tmp) / "layout.rbl")
        process: Any = None
        try:
            # One SIGTERM-as-interrupt window from the spawn to the end: a SIGTERM that fell between two
            # windows (after the address is printed, say) would kill this process and orphan the server.
            with _terminate_as_interrupt():
                process = _spawn(
                    live_command(layout, port=port, web=cfg.web, web_port=cfg.web_port, bind=cfg.bind)
                )
                if wait_listening(host, port, process, timeout_s=30.0):
                    print(f"viewer listening on {live_url(port, host)}")
                    if cfg.web:
                        print(f"web viewer: {web_viewer_url(cfg.web_port, port, host)}")
                    print(f"give the runtime: latentpilot-onboard --record-live {live_url(port, host)}")
                    if cfg.bind in ("0.0.0.0", "::"):
                        print(f"  (from another machine: this machine's address instead of {host})")
                    sys.stdout.flush()  # the address, before blocking on the viewer (stdout may be a pipe)
                    return _run_foreground(process)
        except KeyboardInterrupt:
            if process is not None:
                stop(process)
            return 0
        code = stop(process)
        raise ViewerError(f"rerun's viewer did not come up on {host}:{port} (exit code {code}; port taken?)")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point.

    Returns:
        0; 1 when the viewer itself failed; 2 for bad arguments and expected failures (missing or unreadable
        file, rerun-sdk or onnxruntime not installed, no decoder or one that does not fit).
    """
    p = build_arg_parser()
    args = p.parse_args(argv)
    cfg = config_from_args(p, args, base=ViewerConfig())
    if args.live == (args.recording is not None):
        p.error("give either a recording (FLIGHT.rrd) or --live")
    if args.live and (args.summary or not cfg.open_viewer or cfg.decoder_path is not None):
        p.error("--summary, --no-open and --decoder are for a recorded file, not --live")
    try:
        if args.live:
            return _live(cfg)
        if args.summary:
            print(format_summary(summarize(args.recording)))
            return 0
        return _open_recording(args.recording, cfg)
    except ViewerError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
