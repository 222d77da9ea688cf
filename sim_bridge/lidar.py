"""Simulated Ouster OS1 LiDAR for the MuJoCo SITL: rolling-shutter ray casting and real Ouster UDP packets.

The sensor stands in for hardware (DESIGN.md, "LiDAR" wire contract). It serves the sensor metadata JSON an
OS1 serves, and it streams lidar packets that ``ouster.sdk.core`` decodes exactly as it decodes a real OS1's
stream. Nothing here is shared with ``onboard/``; the two sides agree only on what the metadata says.

Geometry (ouster-sdk 1.0 ``XYZLut``; ``shared/reference/tsdf_lidar.md`` 3.2). For the staggered pixel
(row r, measurement column c) the SDK maps a range to the sensor-frame point
``p(range) = p0[r, c] + range * dir[r, c]``.
The beam leaves the *beam origin*, ``lidar_origin_to_beam_origin_mm`` (n) off the lidar axis, so
``p0 = beam_origin - n * dir``, and a surface at distance ``t`` from the beam origin reads ``range = t + n``.
Rather than re-deriving this from the angles, the simulator evaluates the SDK's own ``XYZLut`` at two ranges
and recovers ``dir`` and ``p0`` per pixel: whatever the SDK believes, the simulator casts.

Rays are cast by one of two casters with the same answers: the analytic one of ``sim_bridge.raycast``
(closed forms for the worlds' planes, boxes, cylinders and spheres; the default where a scene allows it) or
``mujoco.mj_multiRay`` (any MJCF scene; the reference the analytic one is tested against). Both take one ray
origin per call, but the 16 columns of a packet have 16 beam origins on a 15.8 mm circle. Each packet is therefore cast from the least-squares point ``o_k`` closest to all of its
pixel lines, and a hit at distance ``t`` is reported as ``range = t + dot(o_k - p0, dir)``, the range whose
XYZLut point is the hit projected onto the pixel's line. XYZLut(range) then lands within
``max_origin_error_m`` (about 1.5 mm, computed at start-up) of the simulated hit point.

Timing (rolling shutter). A frame lasts ``1 / rate_hz``; column c is measured at
``t_frame + c * period / columns``, and these are the column timestamps on the wire (ns of sim time: the
sensor's clock is the simulator's). Each packet of ``columns_per_packet`` columns is cast with one
call once sim time reaches the middle of its columns, at the pose in ``MjData`` then. Its UDP
payload is released once sim time reaches the end of its last column, when a real sensor puts it on the
wire. A frame (``SimLidarFrame``) is complete with its last packet.

Intensity channels are synthetic and merely plausible: reflectivity from the geom colour's luminance (0-100,
the Lambertian scale of Ouster's calibrated reflectivity), signal ~ reflectivity * cos(incidence) / range^2,
and a constant near-IR ambient level. This project's consumers use only RANGE.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import mujoco
import numpy as np
import numpy.typing as npt
import ouster.sdk.core as core

from sim_bridge.lidar_config import (
    FRAME_ID_MODULO,
    LidarConfig,
    UdpProfile,
    make_sensor_info,
    metadata_json,
    write_metadata,
)
from sim_bridge.lidar_udp import LidarUdpSender
from sim_bridge.raycast import (
    PrimitiveCaster,
    RayBundle,
    UnsupportedGeomError,
    analytic_packet,
    packet_ranges,
)

__all__ = [
    "CASTERS",
    "CasterName",
    "LidarConfig",
    "LidarStats",
    "LidarUdpSender",
    "SimLidarFrame",
    "SimulatedOusterLidar",
    "UdpProfile",
    "make_sensor_info",
    "metadata_json",
    "write_metadata",
]

# Column status word of a valid LEGACY column (0xFFFFFFFF); the SDK also treats bit 0 as "valid" for newer
# profiles, so the same value works for both profiles supported here.
_STATUS_VALID: Final = 0xFFFFFFFF
# A signal of this many photons comes back from a reflectivity-100 target at 1 m, head on (synthetic scale).
_SIGNAL_AT_1M: Final = 60000.0
_NEAR_IR_AMBIENT: Final = 40

CasterName = Literal["auto", "analytic", "mujoco"]
"""Which ray caster a simulated sensor uses: ``analytic`` (``sim_bridge.raycast``, planes, boxes, cylinders and
spheres only), ``mujoco`` (``mj_multiRay``, any MJCF scene, the reference) or ``auto`` (analytic where the
scene allows it)."""
CASTERS: Final = ("auto", "analytic", "mujoco")


@dataclass(frozen=True)
class SimLidarFrame:
    """One finished revolution, for in-process users (training) that skip the packets.

    Attributes:
        frame_id: Frame id as on the wire (wraps at 65536).
        timestamps_ns: Column timestamps (columns,), uint64, sim time in ns.
        range_mm: Range image (beams, columns), uint32 mm, staggered as on the wire (0 = no return).
        range_m_destaggered: The same ranges destaggered with the metadata's pixel shifts, float32 m.
        packet_time_ns: Sim time (packets,) at which each packet was cast; the poses below were sampled then.
        packet_position_enu_m: Sensor-frame origin in the world (ENU) for each packet, (packets, 3).
        packet_quat_enu_sensor: Sensor attitude (w, x, y, z), sensor -> ENU, for each packet, (packets, 4).
    """

    frame_id: int
    timestamps_ns: npt.NDArray[np.uint64]
    range_mm: npt.NDArray[np.uint32]
    range_m_destaggered: npt.NDArray[np.float32]
    packet_time_ns: npt.NDArray[np.int64]
    packet_position_enu_m: npt.NDArray[np.float64]
    packet_quat_enu_sensor: npt.NDArray[np.float64]

    @property
    def position_enu_m_first(self) -> npt.NDArray[np.float64]:
        """Sensor position when the frame's first packet (first columns) was cast."""
        return self.packet_position_enu_m[0]

    @property
    def quat_enu_sensor_first(self) -> npt.NDArray[np.float64]:
        """Sensor attitude when the frame's first packet was cast."""
        return self.packet_quat_enu_sensor[0]

    @property
    def position_enu_m_last(self) -> npt.NDArray[np.float64]:
        """Sensor position when the frame's last packet (last columns) was cast."""
        return self.packet_position_enu_m[-1]

    @property
    def quat_enu_sensor_last(self) -> npt.NDArray[np.float64]:
        """Sensor attitude when the frame's last packet was cast."""
        return self.packet_quat_enu_sensor[-1]


