"""The flight recorder's flying side: what the tick and the perception thread hand over, and nothing more.

The tick and the perception worker call :meth:`FlightRecorder.tick`, :meth:`FlightRecorder.scan` and
:meth:`FlightRecorder.event` with references to arrays they never write again (or small copies). Each call puts
one tuple on a bounded queue with ``put_nowait`` and returns: a full queue drops the record and counts it, so a
slow disk or a stalled writer never holds up a tick. Serialising to the file (rerun's ``.rrd``, see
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
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# The kinds of record, in the order the counts are reported.
KINDS: tuple[str, ...] = ("tick", "scan", "event")


class RecorderError(RuntimeError):
    """The recorder cannot start (rerun missing, an unwritable path, a writer that does not come up)."""


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    """What to record and where.

    Attributes:
        path: the ``.rrd`` file (parent folders are made); None streams only (``live_url``).
        live_url: a rerun viewer's gRPC address to stream to as well (``rerun+http://HOST:9876/proxy``, what
            ``latentpilot-view --live`` prints); None records to the file only.
        queue_size: records waiting for the writer before new ones are dropped (about 5 s of a 50 Hz flight
            with 10 Hz scans at the default).
        point_stride_rows: every n-th LiDAR row goes into the recorded point cloud.
        point_stride_columns: every n-th LiDAR column goes into it.
        voxels_every_n_scans: the TSDF's occupied voxels in 3-D (and its grid) at every n-th scan.
        tick_batch_s: ticks are written in batches this long (one call per channel per batch).
        application_id: rerun's application id (the viewer groups recordings by it).
        recording_name: shown in the viewer; the flight's start time by default.
        airframe_half_size_m: half extents of the box drawn for the vehicle.
        decoder_path: a decoder.onnx: the writer decodes each recorded latent into ``world/decoded`` (in its
            own process, at the voxel rate); None leaves that to ``latentpilot-view``, which decodes offline.
    """

    path: Path | None
    live_url: str | None = None
    queue_size: int = 512
    point_stride_rows: int = 2
    point_stride_columns: int = 4
    voxels_every_n_scans: int = 2
    tick_batch_s: float = 0.5
    application_id: str = "latentpilot"
    recording_name: str = ""
    airframe_half_size_m: tuple[float, float, float] = (0.17, 0.17, 0.06)
    decoder_path: Path | None = None

    def __post_init__(self) -> None:
        if self.path is None and self.live_url is None:
            raise RecorderError("a recording needs a file (path) or a live viewer (live_url), or both")
        if self.path is not None and Path(self.path).suffix != ".rrd":
            raise RecorderError(f"recording path must end in .rrd (rerun's format), got {self.path}")
        if self.queue_size < 8:
            raise RecorderError(f"queue_size must be at least 8, got {self.queue_size}")
        for name in ("point_stride_rows", "point_stride_columns", "voxels_every_n_scans"):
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
        range_m: (H, W) destaggered ranges, m (0: no return); the receiver's array, never written again.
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
        queued: records accepted onto the queue.
        dropped: records dropped because the queue was full (the writer was behind).
        written: records the writer put in the file (from the writer at close; empty if it never reported).
        path: the file.
        bytes: its size at close.
        writer_error: what went wrong in the writer, if anything.
        close_s: how long closing (draining the queue, flushing the file) took.
    """

    queued: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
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
RECORD_TYPES: dict[str, type] = {"tick": TickRecord, "scan": ScanRecord, "event": EventRecord}


def rerun_available() -> bool:
    """Whether rerun-sdk is installed (the ``record`` extra)."""
    return importlib.util.find_spec("rerun") is not None


class FlightRecorder:
    """Records a flight to a rerun file (and/or a live viewer) from a writer process.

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
        self._queue: Any = self._ctx.Queue(maxsize=config.queue_size)
        self._result: Any = self._ctx.Queue(maxsize=4)
        self._process: Any = None
        self._closed = False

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
            args=(self.config, self._static, self._queue, self._result),
            name="flight-recorder",
            daemon=True,
        )
        self._process.start()
        try:
            status, detail = self._result.get(timeout=self._start_timeout_s)
        except queue.Empty:
            self._kill()
            raise RecorderError(
                f"the recorder's writer did not start within {self._start_timeout_s:.0f} s"
            ) from None
        if status != "ready":
            self._kill()
            raise RecorderError(f"the recorder's writer failed to start: {detail}")

    def _put(self, kind: str, record: TickRecord | ScanRecord | EventRecord) -> None:
        if self._closed:
            return
        # A plain tuple of the fields: pickled by C code in the queue's feeder thread, where a dataclass would
        # run Python-level __getstate__ there, holding the GIL the tick needs.
        fields = tuple([getattr(record, name) for name in _FIELDS[kind]])
        try:
            self._queue.put_nowait((kind, fields))
        except queue.Full:
            self.stats.dropped[kind] += 1
            return
        self.stats.queued[kind] += 1

    def tick(self, record: TickRecord) -> None:
        """Hands over one tick; never blocks (a full queue drops it, counted)."""
        self._put("tick", record)

    def scan(self, record: ScanRecord) -> None:
        """Hands over one scan; never blocks."""
        self._put("scan", record)

    def event(self, record: EventRecord) -> None:
        """Hands over one event; never blocks."""
        self._put("event", record)

    def close(self, timeout_s: float = 30.0) -> RecorderStats:
        """Lets the writer drain the queue, flush and close the file; returns the counts.

        A writer that does not finish within ``timeout_s`` is killed (what it had not flushed is lost, and
        ``writer_error`` says so). Safe to call twice.
        """
        if self._closed:
            return self.stats
        self._closed = True
        t0 = time.monotonic()
        if self._process is None:
            return self.stats
        try:
            self._queue.put(("close", None), timeout=timeout_s)
        except queue.Full:
            self.stats.writer_error = f"writer stalled: the queue did not drain within {timeout_s:.0f} s"
        if not self.stats.writer_error:
            remaining = max(0.1, timeout_s - (time.monotonic() - t0))
            try:
                status, detail = self._result.get(timeout=remaining)
                if status == "closed":
                    self.stats.written = {k: int(v) for k, v in detail.items()}
                else:
                    self.stats.writer_error = str(detail)
            except queue.Empty:
                self.stats.writer_error = f"writer did not finish within {timeout_s:.0f} s"
        self._process.join(timeout=5.0)
        self._kill()
        # The feeder thread of the queue must not keep the flight process alive on exit.
        self._queue.cancel_join_thread()
        if self.config.path is not None:
            with contextlib.suppress(OSError):
                self.stats.bytes = Path(self.config.path).stat().st_size
        self.stats.close_s = time.monotonic() - t0
        return self.stats

    def _kill(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5.0)
