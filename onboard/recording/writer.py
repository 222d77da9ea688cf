"""The flight recorder's writer: turns the records into a rerun recording, in a process of its own.

Runs in the child that ``onboard.recording.recorder.FlightRecorder`` starts; nothing here runs in the flight
process. Ticks are buffered and written as columns every ``tick_batch_s`` (one ``send_columns`` per channel per
batch, which is what keeps a 50 Hz flight affordable); scans and events are logged as they come. The entity
paths are ``onboard.recording.layout``'s. The file is rerun's ``.rrd`` (LZ4-compressed chunks of Arrow data),
opened by ``rerun FILE`` and read back with ``rerun.chunk.RrdReader``; the viewer's layout is stored in it as
its default blueprint.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import threading
import uuid
from datetime import UTC, datetime
from typing import Any

import numpy as np
import numpy.typing as npt

from onboard.recording import layout as L
from onboard.recording.recorder import (
    KINDS,
    EventRecord,
    RecorderConfig,
    ScanRecord,
    StaticInfo,
    TickRecord,
    receive_message,
    send_message,
    unpack,
)

# Colours (RGBA) of the 3-D channels.
_LIDAR_RGBA = (80, 170, 255, 255)
_OCCUPIED_RGBA = (255, 140, 40, 150)
DECODED_RGBA = (190, 80, 255, 150)
_GOAL_RGBA = (40, 220, 90, 255)
_GUARD_RGBA = (255, 40, 40, 255)
# A decoded voxel is occupied where the decoder's occupancy probability is at least this.
DECODED_THRESHOLD = 0.5


def quat_wxyz_to_xyzw(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rerun stores quaternions as (x, y, z, w); the project writes (w, x, y, z)."""
    return np.asarray(q, dtype=np.float64)[..., [1, 2, 3, 0]]


