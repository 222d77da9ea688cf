"""The flight recorder's flying side: what the tick and the perception thread hand over, and nothing more.

The tick and the perception worker call :meth:`FlightRecorder.tick`, :meth:`FlightRecorder.scan` and
:meth:`FlightRecorder.event` with references to arrays they never write again (or small copies). Each call
sends one record on a non-blocking socket and returns: a full socket drops the record and counts it, so a slow
disk or a stalled writer never holds up a tick. Serialising to the file (rerun's ``.rrd``, see
``onboard.recording.writer``) happens in a **child process**, not a thread: rerun's Python logging is mostly
interpreter work, and a writer thread holding the GIL would delay the tick by up to the interpreter's switch
interval (5 ms) whenever the tick wakes while the writer runs. The child is started with ``spawn`` (the flight
process has threads; forking it would copy their locks) before arming, and imports rerun there; this module
imports nothing beyond the standard library and numpy, so the runtime's dependencies stay as they are unless a
recording is asked for.

Counts: ``queued``/``dropped`` per kind here, ``written`` per kind from the writer (reported when it closes),
so a reader can check that the file holds every record the runtime did not drop.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import multiprocessing as mp
import pickle
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# The kinds of record, in the order the counts are reported.
KINDS: tuple[str, ...] = ("tick", "scan", "event")
# The largest message on the recorder's socket: a scan with its grid is well under it.
MAX_MESSAGE_BYTES = 1 << 20


class RecorderError(RuntimeError):
    """The recorder cannot start (rerun missing, an unwritable path, a writer that does not come up)."""


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    """What to record and where.

    Attributes:
        path: the ``.rrd`` file (parent folders are made); None streams only (``live_url``).
        live_url: a rerun viewer's gRPC address to stream to as well (``rerun+http://HOST:9876/proxy``, what
            ``latentpilot-view --live`` prints); None records to the file only.
        queue_size: records the writer holds before it drops new ones (about 8 s of a 50 Hz flight with 10 Hz
            scans at the default); what it dropped is counted in ``RecorderStats.dropped_by_writer``.
        point_stride_rows: every n-th LiDAR row goes into the recorded point cloud.
        point_stride_columns: every n-th LiDAR column goes into it (4 x 8: 1 024 points of an OS1-64 frame,
            the largest channel of a recording all the same; docs/results/flight_recorder.md has the sizes).
        voxels_every_n_scans: the TSDF's occupied voxels in 3-D at every n-th scan.
        grid_every_n_voxel_scans: the whole TSDF state grid (free, occupied, unknown) at every n-th of those.
        tick_batch_s: ticks are written in batches this long (one call per channel per batch).
        ticks_per_message: ticks that cross to the writer in one message: one send (a system call, at which
            the tick can lose the GIL to the perception thread) every so many ticks instead of every tick.
        application_id: rerun's application id (the viewer groups recordings by it).
        recording_name: shown in the viewer; the flight's start time by default.
        airframe_half_size_m: half extents of the box drawn for the vehicle.
        lossless: wait for the writer instead of dropping records: for offline replays and evaluation
            episodes, which have no deadline; never in flight (a stalled writer would stall the tick).
        decoder_path: a decoder.onnx: the writer decodes each recorded latent into ``world/decoded`` (in its
            own process, at the voxel rate); None leaves that to ``latentpilot-view``, which decodes offline.
    """

    path: Path | None
    live_url: str | None = None
    queue_size: int = 512
    point_stride_rows: int = 4
    point_stride_columns: int = 8
    voxels_every_n_scans: int = 5
    grid_every_n_voxel_scans: int = 2
    tick_batch_s: float = 0.5
    ticks_per_message: int = 5
    application_id: str = "latentpilot"
    recording_name: str = ""
    airframe_half_size_m: tuple[float, float, float] = (0.17, 0.17, 0.06)
    lossless: bool = False
    decoder_path: Path | None = None

    def __post_init__(self) -> None:
        if self.path is None and self.live_url is None:
            raise RecorderError("a recording needs a file (path) or a live viewer (live_url), or both")
        if self.path is not None and Path(self.path).suffix != ".rrd":
            raise RecorderError(f"recording path must end in .rrd (rerun's format), got {self.path}")
        if self.queue_size < 8:
            raise RecorderError(f"queue_size must be at least 8, got {self.queue_size}")
        for name in (
            "point_stride_rows",
            "point_stride_columns",
            "voxels_every_n_scans",
            "grid_every_n_voxel_scans",
            "ticks_per_message",
        ):
            if getattr(self, name) < 1:
                raise RecorderError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not (math.isfinite(self.tick_batch_s) and 0.0 < self.tick_batch_s <= 10.0):
            raise RecorderError(f"tick_batch_s must be in (0, 10] s, got {self.tick_batch_s}")


@dataclass(frozen=True, slots=True)
class StaticInfo:
    """What does not change during a flight, sent to the writer once at start.

    Attributes:
        ray_origins_sensor_m: (H, W, 3) LiDAR ray origins, sensor frame.
        ray_directions_sensor: (H, W, 3) unit ray directions, sensor frame.
        grid_shape_zyx: the TSDF (and the encoder's) grid.
        voxel_size_m: its voxel edge.
        reach_radius_m: the goal sphere.
        observation_slices: name -> (start, stop) of the agent's observation vector.
        models: what flies (file names, code revisions), for the recording's header.
    """

    ray_origins_sensor_m: npt.NDArray[np.float32]
    ray_directions_sensor: npt.NDArray[np.float32]
    grid_shape_zyx: tuple[int, int, int]
    voxel_size_m: float
    reach_radius_m: float
    observation_slices: dict[str, tuple[int, int]] = field(default_factory=dict)
    models: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One control tick as the runtime saw and decided it. Vectors ENU; ``nan`` where there was none.

    Attributes:
        time_s: the tick's time since the flight started, s.
        phase: the runtime's phase.
        position_enu_m: state estimate, m.
        velocity_enu_m_s: m/s.
        quat_enu_flu: attitude (w, x, y, z).
        state_age_s: age of the newest state sample, s.
        goal_enu_m: the goal flown to.
        observation: the agent's input vector (a copy), empty when the agent did not run.
        agent_accel_enu_m_s2: the agent's raw command, m/s^2.
        recovery_accel_enu_m_s2: after the stuck recovery (and the jerk limiter), before the guard.
        flown_accel_enu_m_s2: after the guard: what the setpoint was made of (the brake's when braking).
        guard_point_enu_m: the obstacle voxel whose constraint the guard enforced, if it changed the command.
        guarded: the guard changed the command.
        recovering: the recovery decided the command.
        braking: the tick sent brake-and-hover (bad inputs, a failing agent, the end hover).
        setpoint_quat_enu_flu: the attitude setpoint sent (w, x, y, z).
        setpoint_thrust_norm: its normalised thrust.
        fault: the runtime's fault flags (``runtime.Fault`` value).
    """

    time_s: float
    phase: str
    position_enu_m: FloatArray
    velocity_enu_m_s: FloatArray
    quat_enu_flu: FloatArray
    state_age_s: float
    goal_enu_m: FloatArray
    observation: npt.NDArray[np.float32]
    agent_accel_enu_m_s2: FloatArray
    recovery_accel_enu_m_s2: FloatArray
    flown_accel_enu_m_s2: FloatArray
    guard_point_enu_m: FloatArray
    guarded: bool
    recovering: bool
    braking: bool
    setpoint_quat_enu_flu: FloatArray
    setpoint_thrust_norm: float
    fault: int


@dataclass(frozen=True, slots=True)
class ScanRecord:
    """One integrated LiDAR scan and what perception made of it.

    Attributes:
        time_s: the scan's (middle) time since the flight started, s.
        range_m: (H, W) destaggered ranges, m (0: no return); the receiver's array, never written again (the
            recorder keeps only the recorded rows and columns, ``point_stride_*``).
        sensor_position_enu_m: sensor pose at the scan's middle.
        sensor_quat_enu: (w, x, y, z).
        grid_state: (Z, Y, X) uint8 TSDF voxels: 0 observed free, 1 observed occupied, 2 unknown; None at
            scans whose voxels are not recorded (``voxels_every_n_scans``).
        grid_origin_index: integer world index of the grid's corner voxel (x, y, z).
        latent: the encoder's output for this scan.
        tsdf_ms: the TSDF update's duration.
        encode_ms: the encoder's.
    """

    time_s: float
    range_m: npt.NDArray[np.float32]
    sensor_position_enu_m: FloatArray
    sensor_quat_enu: FloatArray
    grid_state: npt.NDArray[np.uint8] | None
    grid_origin_index: tuple[int, int, int]
    latent: npt.NDArray[np.float32]
    tsdf_ms: float
    encode_ms: float


@dataclass(frozen=True, slots=True)
class EventRecord:
    """A mission or mode event (a phase change, a STATUSTEXT the runtime sent, a new goal list)."""

    time_s: float
    text: str
    goals_enu_m: tuple[tuple[float, float, float], ...] = ()


@dataclass
class RecorderStats:
    """What the recorder did: per kind, queued and dropped on the flying side, written by the writer.

    Attributes:
        queued: records handed to the writer's socket.
        dropped: records dropped on the flying side because the socket was full (the writer stalled).
        dropped_by_writer: records the writer received but dropped, its own queue being full.
        written: records the writer put in the file (from the writer at close; empty if it never reported).
        path: the file.
        bytes: its size at close.
        writer_error: what went wrong in the writer, if anything.
        close_s: how long closing (draining the queue, flushing the file) took.
    """

    queued: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
    dropped_by_writer: dict[str, int] = field(default_factory=dict)
    written: dict[str, int] = field(default_factory=dict)
    path: str = ""
    bytes: int = 0
    writer_error: str = ""
    close_s: float = 0.0


_FIELDS: dict[str, tuple[str, ...]] = {
    "tick": TickRecord.__slots__,
    "scan": ScanRecord.__slots__,
    "event": EventRecord.__slots__,
}
# The vectors of a tick, in the order pack_tick lays them out, with their lengths.
_TICK_VECTORS: tuple[tuple[str, int], ...] = (
    ("position_enu_m", 3),
    ("velocity_enu_m_s", 3),
    ("quat_enu_flu", 4),
    ("goal_enu_m", 3),
    ("agent_accel_enu_m_s2", 3),
    ("recovery_accel_enu_m_s2", 3),
    ("flown_accel_enu_m_s2", 3),
    ("guard_point_enu_m", 3),
    ("setpoint_quat_enu_flu", 4),
)
_TICK_SCALARS: tuple[str, ...] = (
    "time_s",
    "state_age_s",
    "setpoint_thrust_norm",
    "guarded",
    "recovering",
    "braking",
    "fault",
)
_TICK_PACKED = sum(n for _, n in _TICK_VECTORS) + len(_TICK_SCALARS)


def pack_tick(record: TickRecord) -> tuple[bytes, str, bytes]:
    """A tick as (its numbers as float64 bytes, phase, observation as float32 bytes): what crosses to the writer.

    Bytes, not arrays: pickling a bytes object is a copy, pickling a small array costs tens of microseconds
    of interpreter work, at the tick rate.
    """
    packed = np.empty(_TICK_PACKED)
    at = 0
    for name, n in _TICK_VECTORS:
        packed[at : at + n] = getattr(record, name)
        at += n
    for name in _TICK_SCALARS:
        packed[at] = float(getattr(record, name))
        at += 1
    return packed.tobytes(), record.phase, np.asarray(record.observation, dtype=np.float32).tobytes()


def unpack_tick(fields: tuple[bytes, str, bytes]) -> TickRecord:
    """The inverse of :func:`pack_tick`."""
    raw, phase, observation = fields
    packed = np.frombuffer(raw, dtype=np.float64)
    values: dict[str, Any] = {"phase": phase, "observation": np.frombuffer(observation, dtype=np.float32)}
    at = 0
    for name, n in _TICK_VECTORS:
        values[name] = packed[at : at + n]
        at += n
    for name in _TICK_SCALARS:
        values[name] = float(packed[at])
        at += 1
    for name in ("guarded", "recovering", "braking"):
        values[name] = bool(values[name])
    values["fault"] = int(values["fault"])
    return TickRecord(**values)


def unpack(kind: str, fields: Any) -> list[TickRecord] | ScanRecord | EventRecord:
    """A message as it came off the socket: a batch of ticks, a scan or an event."""
    if kind == "tick":
        return [unpack_tick(f) for f in fields]
    if kind == "scan":
        values = list(fields)
        if values[4] is not None:
            shape, unknown_bits, occupied_bits = values[4]
            n = int(np.prod(shape))
            grid = np.unpackbits(occupied_bits, count=n).reshape(shape)
            grid[np.unpackbits(unknown_bits, count=n).reshape(shape).astype(bool)] = 2
            values[4] = grid
        return ScanRecord(*values)
    return EventRecord(*fields)


def rerun_available() -> bool:
    """Whether rerun-sdk is installed (the ``record`` extra)."""
    return importlib.util.find_spec("rerun") is not None


def send_message(sock: socket.socket, message: object) -> None:
    """Sends one pickled message on a SOCK_SEQPACKET socket (raises BlockingIOError when it is full)."""
    sock.send(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def receive_message(sock: socket.socket, timeout_s: float | None) -> Any:
    """Receives one message; raises TimeoutError when none comes within ``timeout_s``, EOFError on close."""
    ready, _, _ = select.select([sock], [], [], timeout_s)
    if not ready:
        raise TimeoutError
    data = sock.recv(MAX_MESSAGE_BYTES)
    if not data:
        raise EOFError
    return pickle.loads(data)


class FlightRecorder:
    """Records a flight to a rerun file (and/or a live viewer) from a writer process.

    The records cross on a Unix SOCK_SEQPACKET socket pair: each ``send`` is one whole record or nothing
    (a full socket raises at once, the record is dropped and counted), with no thread on the flying side; the
    writer drains it into a bounded queue of its own (``queue_size`` records) from a reader thread, so a
    writer busy with rerun loses nothing while the kernel's buffer (about 200 kB) is small.

    Args:
        config: what to record and where.
        static: the sensor's rays, the grid, the goal radius (sent once).
        start_timeout_s: how long :meth:`start` waits for the writer to report that it is recording.

    Raises:
        RecorderError: rerun-sdk is not installed.
    """

    def __init__(self, config: RecorderConfig, static: StaticInfo, start_timeout_s: float = 60.0) -> None:
        if not rerun_available():
            raise RecorderError(
                "recording needs rerun-sdk: pip install 'latentpilot[record]' (or drop --record)"
            )
        self.config = config
        self.stats = RecorderStats(path=str(config.path or ""))
        self._static = static
        self._start_timeout_s = start_timeout_s
        self._ctx = mp.get_context("spawn")
        self._sock, self._child_sock = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._process: Any = None
        self._closed = False
        self._started = False
        self._ticks: list[tuple[bytes, str, bytes]] = []

    @property
    def pid(self) -> int | None:
        """The writer process's id, once started."""
        return None if self._process is None else int(self._process.pid)

    def start(self) -> None:
        """Starts the writer and waits until it has opened its sinks (call before arming).

        Raises:
            RecorderError: the writer failed to start (its reason) or did not report in time.
        """
        from onboard.recording import writer

        if self.config.path is not None:
            try:
                Path(self.config.path).parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise RecorderError(f"cannot create the recording's folder: {exc}") from exc
        self._process = self._ctx.Process(
            target=writer.writer_main,
            args=(self.config, self._static, self._child_sock),
            name="flight-recorder",
            daemon=True,
        )
        self._process.start()
        self._child_sock.close()  # the child has its own copy; ours would keep the pair open after it dies
        try:
            status, detail = receive_message(self._sock, self._start_timeout_s)
        except (TimeoutError, EOFError, OSError):
            self._kill()
            raise RecorderError(
                f"the recorder's writer did not start within {self._start_timeout_s:.0f} s"
            ) from None
        if status != "ready":
            self._kill()
            raise RecorderError(f"the recorder's writer failed to start: {detail}")
        self._sock.setblocking(self.config.lossless)
        self._started = True

    def _put(self, kind: str, fields: Any, count: int = 1) -> None:
        if self._closed or not self._started:
            return
        try:
            send_message(self._sock, (kind, fields))
        except (BlockingIOError, OSError):
            # Full (the writer is behind or stalled), or gone: the flight goes on, the loss is counted.
            self.stats.dropped[kind] += count
            return
        self.stats.queued[kind] += count

    def _send_ticks(self) -> None:
        ticks, self._ticks = self._ticks, []
        if ticks:
            self._put("tick", ticks, len(ticks))

    # Records go over as plain tuples (a dataclass would pickle through Python-level __getstate__), a
    # tick's numbers as bytes (a small array costs tens of microseconds to pickle, a bytes object a copy).

    def tick(self, record: TickRecord) -> None:
        """Hands over one tick (sent with the next ``ticks_per_message - 1``); never blocks (a full socket drops
        the batch, counted)."""
        if self._closed or not self._started:
            return
        self._ticks.append(pack_tick(record))
        if len(self._ticks) >= self.config.ticks_per_message:
            self._send_ticks()

    def scan(self, record: ScanRecord) -> None:
        """Hands over one scan, its range image cut to the recorded rows and columns; never blocks."""
        cfg = self.config
        fields = [getattr(record, name) for name in _FIELDS["scan"]]
        # A strided copy: an eighth of the image crosses to the writer, not the whole 128 kB.
        fields[1] = np.ascontiguousarray(
            record.range_m[:: cfg.point_stride_rows, :: cfg.point_stride_columns]
        )
        if record.grid_state is not None:
            # Two bit planes (unknown, occupied): 16 kB instead of 64 kB in the socket's small buffer.
            grid = record.grid_state
            fields[4] = (grid.shape, np.packbits(grid == 2), np.packbits(grid == 1))
        self._put("scan", tuple(fields))

    def event(self, record: EventRecord) -> None:
        """Hands over one event; never blocks."""
        self._put("event", tuple([getattr(record, name) for name in _FIELDS["event"]]))

    def close(self, timeout_s: float = 30.0) -> RecorderStats:
        """Lets the writer drain what it has, flush and close the file; returns the counts.

        A writer that does not finish within ``timeout_s`` is killed (what it had not flushed is lost, and
        ``writer_error`` says so). Safe to call twice.
        """
        if self._closed:
            return self.stats
        t0 = time.monotonic()
        if self._started:
            self._send_ticks()  # what the last, partial batch holds
        self._closed = True
        if not self._started:
            self._sock.close()
            self._child_sock.close()  # never handed to a writer (start() not called, or it failed)
            return self.stats
        self._sock.settimeout(timeout_s)
        try:
            send_message(self._sock, ("close", None))
            status, detail = receive_message(self._sock, timeout_s)
            if status == "closed":
                self.stats.written = {k: int(v) for k, v in detail["written"].items()}
                self.stats.dropped_by_writer = {k: int(v) for k, v in detail["dropped"].items()}
            else:
                self.stats.writer_error = str(detail)
        except (TimeoutError, OSError):
            self.stats.writer_error = f"the writer did not finish within {timeout_s:.0f} s"
        except EOFError:
            self.stats.writer_error = "the writer exited without closing the recording"
        self._process.join(timeout=5.0)
        self._kill()
        self._sock.close()
        if self.config.path is not None:
            with contextlib.suppress(OSError):
                self.stats.bytes = Path(self.config.path).stat().st_size
        self.stats.close_s = time.monotonic() - t0
        return self.stats

    def _kill(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5.0)
