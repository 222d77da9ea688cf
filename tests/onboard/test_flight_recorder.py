"""The flight recorder: a runtime's flight written to a rerun file and read back with rerun's own reader.

The recorder's writer is a real child process writing a real ``.rrd``; the runtime is ``test_runtime``'s rig
(fake clock, fake link and LiDAR, perception in the tick's thread), so every count is exact.
"""

from __future__ import annotations

import os
import signal
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard.core import PilotCore
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import load_models
from onboard.recording import (
    FlightRecorder,
    RecorderConfig,
    RecorderError,
    ScanRecord,
    StaticInfo,
    TickRecord,
)
from onboard.recording import layout as L
from onboard.recording import recorder as recorder_module
from onboard.recording.recorder import pack_tick, unpack, unpack_tick
from onboard.recording.taps import static_info, tsdf_state_grid
from tests.onboard.test_runtime import NO_RECOVERY, Rig, sim_lidar

rerun = pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def geometry() -> LidarGeometry:
    return LidarGeometry.from_metadata_json(sim_lidar.metadata_json(sim_lidar.make_sensor_info()))


@pytest.fixture
def core(models: tuple[Path, Path], geometry: LidarGeometry) -> PilotCore:
    return PilotCore(load_models(*models), geometry, NO_RECOVERY)


def read_recording(path: Path) -> tuple[Any, dict[str, list[Any]]]:
    """The recording and its record batches by entity path, with rerun's reader."""
    from rerun.recording import load_recording

    recording = load_recording(path)
    batches: dict[str, list[Any]] = defaultdict(list)
    for chunk in recording.chunks():
        batches[chunk.entity_path.lstrip("/")].append(chunk.to_record_batch())
    return recording, batches


def rows(batches: list[Any], static: bool = False) -> int:
    """Rows on the flight_time timeline (or the static ones)."""
    return sum(b.num_rows for b in batches if (L.TIMELINE in b.schema.names) != static)


def column(batches: list[Any], name: str) -> np.ndarray:
    return np.concatenate(
        [b.column(name).to_numpy(zero_copy_only=False) for b in batches if name in b.schema.names]
    )


def test_a_flight_round_trips_every_channel_in_tick_order_with_the_runtimes_counts(
    core: PilotCore, tmp_path: Path
) -> None:
    path = tmp_path / "flight.rrd"
    recorder = FlightRecorder(
        # Lossless: the rig ticks as fast as the CPU goes, far faster than a flight, and nothing may be dropped.
        RecorderConfig(path, voxels_every_n_scans=2, grid_every_n_voxel_scans=1, lossless=True),
        static_info(core, 1.0),
    )
    recorder.start()
    rig = Rig(core, recorder=recorder)
    rig.fly_to_mission()
    rig.step_for(3.0)
    stats = recorder.close()
    summary = rig.rt.summary

    assert not stats.writer_error and sum(stats.dropped.values()) == 0
    assert sum(stats.dropped_by_writer.values()) == 0
    assert stats.written == stats.queued
    assert stats.queued["tick"] == summary.ticks
    assert stats.queued["scan"] == rig.rt._worker.integrated > 20
    assert stats.bytes == path.stat().st_size > 0

    recording, batches = read_recording(path)
    assert recording.application_id() == "latentpilot"
    for channel in (*L.TICK_CHANNELS, *L.SCAN_CHANNELS, *L.VOXEL_CHANNELS, L.EVENTS, L.GOAL, L.GOALS):
        assert channel in batches, f"{channel} missing from the recording"
    # One row per tick on every per-tick channel (the state has one row per component width: 3 of them).
    for channel in L.TICK_CHANNELS:
        if channel in (L.VEHICLE, L.PATH, L.VELOCITY_ARROW, L.AGENT_ARROW, L.FLOWN_ARROW, L.GUARD_CONSTRAINT):
            continue  # drawn only where the estimate is finite; checked below
        assert rows(batches[channel]) == summary.ticks * (3 if channel == L.STATE else 1), channel
    assert rows(batches[L.VEHICLE]) == summary.ticks  # the fake estimate is finite throughout
    ticks = column(batches[L.PLOT_SPEED], L.TICK_SEQUENCE)
    times = column(batches[L.PLOT_SPEED], L.TIMELINE).astype("timedelta64[ns]").astype(np.int64)
    order = np.argsort(ticks)
    assert np.array_equal(ticks[order], np.arange(summary.ticks))
    assert np.all(np.diff(times[order]) > 0)
    # Every integrated scan, with its latent; voxels at every second scan, as configured.
    assert rows(batches[L.LIDAR_POINTS]) == rows(batches[L.LATENT]) == stats.queued["scan"]
    assert rows(batches[L.TSDF_OCCUPIED]) == rows(batches[L.TSDF_GRID]) == (stats.queued["scan"] + 1) // 2
    # Every event the runtime reported, plus the goal list it started with.
    assert rows(batches[L.EVENTS]) == stats.queued["event"] == len(summary.events) + 1
    texts = [t for b in batches[L.EVENTS] for t in b.column("TextLog:text").to_pylist()]
    assert any("phase mission" in str(t) for t in texts)