@dataclass
class _FrameBuffer:
    """Arrays of the revolution being cast."""

    index: int
    start_ns: int
    timestamps_ns: npt.NDArray[np.uint64]
    range_mm: npt.NDArray[np.uint32]
    noise_m: npt.NDArray[np.float32]
    keep: npt.NDArray[np.bool_]
    packet_time_ns: npt.NDArray[np.int64]
    packet_position_enu_m: npt.NDArray[np.float64]
    packet_quat_enu_sensor: npt.NDArray[np.float64]


@dataclass
class LidarStats:
    """Counters of a simulated sensor.

    Attributes:
        packets_cast: Packets ray-cast so far.
        late_packets: Packets cast after the next packet's trigger time had already passed (caller too slow).
        frames_completed: Frames finished.
        frames_skipped: Whole frames skipped because ``advance`` was called more than a frame late.
        frames_dropped: Finished frames dropped from a full ``completed_frames`` queue (nobody read them).
        payloads_built: UDP payloads built.
    """

    packets_cast: int = 0
    late_packets: int = 0
    frames_completed: int = 0
    frames_skipped: int = 0
    frames_dropped: int = 0
    payloads_built: int = 0


_SLOT_CACHE: dict[LidarConfig, tuple[list[_PacketSlot], float]] = {}


@dataclass(frozen=True)
class _PacketSlot:
    """Precomputed, pose-independent ray geometry of one packet position in the frame."""

    columns: slice
    origin_sensor_m: npt.NDArray[np.float64]
    dirs_sensor: npt.NDArray[np.float64]
    bundle: RayBundle
    range_offset_m: npt.NDArray[np.float64]
    trigger_offset_ns: int
    release_offset_ns: int