def rotate(q_wxyz: npt.NDArray[np.float64], v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotates (N, 3) vectors by one unit quaternion (w, x, y, z)."""
    w, u = float(q_wxyz[0]), np.asarray(q_wxyz[1:], dtype=np.float64)
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)


def voxel_centres_enu_m(
    mask_zyx: npt.NDArray[np.bool_], origin_index_xyz: tuple[int, int, int], voxel_size_m: float
) -> npt.NDArray[np.float32]:
    """Centres of the voxels set in a (Z, Y, X) mask of the grid whose corner voxel has the given index."""
    k, j, i = np.nonzero(mask_zyx)
    idx = np.stack([i, j, k], axis=1) + np.asarray(origin_index_xyz, dtype=np.int64)
    return ((idx + 0.5) * voxel_size_m).astype(np.float32)


def decoded_surface(probabilities_zyx: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
    """The occupied voxels of a decoded latent that a viewer can see: those with a free face-neighbour.

    Unknown space decodes as occupied (the encoder's input counts it so), much of the grid before the vehicle
    has looked round; drawing only its surface keeps what is visible and leaves out what is hidden inside. Voxels on the
    grid's faces count as surface, so the grid's own extent stays visible.
    """
    occupied = np.asarray(probabilities_zyx) >= DECODED_THRESHOLD
    inner = np.ones_like(occupied)
    inner[1:-1, 1:-1, 1:-1] = (
        occupied[:-2, 1:-1, 1:-1]
        & occupied[2:, 1:-1, 1:-1]
        & occupied[1:-1, :-2, 1:-1]
        & occupied[1:-1, 2:, 1:-1]
        & occupied[1:-1, 1:-1, :-2]
        & occupied[1:-1, 1:-1, 2:]
    )
    inner[0, :, :] = inner[-1, :, :] = False
    inner[:, 0, :] = inner[:, -1, :] = False
    inner[:, :, 0] = inner[:, :, -1] = False
    return occupied & ~inner


def log_decoded(
    rec: Any,
    probabilities_zyx: npt.NDArray[np.float32],
    origin_index_xyz: tuple[int, int, int],
    voxel_m: float,
) -> int:
    """Logs a decoded latent as boxes at ``layout.DECODED`` (at the stream's current time); returns the count."""
    import rerun as rr

    centres = voxel_centres_enu_m(decoded_surface(probabilities_zyx), origin_index_xyz, voxel_m)
    rec.log(L.DECODED, rr.Boxes3D(centers=centres, half_sizes=[[0.5 * voxel_m] * 3], colors=DECODED_RGBA))
    return int(centres.shape[0])


class _Writer:
    def __init__(self, config: RecorderConfig, static: StaticInfo) -> None:
        import rerun as rr

        self.rr = rr
        self.config = config
        self.static = static
        self.written = dict.fromkeys(KINDS, 0)
        self._ticks: list[TickRecord] = []
        self._tick_index = 0
        self._scans = 0
        self._voxel_scans = 0
        self._last_goal: tuple[float, ...] | None = None
        self._rays_origin = np.ascontiguousarray(
            static.ray_origins_sensor_m[:: config.point_stride_rows, :: config.point_stride_columns]
        ).reshape(-1, 3)
        self._rays_dir = np.ascontiguousarray(
            static.ray_directions_sensor[:: config.point_stride_rows, :: config.point_stride_columns]
        ).reshape(-1, 3)
        self._decoder: Any = None
        if config.decoder_path is not None:
            from onboard.policy import load_decoder

            self._decoder = load_decoder(config.decoder_path)
        name = config.recording_name or datetime.now(UTC).strftime("flight %Y-%m-%d %H:%M:%S UTC")
        self.rec = rr.RecordingStream(config.application_id, recording_id=str(uuid.uuid4()))
        sinks: list[Any] = []
        if config.path is not None:
            sinks.append(rr.FileSink(str(config.path)))
        if config.live_url is not None:
            sinks.append(rr.GrpcSink(config.live_url))
        self.rec.set_sinks(*sinks, default_blueprint=L.blueprint(with_decoded=True))
        self.rec.send_recording_name(name)
        self._log_static()

    def _log_static(self) -> None:
        rr, rec, st = self.rr, self.rec, self.static
        rec.log(L.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            L.AIRFRAME,
            rr.Boxes3D(half_sizes=[self.config.airframe_half_size_m], colors=(220, 220, 220, 255)),
            static=True,
        )
        for path, names in (
            (L.PLOT_AGENT_ACCEL, ["agent x", "agent y", "agent z"]),
            (L.PLOT_RECOVERY_ACCEL, ["after recovery x", "after recovery y", "after recovery z"]),
            (L.PLOT_FLOWN_ACCEL, ["flown x", "flown y", "flown z"]),
            (L.PLOT_FLAGS, ["guarded", "recovering", "braking"]),
            (L.PLOT_TIMING, ["TSDF ms", "encoder ms"]),
        ):
            rec.log(path, rr.SeriesLines(names=names), static=True)
        rec.send_property(
            "latentpilot",
            rr.AnyValues(
                grid_shape_zyx=list(st.grid_shape_zyx),
                voxel_size_m=st.voxel_size_m,
                reach_radius_m=st.reach_radius_m,
                observation_layout=[f"{k}:{a}:{b}" for k, (a, b) in st.observation_slices.items()],
                models=[f"{k}={v}" for k, v in st.models.items()],
            ),
        )

    # --- records ----------------------------------------------------------------------------------------

    def handle(self, kind: str, record: Any) -> None:
        if kind == "tick":
            self._ticks.extend(record)
            if self._ticks and self._ticks[-1].time_s - self._ticks[0].time_s >= self.config.tick_batch_s:
                self.flush_ticks()
        elif kind == "scan":
            self._scan(record)
        elif kind == "event":
            self._event(record)

    def flush_ticks(self) -> None:
        ticks, self._ticks = self._ticks, []
        if not ticks:
            return
        rr, rec = self.rr, self.rec
        n = len(ticks)
        t = np.array([r.time_s for r in ticks])
        seq = np.arange(self._tick_index, self._tick_index + n)
        self._tick_index += n
        idx = [rr.TimeColumn(L.TIMELINE, duration=t), rr.TimeColumn(L.TICK_SEQUENCE, sequence=seq)]
        pos = np.stack([r.position_enu_m for r in ticks])
        vel = np.stack([r.velocity_enu_m_s for r in ticks])
        quat = np.stack([r.quat_enu_flu for r in ticks])
        agent = np.stack([r.agent_accel_enu_m_s2 for r in ticks])
        recovery = np.stack([r.recovery_accel_enu_m_s2 for r in ticks])
        flown = np.stack([r.flown_accel_enu_m_s2 for r in ticks])
        goal = np.stack([r.goal_enu_m for r in ticks])
        ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
        if np.any(ok):
            ok_idx = [
                rr.TimeColumn(L.TIMELINE, duration=t[ok]),
                rr.TimeColumn(L.TICK_SEQUENCE, sequence=seq[ok]),
            ]
            rec.send_columns(
                L.VEHICLE,
                indexes=ok_idx,
                columns=rr.Transform3D.columns(translation=pos[ok], quaternion=quat_wxyz_to_xyzw(quat[ok])),
            )
            m = int(np.count_nonzero(ok))
            rec.send_columns(
                L.PATH, indexes=ok_idx, columns=rr.Points3D.columns(positions=pos[ok]).partition([1] * m)
            )
            for path, vec, rgba in (
                (L.VELOCITY_ARROW, vel, (230, 230, 230, 255)),
                (L.AGENT_ARROW, agent, (80, 170, 255, 255)),
                (L.FLOWN_ARROW, flown, (255, 200, 40, 255)),
            ):
                v = np.where(np.isfinite(vec[ok]), vec[ok], 0.0)
                rec.send_columns(
                    path,
                    indexes=ok_idx,
                    columns=rr.Arrows3D.columns(origins=pos[ok], vectors=v, colors=[rgba] * m).partition(
                        [1] * m
                    ),
                )
            guard = np.stack([r.guard_point_enu_m for r in ticks])[ok]
            has = np.all(np.isfinite(guard), axis=1)
            rec.send_columns(
                L.GUARD_CONSTRAINT,
                indexes=ok_idx,
                columns=rr.Arrows3D.columns(
                    origins=pos[ok][has],
                    vectors=(guard - pos[ok])[has],
                    colors=[_GUARD_RGBA] * int(has.sum()),
                ).partition(has.astype(np.int64)),
            )
        speed = np.linalg.norm(vel, axis=1)
        goal_dist = np.linalg.norm(goal - pos, axis=1)
        thrust = np.array([r.setpoint_thrust_norm for r in ticks])
        sq = np.stack([r.setpoint_quat_enu_flu for r in ticks])
        # Tilt of the setpoint: the angle between its body z axis and the world's.
        tilt_deg = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (sq[:, 1] ** 2 + sq[:, 2] ** 2), -1.0, 1.0)))
        flags = np.array([[r.guarded, r.recovering, r.braking] for r in ticks], dtype=np.float64)
        for path, values, width in (
            (L.PLOT_AGENT_ACCEL, agent, 3),
            (L.PLOT_RECOVERY_ACCEL, recovery, 3),
            (L.PLOT_FLOWN_ACCEL, flown, 3),
            (L.PLOT_FLAGS, flags, 3),
            (L.PLOT_SPEED, speed, 1),
            (L.PLOT_GOAL_DISTANCE, goal_dist, 1),
            (L.PLOT_THRUST, thrust, 1),
            (L.PLOT_TILT, tilt_deg, 1),
        ):
            cols = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64).reshape(-1))
            rec.send_columns(path, indexes=idx, columns=cols.partition([width] * n) if width > 1 else cols)
        obs_len = [int(r.observation.shape[0]) for r in ticks]
        observation = (
            np.concatenate([r.observation for r in ticks]) if sum(obs_len) else np.zeros(0, np.float32)
        )
        rec.send_columns(
            L.OBSERVATION,
            indexes=idx,
            columns=rr.AnyValues.columns(observation=observation).partition(obs_len),
        )
        # One call per component width: a partition gives every component of a column list the same rows.
        for width, components in (
            (3, {"position_enu_m": pos, "velocity_enu_m_s": vel, "goal_enu_m": goal}),
            (4, {"quat_enu_flu": quat}),
            (
                1,
                {
                    "state_age_s": np.array([r.state_age_s for r in ticks]),
                    "fault": np.array([r.fault for r in ticks], dtype=np.int64),
                },
            ),
        ):
            flat = {k: np.asarray(v).reshape(-1) for k, v in components.items()}
            rec.send_columns(
                L.STATE, indexes=idx, columns=rr.AnyValues.columns(**flat).partition([width] * n)
            )
        for r_i, r in enumerate(ticks):
            g = tuple(float(v) for v in r.goal_enu_m)
            if g != self._last_goal and all(np.isfinite(g)):
                self._last_goal = g
                rec.set_time(L.TIMELINE, duration=float(t[r_i]))
                rec.log(
                    L.GOAL,
                    rr.Points3D([g], radii=[self.static.reach_radius_m], colors=_GOAL_RGBA, labels=["goal"]),
                )
        self.written["tick"] += n

    def _scan(self, s: ScanRecord) -> None:
        rr, rec, st = self.rr, self.rec, self.static
        rec.set_time(L.TIMELINE, duration=s.time_s)
        r = np.asarray(s.range_m, dtype=np.float32).reshape(-1)  # already cut to the recorded rays
        hit = r > 0.0
        pts = self._rays_origin[hit] + self._rays_dir[hit] * r[hit, None]
        world = rotate(s.sensor_quat_enu, pts.astype(np.float64)) + s.sensor_position_enu_m
        rec.log(L.LIDAR_POINTS, rr.Points3D(world.astype(np.float32), radii=[0.02], colors=_LIDAR_RGBA))
        rec.log(L.LATENT, rr.BarChart(np.asarray(s.latent, dtype=np.float32)))
        rec.log(L.PLOT_TIMING, rr.Scalars([s.tsdf_ms, s.encode_ms]))
        # At every scan: where each latent's grid sits (a viewer decoding the latents places them with it).
        rec.log(L.GRID_ORIGIN, rr.AnyValues(origin_index_xyz=list(s.grid_origin_index)))
        if s.grid_state is not None:
            v = st.voxel_size_m
            occupied = voxel_centres_enu_m(s.grid_state == 1, s.grid_origin_index, v)
            rec.log(
                L.TSDF_OCCUPIED,
                rr.Boxes3D(centers=occupied, half_sizes=[[0.5 * v] * 3], colors=_OCCUPIED_RGBA),
            )
            if self._voxel_scans % self.config.grid_every_n_voxel_scans == 0:
                rec.log(L.TSDF_GRID, rr.Tensor(s.grid_state, dim_names=("z", "y", "x")))
            self._voxel_scans += 1
            if self._decoder is not None:
                log_decoded(rec, self._decoder.decode(s.latent), s.grid_origin_index, v)
        self._scans += 1
        self.written["scan"] += 1

    def _event(self, e: EventRecord) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time(L.TIMELINE, duration=e.time_s)
        rec.log(L.EVENTS, rr.TextLog(e.text))
        if e.goals_enu_m:
            rec.log(L.GOALS, rr.Points3D(list(e.goals_enu_m), radii=[0.08], colors=_GOAL_RGBA))
        self.written["event"] += 1

    def close(self) -> None:
        self.flush_ticks()
        self.rec.flush()
        with contextlib.suppress(Exception):
            self.rec.disconnect()