def test_the_recorded_tick_is_what_the_runtime_sent(core: PilotCore, tmp_path: Path) -> None:
    path = tmp_path / "flight.rrd"
    recorder = FlightRecorder(RecorderConfig(path, lossless=True), static_info(core, 1.0))
    recorder.start()
    rig = Rig(core, recorder=recorder)
    rig.fly_to_mission()
    rig.step_for(1.0)
    recorder.close()
    _, batches = read_recording(path)
    thrust = column(batches[L.PLOT_THRUST], "Scalars:scalars")
    ticks = column(batches[L.PLOT_THRUST], L.TICK_SEQUENCE)
    last = thrust[np.argmax(ticks)]
    assert float(np.asarray(last).reshape(-1)[0]) == pytest.approx(rig.link.setpoints[-1].thrust, abs=1e-6)


def test_a_stalled_writer_never_blocks_the_flying_side_and_loses_only_what_it_counts(
    core: PilotCore, tmp_path: Path
) -> None:
    path = tmp_path / "stalled.rrd"
    recorder = FlightRecorder(RecorderConfig(path), static_info(core, 1.0))
    recorder.start()
    assert recorder.pid is not None
    tick = _tick(0.0)
    scan = _scan(core, 0.0)
    os.kill(recorder.pid, signal.SIGSTOP)  # a writer that does not read: a full disk, a swapped-out process
    try:
        sent = 0
        for i in range(3000):
            recorder.tick(tick)
            sent += 1
            if i % 5 == 0:
                recorder.scan(scan)
        # The socket filled up and everything after that was dropped, counted, at once.
        assert recorder.stats.dropped["tick"] > 0 and recorder.stats.dropped["scan"] > 0
        assert recorder.stats.queued["tick"] + recorder.stats.dropped["tick"] == sent
    finally:
        os.kill(recorder.pid, signal.SIGCONT)
    stats = recorder.close()
    assert not stats.writer_error
    # Whatever was queued before the stall was written: the writer loses nothing it received.
    assert stats.written["tick"] == stats.queued["tick"] and stats.written["scan"] == stats.queued["scan"]


def test_a_writer_killed_in_flight_is_reported_not_raised(core: PilotCore, tmp_path: Path) -> None:
    recorder = FlightRecorder(RecorderConfig(tmp_path / "killed.rrd"), static_info(core, 1.0))
    recorder.start()
    assert recorder.pid is not None
    os.kill(recorder.pid, signal.SIGKILL)
    recorder._process.join(timeout=10)
    for _ in range(50):
        recorder.tick(_tick(0.0))  # never raises
    stats = recorder.close(timeout_s=5.0)
    assert stats.writer_error
    assert stats.dropped["tick"] + stats.queued["tick"] == 50