class SimulatedOusterLidar:
    """A spinning Ouster OS1 in a MuJoCo world, mounted on the site ``site_name``.

    The site's frame is the Ouster *sensor* frame (x forward, y left, z up, origin at the base of the sensor).
    Drive it with ``advance(time_ns)`` after every physics step; see the module docstring for the timing.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        config: LidarConfig | None = None,
        *,
        rng: np.random.Generator,
        site_name: str = "lidar",
        exclude_body: str | int | None = None,
        emit_packets: bool = True,
        update_kinematics: bool = True,
        on_frame: Callable[[SimLidarFrame], None] | None = None,
        max_queued_frames: int = 8,
        geomgroup: npt.ArrayLike | None = None,
        caster: CasterName = "auto",
    ) -> None:
        """Creates the sensor and precomputes its ray geometry from the SDK's XYZ lookup table.

        Args:
            model: MuJoCo model holding the site.
            data: MuJoCo data whose kinematics (``site_xpos``, ``geom_xpos``, ...) are cast against.
            config: Sensor configuration (default OS1-64, 512x10).
            rng: Random generator for range noise and dropouts (the only randomness here).
            site_name: Name of the MuJoCo site whose frame is the Ouster sensor frame.
            exclude_body: Body whose geoms the rays ignore (the vehicle): a name, an id, ``None`` for the body
                carrying the site, or -1 to exclude nothing. MuJoCo excludes one body only, not its children.
            emit_packets: Build UDP payloads; training sets False and reads ``completed_frames`` only.
            update_kinematics: Run ``mj_kinematics`` before each cast (32 times a frame), so rays and pose
                match ``data.qpos`` at ``time_ns``. Plain ``mj_step`` leaves the kinematics of the step's
                start (``data.time - timestep``) in ``data``; pass False only if the caller refreshes them.
            on_frame: Called with each finished frame (in addition to queueing it).
            max_queued_frames: Bound of the ``completed_frames`` queue; older unread frames are dropped.
            geomgroup: Optional 6 flags of geom groups to cast against (MuJoCo's ``geomgroup``); default all.
            caster: ``"analytic"`` casts with ``sim_bridge.raycast`` (closed forms for planes, boxes, cylinders
                and spheres; the same hits as ``mj_multiRay`` to rounding, cheaper), ``"mujoco"``
                with ``mj_multiRay`` (any scene; the reference), ``"auto"`` analytic where every geom the rays
                may hit is such a primitive. The one chosen is ``caster_name``.

        Raises:
            ValueError: If the site or the body does not exist, an argument is out of range, or ``"analytic"``
                was asked for a scene with other geoms (``UnsupportedGeomError``).
        """
        self._model = model
        self._data = data
        self.config = config if config is not None else LidarConfig()
        self._rng = rng
        self._emit_packets = emit_packets
        self._update_kinematics = update_kinematics
        self._on_frame = on_frame
        if max_queued_frames < 1:
            raise ValueError("max_queued_frames must be >= 1")
        self._site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site_name)
        if self._site_id < 0:
            raise ValueError(f"MuJoCo model has no site named {site_name!r}")
        self._exclude_body_id = self._resolve_body(exclude_body)
        self._geomgroup = None if geomgroup is None else np.asarray(geomgroup, dtype=np.uint8).reshape(6)
        if caster not in CASTERS:
            raise ValueError(f"caster must be one of {CASTERS}, got {caster!r}")
        self._caster: PrimitiveCaster | None = None
        if caster != "mujoco":
            try:
                self._caster = PrimitiveCaster(
                    model,
                    data,
                    geomgroup=self._geomgroup,
                    flg_static=True,
                    exclude_body=self._exclude_body_id,
                )
            except UnsupportedGeomError:
                if caster == "analytic":
                    raise
        self.caster_name: Literal["analytic", "mujoco"] = "mujoco" if self._caster is None else "analytic"

        cfg = self.config
        self.info = make_sensor_info(cfg)
        self.packet_format = core.PacketFormat(self.info)
        self._cutoff_m = cfg.max_range_m + 1.0
        self._reflectivity_by_geom = self._geom_reflectivity(model)
        self._column_offsets_ns = np.array(
            [self._column_offset_ns(c) for c in range(cfg.columns)], dtype=np.uint64
        )
        # Pose-independent and a pure function of the configuration: built once per process, as every episode
        # of a training run resets the simulator (and so builds a new sensor) with the same configuration.
        cached = _SLOT_CACHE.get(cfg)
        if cached is None:
            cached = _SLOT_CACHE[cfg] = self._make_slots()
        self._slots, self.max_origin_error_m = cached
        rays = cfg.beams * cfg.columns_per_packet
        self._geomid = np.empty(rays, dtype=np.int32)
        self._dist = np.empty(rays, dtype=np.float64)
        self._normal = np.empty(3 * rays, dtype=np.float64)
        self._vec = np.empty(3 * rays, dtype=np.float64)
        self._vec3 = self._vec.reshape(-1, 3)
        self._range_m = np.empty(rays, dtype=np.float64)
        self._valid = np.empty(rays, dtype=np.bool_)
        self._packet_frame = core.LidarFrame(
            cfg.beams, cfg.columns_per_packet, core.get_field_types(self.info), cfg.columns_per_packet
        )
        self._packet_frame.field(core.ChanField.NEAR_IR)[:] = _NEAR_IR_AMBIENT
        self._packet_frame.status[:] = _STATUS_VALID

        self.stats = LidarStats()
        self._completed: deque[SimLidarFrame] = deque()
        self._max_queued = max_queued_frames
        self._pending_payloads: deque[tuple[int, bytes]] = deque()
        self._pending_frames: deque[tuple[int, SimLidarFrame]] = deque()
        self._epoch_ns: int | None = None
        self._last_time_ns: int | None = None
        self._frame_index = 0
        self._packet_index = 0
        self._frame: _FrameBuffer | None = None
        self._next_due_ns = 0
        self._warm_up()

    # ---------------------------------------------------------------------------------------------- set-up

    def _warm_up(self) -> None:
        """Runs the compiled kernels once on scratch buffers, so that numba compiles (or loads from its cache)
        at construction and never in the middle of a flight (a SITL paced to the wall clock would stall)."""
        cfg = self.config
        rays = cfg.beams * cfg.columns_per_packet
        noise = np.zeros(rays, dtype=np.float32)
        keep = np.zeros(rays, dtype=np.bool_)
        scratch = np.zeros((cfg.beams, cfg.columns), dtype=np.uint32)
        slot = self._slots[0]
        if self._caster is not None:
            self._cast_analytic(slot, noise, keep, scratch)
            if self._emit_packets:
                self._caster.normals(
                    np.zeros(3), self._vec3, self._dist, self._geomid, self._normal.reshape(-1, 3)
                )
        else:
            self._dist[:] = -1.0
            self._geomid[:] = -1
            packet_ranges(
                self._dist, self._geomid, slot.range_offset_m, noise, keep, cfg.min_range_m, cfg.max_range_m,
                self._range_m, self._valid, scratch, 0,
            )  # fmt: skip

    def _cast_analytic(
        self,
        slot: _PacketSlot,
        noise_m: npt.NDArray[np.float32],
        keep: npt.NDArray[np.bool_],
        range_mm: npt.NDArray[np.uint32],
    ) -> None:
        """One packet with the analytic caster in one compiled call: the cast origin from the site's pose, the
        rays, and the ranges written into ``range_mm`` at the slot's columns."""
        assert self._caster is not None
        caster, bundle, data, cfg = self._caster, slot.bundle, self._data, self.config
        analytic_packet(
            data.site_xpos[self._site_id], data.site_xmat[self._site_id], slot.origin_sensor_m,
            bundle.x, bundle.y, bundle.z, bundle.chunk_axis, bundle.chunk_cos, bundle.chunk_sin,
            bundle.chunk_size, caster.geom_ids, caster.geom_types, data.geom_xpos, data.geom_xmat,
            caster.geom_size, caster.geom_rbound, self._cutoff_m, self._dist, self._geomid, self._vec3,
            slot.range_offset_m, noise_m, keep, cfg.min_range_m, cfg.max_range_m, self._range_m, self._valid,
            range_mm, slot.columns.start,
        )  # fmt: skip

    def _resolve_body(self, exclude_body: str | int | None) -> int:
        if exclude_body is None:
            return int(self._model.site_bodyid[self._site_id])
        if isinstance(exclude_body, str):
            body_id = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_BODY, exclude_body)
            if body_id < 0:
                raise ValueError(f"MuJoCo model has no body named {exclude_body!r}")
            return int(body_id)
        if not (-1 <= exclude_body < self._model.nbody):
            raise ValueError(f"exclude_body id {exclude_body} is out of range")
        return int(exclude_body)

    @staticmethod
    def _geom_reflectivity(model: mujoco.MjModel) -> npt.NDArray[np.float64]:
        rgba = np.array(model.geom_rgba, dtype=np.float64)
        has_mat = model.geom_matid >= 0
        rgba[has_mat] = model.mat_rgba[model.geom_matid[has_mat]]
        luminance = rgba[:, :3] @ np.array([0.2126, 0.7152, 0.0722])
        return np.clip(np.rint(100.0 * luminance), 1.0, 100.0)

    def _make_slots(self) -> tuple[list[_PacketSlot], float]:
        """Ray geometry per packet, and the worst distance from a cast origin to its pixels' lines (m)."""
        cfg = self.config
        lut = core.XYZLut(self.info, use_extrinsics=False)
        # XYZLut is affine in range per pixel; two evaluations give the SDK's own ray directions and range-0
        # points, so the simulator and every consumer use identical beam geometry.
        near_mm, far_mm = 1000, 101_000
        p_near = lut(np.full((cfg.beams, cfg.columns), near_mm, dtype=np.uint32))
        p_far = lut(np.full((cfg.beams, cfg.columns), far_mm, dtype=np.uint32))
        dirs = (p_far - p_near) / ((far_mm - near_mm) / 1000.0)
        dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
        p0 = p_near - dirs * (near_mm / 1000.0)
        period_ns = cfg.frame_period_ns
        cpp = cfg.columns_per_packet
        slots = []
        worst = 0.0
        for k in range(cfg.packets_per_frame):
            cols = slice(k * cpp, (k + 1) * cpp)
            d = dirs[:, cols].reshape(-1, 3)
            p = p0[:, cols].reshape(-1, 3)
            origin = _closest_point_to_lines(p, d)
            rel = origin - p
            along = np.einsum("ij,ij->i", rel, d)
            lateral = np.linalg.norm(rel - along[:, None] * d, axis=1)
            worst = max(worst, float(lateral.max()))
            first_ts = self._column_offset_ns(k * cpp)
            last_ts = self._column_offset_ns((k + 1) * cpp - 1)
            slots.append(
                _PacketSlot(
                    columns=cols,
                    origin_sensor_m=origin,
                    dirs_sensor=np.ascontiguousarray(d),
                    bundle=RayBundle.of(d),
                    range_offset_m=along,
                    trigger_offset_ns=(first_ts + last_ts) // 2,
                    release_offset_ns=(k + 1) * cpp * period_ns // cfg.columns,
                )
            )
        return slots, worst

    def _column_offset_ns(self, column: int) -> int:
        return column * self.config.frame_period_ns // self.config.columns

    # ------------------------------------------------------------------------------------------- public API

    def metadata_json(self) -> str:
        """Returns this sensor's metadata JSON."""
        return metadata_json(self.info)

    def write_metadata(self, path: str | os.PathLike[str]) -> Path:
        """Writes this sensor's metadata JSON atomically to ``path``."""
        return write_metadata(path, self.info)

    @property
    def next_trigger_ns(self) -> int | None:
        """Sim time at which the next packet will be cast (None before the first ``advance``)."""
        if self._epoch_ns is None:
            return None
        return self._packet_trigger_ns(self._frame_index, self._packet_index)

    @property
    def next_due_ns(self) -> int:
        """Earliest sim time at which ``advance`` has work (a cast, a payload or a frame to release).

        Lets a caller skip the call on the physics steps in between; 0 before the first ``advance``. Kept up to
        date by ``advance`` and ``reset`` (the simulator reads it at every physics step).
        """
        return self._next_due_ns

    def _compute_next_due_ns(self) -> int:
        if self._epoch_ns is None:
            return 0
        due = self._packet_trigger_ns(self._frame_index, self._packet_index)
        if self._pending_payloads:
            due = min(due, self._pending_payloads[0][0])
        if self._pending_frames:
            due = min(due, self._pending_frames[0][0])
        return due

    def reset(self) -> None:
        """Forgets timing, the partial frame and everything queued (for a simulator reset rewinding time)."""
        self._epoch_ns = None
        self._last_time_ns = None
        self._frame = None
        self._packet_index = 0
        self._pending_payloads.clear()
        self._pending_frames.clear()
        self._completed.clear()
        self._next_due_ns = 0

    def advance(self, time_ns: int) -> list[bytes]:
        """Casts every packet whose measurement time has come and returns the payloads now due on the wire.

        Call it after every physics step with the sim time the kinematics in ``data`` belong to. The first
        call starts the first frame at the next multiple of the frame period (``time_ns`` itself when it is
        one). Packets whose time passed while nobody called are cast at the current pose; a call more than a
        whole frame late skips the frames it missed entirely (their ids are used up, as a spinning sensor's).

        Args:
            time_ns: Current sim time in nanoseconds; must not decrease (call ``reset`` after rewinding time).

        Returns:
            UDP payloads (one lidar packet each) whose release time is at or before ``time_ns``, in order.
            Empty when ``emit_packets`` is False.

        Raises:
            ValueError: If time is negative or went backwards.
        """
        if time_ns < 0:
            raise ValueError(f"time_ns must be >= 0, got {time_ns}")
        if self._last_time_ns is not None and time_ns < self._last_time_ns:
            raise ValueError(f"time went backwards ({time_ns} < {self._last_time_ns} ns); call reset() first")
        self._last_time_ns = time_ns
        period_ns = self.config.frame_period_ns
        if self._epoch_ns is None:
            self._epoch_ns = -(-time_ns // period_ns) * period_ns
            self._frame_index = 0
            self._packet_index = 0

        while self._packet_trigger_ns(self._frame_index, self._packet_index) <= time_ns:
            frame_start_ns = self._epoch_ns + self._frame_index * period_ns
            if self._packet_index == 0 and frame_start_ns + 2 * period_ns <= time_ns:
                self._frame_index += 1
                self.stats.frames_skipped += 1
                continue
            next_packet = self._packet_index + 1
            next_frame = self._frame_index
            if next_packet == self.config.packets_per_frame:
                next_packet, next_frame = 0, next_frame + 1
            if self._packet_trigger_ns(next_frame, next_packet) <= time_ns:
                self.stats.late_packets += 1
            self._cast_packet(time_ns)
            self._frame_index, self._packet_index = next_frame, next_packet

        out: list[bytes] = []
        while self._pending_payloads and self._pending_payloads[0][0] <= time_ns:
            out.append(self._pending_payloads.popleft()[1])
        while self._pending_frames and self._pending_frames[0][0] <= time_ns:
            self._publish(self._pending_frames.popleft()[1])
        self._next_due_ns = self._compute_next_due_ns()
        return out

    def completed_frames(self) -> list[SimLidarFrame]:
        """Returns the finished frames not yet read, oldest first, and empties the queue."""
        frames = list(self._completed)
        self._completed.clear()
        return frames

    # ------------------------------------------------------------------------------------------- internals

    def _packet_trigger_ns(self, frame_index: int, packet_index: int) -> int:
        assert self._epoch_ns is not None
        start = self._epoch_ns + frame_index * self.config.frame_period_ns
        return start + self._slots[packet_index].trigger_offset_ns

    def _new_frame(self) -> _FrameBuffer:
        cfg = self.config
        assert self._epoch_ns is not None
        start_ns = self._epoch_ns + self._frame_index * cfg.frame_period_ns
        n_packets = cfg.packets_per_frame
        rays = cfg.beams * cfg.columns_per_packet
        # Drawn per frame, in packet order: one frame costs two generator calls, and the ranges do not depend
        # on whether packets are emitted.
        noise_m = self._rng.standard_normal((n_packets, rays), dtype=np.float32)
        noise_m *= np.float32(cfg.range_noise_sigma_m)
        keep = self._rng.random((n_packets, rays), dtype=np.float32) >= np.float32(cfg.dropout_prob)
        return _FrameBuffer(
            index=self._frame_index,
            start_ns=start_ns,
            timestamps_ns=np.uint64(start_ns) + self._column_offsets_ns,
            range_mm=np.zeros((cfg.beams, cfg.columns), dtype=np.uint32),
            noise_m=noise_m,
            keep=keep,
            packet_time_ns=np.zeros(n_packets, dtype=np.int64),
            packet_position_enu_m=np.zeros((n_packets, 3)),
            packet_quat_enu_sensor=np.zeros((n_packets, 4)),
        )

    @staticmethod
    def _pnt_from(
        pos_enu_m: npt.NDArray[np.float64], rot_enu_sensor: npt.NDArray[np.float64], slot: _PacketSlot
    ) -> npt.NDArray[np.float64]:
        """The packet's cast origin in the world: the sensor position plus the rotated slot origin."""
        return np.asarray(pos_enu_m + rot_enu_sensor.reshape(3, 3) @ slot.origin_sensor_m, dtype=np.float64)

    def _frame_id(self, frame_index: int) -> int:
        return (self.config.initial_frame_id + frame_index) % FRAME_ID_MODULO

    def _cast_packet(self, time_ns: int) -> None:
        cfg = self.config
        if self._packet_index == 0 or self._frame is None or self._frame.index != self._frame_index:
            self._frame = self._new_frame()
        frame = self._frame
        k = self._packet_index
        slot = self._slots[k]
        if self._update_kinematics:
            mujoco.mj_kinematics(self._model, self._data)
        data = self._data
        if self._caster is not None:
            caster = self._caster
            self._cast_analytic(slot, frame.noise_m[k], frame.keep[k], frame.range_mm)
            pos_enu_m = frame.packet_position_enu_m[k]
            pos_enu_m[:] = data.site_xpos[self._site_id]
            rot_enu_sensor = data.site_xmat[self._site_id]
            if self._emit_packets:
                caster.normals(
                    self._pnt_from(pos_enu_m, rot_enu_sensor, slot),
                    self._vec3,
                    self._dist,
                    self._geomid,
                    self._normal.reshape(-1, 3),
                )
        else:
            pos_enu_m = np.array(data.site_xpos[self._site_id], dtype=np.float64)
            rot_enu_sensor = np.array(data.site_xmat[self._site_id], dtype=np.float64)
            rot = rot_enu_sensor.reshape(3, 3)
            pnt = self._pnt_from(pos_enu_m, rot_enu_sensor, slot)
            np.matmul(slot.dirs_sensor, rot.T, out=self._vec3)
            mujoco.mj_multiRay(
                self._model,
                data,
                pnt,
                self._vec,
                self._geomgroup,
                True,
                self._exclude_body_id,
                self._geomid,
                self._dist,
                self._normal if self._emit_packets else None,
                self._dist.shape[0],
                self._cutoff_m,
            )
            # A miss reports geomid -1 (and distance -1); noise and dropouts were drawn for the whole frame.
            packet_ranges(
                self._dist,
                self._geomid,
                slot.range_offset_m,
                frame.noise_m[k],
                frame.keep[k],
                cfg.min_range_m,
                cfg.max_range_m,
                self._range_m,
                self._valid,
                frame.range_mm,
                slot.columns.start,
            )
            frame.packet_position_enu_m[k] = pos_enu_m
        range_m, valid = self._range_m, self._valid
        frame.packet_time_ns[k] = time_ns
        mujoco.mju_mat2Quat(frame.packet_quat_enu_sensor[k], rot_enu_sensor)
        self.stats.packets_cast += 1

        release_ns = frame.start_ns + slot.release_offset_ns
        if self._emit_packets:
            self._pending_payloads.append((release_ns, self._build_payload(frame, slot, range_m, valid)))
        if k == cfg.packets_per_frame - 1:
            self._pending_frames.append((release_ns, self._finish_frame(frame)))
            self._frame = None

    def _build_payload(
        self,
        frame: _FrameBuffer,
        slot: _PacketSlot,
        range_m: npt.NDArray[np.float64],
        valid: npt.NDArray[np.bool_],
    ) -> bytes:
        cfg = self.config
        shape = (cfg.beams, cfg.columns_per_packet)
        refl = self._reflectivity_by_geom[np.maximum(self._geomid, 0)]
        refl[~valid] = 0.0
        normals = self._normal.reshape(-1, 3)
        cos_incidence = np.abs(np.einsum("ij,ij->i", normals, self._vec.reshape(-1, 3)))
        signal = refl * cos_incidence * (_SIGNAL_AT_1M / 100.0) / np.maximum(range_m, 0.1) ** 2
        # ouster-sdk builds packets from a LidarFrame; a frame one packet wide gives exactly one packet, so
        # each packet is built as soon as it is cast and leaves at its own time, as a real sensor streams.
        small = self._packet_frame
        small.field(core.ChanField.RANGE)[:] = frame.range_mm[:, slot.columns]
        small.field(core.ChanField.REFLECTIVITY)[:] = refl.reshape(shape)
        small.field(core.ChanField.SIGNAL)[:] = np.minimum(np.rint(signal), 65535.0).reshape(shape)
        small.timestamp[:] = frame.timestamps_ns[slot.columns]
        small.frame_id = self._frame_id(frame.index)
        pf = self.packet_format
        packets = core.frame_to_packets(small, pf, cfg.init_id, cfg.serial_number)
        if len(packets) != 1:
            raise RuntimeError(f"ouster-sdk built {len(packets)} packets from one packet's columns")
        packet = packets[0]
        if not isinstance(packet, core.LidarPacket):
            raise RuntimeError(f"ouster-sdk built a {type(packet).__name__}, not a lidar packet")
        # frame_to_packets numbers columns by their index in the (one packet wide) frame; the wire wants the
        # column's index in the revolution.
        for i in range(cfg.columns_per_packet):
            pf.set_col_measurement_id(packet, i, slot.columns.start + i)
        self.stats.payloads_built += 1
        return bytes(packet.buf)

    def _finish_frame(self, frame: _FrameBuffer) -> SimLidarFrame:
        destaggered_mm = core.destagger(self.info, frame.range_mm)
        self.stats.frames_completed += 1
        return SimLidarFrame(
            frame_id=self._frame_id(frame.index),
            timestamps_ns=frame.timestamps_ns,
            range_mm=frame.range_mm,
            range_m_destaggered=(destaggered_mm.astype(np.float32) / np.float32(1000.0)),
            packet_time_ns=frame.packet_time_ns,
            packet_position_enu_m=frame.packet_position_enu_m,
            packet_quat_enu_sensor=frame.packet_quat_enu_sensor,
        )

    def _publish(self, frame: SimLidarFrame) -> None:
        if len(self._completed) >= self._max_queued:
            self._completed.popleft()
            self.stats.frames_dropped += 1
        self._completed.append(frame)
        if self._on_frame is not None:
            self._on_frame(frame)


def _closest_point_to_lines(
    points: npt.NDArray[np.float64], dirs: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Least-squares point nearest to the lines ``points[i] + s * dirs[i]`` (unit ``dirs``)."""
    projector = np.eye(3)[None, :, :] - dirs[:, :, None] * dirs[:, None, :]
    lhs = projector.sum(axis=0)
    rhs = np.einsum("ijk,ik->j", projector, points)
    return np.asarray(np.linalg.solve(lhs, rhs), dtype=np.float64)