def _yield_to_the_flight() -> None:
    """Makes this process (and the threads it starts) the scheduler's last choice.

    Each record the flight sends wakes the reader thread here; at normal priority the kernel may run it at
    once on the sender's core, pre-empting the tick mid-way. SCHED_IDLE (Linux) runs it only when nothing else
    wants the core; elsewhere the lowest nice level does what it can. Lowering one's own priority needs no
    privileges.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        with contextlib.suppress(OSError):
            os.nice(19)


def writer_main(config: RecorderConfig, static: StaticInfo, sock: socket.socket) -> None:
    """The writer process: opens the sinks, reports "ready", writes records until "close", reports counts.

    A reader thread drains the socket into a bounded queue as fast as records come (the flying side's
    socket buffer is small), while this thread writes. Every failure is reported on the socket as
    ``("error", text)``; nothing is raised into the void.
    """
    # Ctrl-C in the terminal reaches the whole process group; the flight process decides when to close.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _yield_to_the_flight()
    try:
        writer = _Writer(config, static)
    except Exception as exc:
        send_message(sock, ("error", f"{type(exc).__name__}: {exc}"))
        return
    records: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=config.queue_size)
    dropped = dict.fromkeys(KINDS, 0)

    def read() -> None:
        while True:
            try:
                kind, fields = receive_message(sock, None)
            except (EOFError, OSError):
                kind, fields = "close", None  # the flight process is gone: close what we have
            if kind == "close":
                records.put((kind, fields))  # blocking: the close must not be dropped
                return
            try:
                records.put((kind, fields), block=config.lossless)
            except queue.Full:
                dropped[kind] += len(fields) if kind == "tick" else 1  # a tick message is a batch

    send_message(sock, ("ready", ""))
    reader = threading.Thread(target=read, name="recorder-reader", daemon=True)
    reader.start()
    try:
        while True:
            try:
                kind, fields = records.get(timeout=config.tick_batch_s)
            except queue.Empty:
                writer.flush_ticks()  # a quiet spell: the live viewer still sees the newest ticks
                continue
            if kind == "close":
                break
            writer.handle(kind, unpack(kind, fields))
        writer.close()
    except Exception as exc:
        with contextlib.suppress(OSError):
            send_message(sock, ("error", f"{type(exc).__name__}: {exc}"))
        return
    with contextlib.suppress(OSError):
        sock.setblocking(True)
        send_message(sock, ("closed", {"written": dict(writer.written), "dropped": dropped}))