def test_bad_configurations_are_refused_with_the_reason(
    core: PilotCore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(RecorderError, match=r"\.rrd"):
        RecorderConfig(tmp_path / "flight.mcap")
    with pytest.raises(RecorderError, match=r"file .* or a live viewer"):
        RecorderConfig(None)
    with pytest.raises(RecorderError, match="point_stride_rows"):
        RecorderConfig(tmp_path / "f.rrd", point_stride_rows=0)
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    with pytest.raises(RecorderError, match="folder"):
        FlightRecorder(RecorderConfig(blocker / "f.rrd"), static_info(core, 1.0)).start()
    monkeypatch.setattr(recorder_module, "rerun_available", lambda: False)
    with pytest.raises(RecorderError, match=r"rerun-sdk.*\[record\]"):
        FlightRecorder(RecorderConfig(tmp_path / "f.rrd"), static_info(core, 1.0))


def test_records_cross_to_the_writer_unchanged(core: PilotCore) -> None:
    tick = _tick(1.25, guarded=True)
    back = unpack_tick(pack_tick(tick))
    for name in TickRecord.__slots__:
        a, b = getattr(tick, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b, equal_nan=True), name
        else:
            assert a == b, name
    # A scan's grid crosses as two bit planes; it comes back the same.
    rng = np.random.default_rng(3)
    grid = rng.integers(0, 3, size=core.tsdf.config.grid_shape_zyx).astype(np.uint8)
    sent: list[tuple[str, tuple[Any, ...]]] = []

    class Capture(FlightRecorder):
        def __init__(self) -> None:
            self.config = RecorderConfig(None, live_url="rerun+http://127.0.0.1:1/proxy")

        def _put(self, kind: str, fields: tuple[Any, ...]) -> None:
            sent.append((kind, fields))

    Capture().scan(_scan(core, 0.5, grid))
    scan = unpack(*sent[0])
    assert isinstance(scan, ScanRecord) and scan.grid_state is not None
    assert np.array_equal(scan.grid_state, grid)
    assert scan.range_m.shape == (64 // 4, 512 // 8)  # only the recorded rays cross


def test_the_state_grid_marks_free_occupied_and_unknown(core: PilotCore) -> None:
    grid = tsdf_state_grid(core)
    assert grid.shape == core.tsdf.config.grid_shape_zyx and np.all(grid == 2)  # nothing observed yet
    r = np.full((core.geometry.rows, core.geometry.columns), 3.0, dtype=np.float32)
    core.integrate_scan(r, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    grid = tsdf_state_grid(core)
    assert {0, 1, 2} <= set(np.unique(grid).tolist())
    occupied_before = core.tsdf.distances_m() < core.tsdf.config.occupancy_threshold_m
    assert np.array_equal(grid == 1, occupied_before & (core.tsdf.weights() > 0))


def _tick(t: float, guarded: bool = False) -> TickRecord:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    return TickRecord(
        t, "mission", np.array([1.0, 2.0, 1.5]), np.array([0.5, 0.0, 0.0]), q, 0.01,
        np.array([6.0, 0.0, 1.5]), np.arange(56, dtype=np.float32), np.ones(3), np.ones(3), np.full(3, 0.5),
        np.array([2.0, 2.0, 1.5]) if guarded else np.full(3, np.nan), guarded, False, False, q, 0.5, 0,
    )  # fmt: skip


def _scan(core: PilotCore, t: float, grid: np.ndarray | None = None) -> ScanRecord:
    return ScanRecord(
        t,
        np.full((64, 512), 3.0, dtype=np.float32),
        np.zeros(3),
        np.array([1.0, 0.0, 0.0, 0.0]),
        grid if grid is not None else np.full(core.tsdf.config.grid_shape_zyx, 2, dtype=np.uint8),
        (-32, -32, -8),
        np.zeros(core.policy.encoder_contract.latent_size, dtype=np.float32),
        1.0,
        2.0,
    )


def test_static_info_carries_the_sensor_and_the_layout(core: PilotCore) -> None:
    info: StaticInfo = static_info(core, 1.5, {"agent": "a.onnx"})
    assert info.ray_directions_sensor.shape == (64, 512, 3)
    assert info.reach_radius_m == 1.5 and info.models == {"agent": "a.onnx"}
    assert set(info.observation_slices) >= {"latent", "goal_minus_position", "velocity"}


def test_a_decoded_latent_is_drawn_by_its_surface_only() -> None:
    from onboard.recording.writer import decoded_surface

    p = np.zeros((8, 10, 12), dtype=np.float32)
    p[2:6, 3:7, 4:8] = 0.9  # a solid 4 x 4 x 4 block inside the grid
    surface = decoded_surface(p)
    assert surface.sum() == 4**3 - 2**3  # its hollow shell
    assert not surface[3:5, 4:6, 5:7].any() and surface[2, 3, 4]
    p[:] = 0.9  # all occupied (nothing observed yet): the grid's own faces remain
    assert decoded_surface(p).sum() == 8 * 10 * 12 - 6 * 8 * 10
    assert not decoded_surface(np.full((8, 10, 12), 0.4, dtype=np.float32)).any()  # below the threshold
