"""latentpilot-view: the layout, the decoded companion of a recording, the summary, the CLI, live viewing.

The recording is made here with the onboard recorder (``FlightRecorder``), on a small non-cubic grid, with a
decoder whose output is known by hand: latent element k lights exactly one voxel, ``VOXELS_ZYX[k]``, with
the element's value as its probability. No GUI is opened: the viewer is either a fake process or rerun's
headless servers (``--serve-web`` on loopback, bounded in time), read back by a saving rerun client.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from groundstation import recording_reader, viewer
from onboard.contract import ModelContract, write_contract
from onboard.recording import layout as L
from onboard.testing_models import IR_VERSION, OPSET

rr = pytest.importorskip("rerun")

GRID_ZYX = (4, 6, 8)
VOXEL_M = 0.25
LATENT = 8
# The voxel (z, y, x) that latent element k lights.
VOXELS_ZYX = [(1, 2, 3), (0, 0, 0), (3, 5, 7), (2, 1, 6), (0, 5, 0), (3, 0, 7), (1, 4, 2), (2, 3, 5)]


def _e(*pairs: tuple[int, float]) -> np.ndarray:
    z = np.zeros(LATENT, dtype=np.float32)
    for k, v in pairs:
        z[k] = v
    return z


# (time s, latent, grid origin index (x, y, z), whether the scan's voxels are recorded). The recorder writes
# the origin with the voxels only (today): the scan without them is placed at the origin recorded nearest in
# time, 0.15's (0.07 s away; 0.35 is 0.13 s away), which is also its own, so the positions hold either way.
SCANS: list[tuple[float, np.ndarray, tuple[int, int, int], bool]] = [
    (0.05, _e((0, 1.0)), (-3, 5, -2), True),
    (0.15, _e((0, 1.0), (2, 1.0)), (-2, 5, -2), True),
    (0.22, _e((1, 1.0), (3, 0.3)), (-2, 5, -2), False),
    (0.35, _e((7, 1.0), (4, 0.5)), (0, 0, 0), True),  # 0.5 is at the threshold: drawn
    (0.45, np.full(LATENT, np.nan, dtype=np.float32), (1, 1, 1), True),  # not finite: an empty grid
]
# The boxes' centres (ENU, m) by hand: (origin + (x, y, z) index + 0.5) * 0.25.
EXPECTED_CENTRES_M = [
    [(0.125, 1.875, -0.125)],  # voxel (1, 2, 3) at origin (-3, 5, -2)
    [(0.375, 1.875, -0.125), (1.375, 2.625, 0.375)],  # (1, 2, 3) and (3, 5, 7) at (-2, 5, -2)
    [(-0.375, 1.375, -0.375)],  # (0, 0, 0) at (-2, 5, -2); 0.3 on (2, 1, 6) is below the threshold
    [(0.125, 1.375, 0.125), (1.375, 0.875, 0.625)],  # (0, 5, 0) and (2, 3, 5) at (0, 0, 0)
    [],
]
TICKS = 10
EVENTS = [(0.02, "phase takeoff"), (0.3, "phase mission")]


def build_one_hot_decoder(path: Path, grid_zyx: tuple[int, int, int] = GRID_ZYX) -> Path:
    """decoder.onnx whose output is ``z @ W`` reshaped: W[k] is one-hot on ``VOXELS_ZYX[k]``."""
    n = int(np.prod(grid_zyx))
    w = np.zeros((LATENT, n), dtype=np.float32)
    for k, zyx in enumerate(VOXELS_ZYX):
        w[k, np.ravel_multi_index(zyx, grid_zyx)] = 1.0
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["z", "W"], ["flat"]),
            helper.make_node("Reshape", ["flat", "shape"], ["reconstruction"]),
        ],
        "one_hot_decoder",
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [1, LATENT])],
        [helper.make_tensor_value_info("reconstruction", TensorProto.FLOAT, [1, 1, *grid_zyx])],
        [
            numpy_helper.from_array(w, "W"),
            numpy_helper.from_array(np.array([1, 1, *grid_zyx], dtype=np.int64), "shape"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    write_contract(
        model,
        ModelContract(
            role="decoder",
            grid_shape=grid_zyx,
            voxel_size_m=VOXEL_M,
            latent_size=LATENT,
            code_revision="test",
        ),
    )
    onnx.save(model, str(path))
    return path


def make_recording(path: Path) -> Path:
    """A small flight through the onboard recorder: TICKS ticks, the SCANS, the EVENTS."""
    from onboard.recording import (
        EventRecord,
        FlightRecorder,
        RecorderConfig,
        ScanRecord,
        StaticInfo,
        TickRecord,
    )

    rays_origin = np.zeros((4, 16, 3), np.float32)
    rays_dir = np.tile(np.array([1.0, 0.0, 0.0], np.float32), (4, 16, 1))
    static = StaticInfo(
        rays_origin, rays_dir, GRID_ZYX, VOXEL_M, 1.0, {"latent": (0, LATENT)}, {"encoder": "t"}
    )
    recorder = FlightRecorder(RecorderConfig(path, tick_batch_s=0.1), static)
    recorder.start()
    q = np.array([1.0, 0.0, 0.0, 0.0])
    nan3 = np.full(3, np.nan)
    for i in range(TICKS):
        p = np.array([0.1 * i, 0.0, 1.5])
        a = np.array([0.5, 0.0, 0.0])
        recorder.tick(
            TickRecord(
                0.05 * i, "mission", p, a, q, 0.01, np.array([5.0, 0, 1.5]), np.zeros(LATENT, np.float32),
                a, a, a, nan3, False, False, False, q, 0.5, 0,
            )
        )  # fmt: skip
    for t, z, origin, with_voxels in SCANS:
        grid = None
        if with_voxels:
            grid = np.full(GRID_ZYX, 2, np.uint8)
            grid[1, 2, 3] = 1
        recorder.scan(
            ScanRecord(
                t, np.full((4, 16), 3.0, np.float32), np.array([0.0, 0, 1.6]), q, grid, origin, z, 1.0, 2.0
            )
        )
    for t, text in EVENTS:
        recorder.event(EventRecord(t, text))
    stats = recorder.close()
    assert not stats.writer_error and sum(stats.dropped.values()) == 0, stats
    return path


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_recording(tmp_path_factory.mktemp("flight") / "flight.rrd")


@pytest.fixture(scope="module")
def decoder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_one_hot_decoder(tmp_path_factory.mktemp("models") / "decoder.onnx")


@pytest.fixture
def flight_copy(flight: Path, tmp_path: Path) -> Path:
    """The recording alone in a folder of its own (no companion beside it yet)."""
    p = tmp_path / "flight.rrd"
    p.write_bytes(flight.read_bytes())
    return p


def _chunks(path: Path) -> list[tuple[str, bool, Any]]:
    """(entity path, static, record batch) of every chunk of the file's one recording."""
    _, _, chunks = recording_reader.open_chunks(path)
    return [(str(c.entity_path).lstrip("/"), bool(c.is_static), c.to_record_batch()) for c in chunks]


def _times_ns(batch: Any) -> list[int]:
    import pyarrow as pa

    return [int(v) for v in batch.column(L.TIMELINE).cast(pa.int64()).to_pylist()]


def _free_tcp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_STREAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


# ------------------------------------------------------------------------------------------ the layout


def _views(container: Any) -> Iterator[Any]:
    import rerun.blueprint as rrb

    for item in container.contents:
        if isinstance(item, rrb.Container):
            yield from _views(item)
        else:
            yield item


def test_the_layout_builds_without_a_display_with_the_3d_views_the_plots_and_the_decoded_view(
    tmp_path: Path,
) -> None:
    import rerun.blueprint as rrb

    views = list(_views(L.blueprint(with_decoded=True).root_container))
    by_kind: dict[str, list[Any]] = {}
    for v in views:
        by_kind.setdefault(type(v).__name__, []).append(v)
    spatial = by_kind["Spatial3DView"]
    assert len(spatial) == 2 and all(v.origin == L.WORLD for v in spatial)
    world, decoded = spatial
    assert f"- /{L.DECODED}/**" in world.contents and f"+ /{L.DECODED}/**" in decoded.contents
    assert "decoded" in decoded.name
    assert len(by_kind["TimeSeriesView"]) == 4
    assert {v.origin for v in by_kind["TimeSeriesView"]} >= {"plots/accel", "plots/setpoint", L.PLOT_FLAGS}
    assert [v.origin for v in by_kind["BarChartView"]] == [L.LATENT]
    assert [v.origin for v in by_kind["TensorView"]] == [L.TSDF_GRID]
    assert [v.origin for v in by_kind["TextLogView"]] == [L.EVENTS]
    # Without the decoded view: one 3-D view fewer, the rest alike.
    assert [type(v).__name__ for v in _views(L.blueprint(with_decoded=False).root_container)].count(
        "Spatial3DView"
    ) == 1
    assert isinstance(L.blueprint(), rrb.Blueprint)
    # The file the live viewer is started with: rerun's own format.
    rbl = viewer.write_layout(tmp_path / "layout.rbl")
    assert rbl.read_bytes()[:4] == b"RRF2"


# ------------------------------------------------------------------------------------------ summary


def test_the_summary_counts_what_was_recorded(flight: Path) -> None:
    s = viewer.summarize(flight)
    assert s.application_id == "latentpilot" and s.recording_id
    assert s.ticks == TICKS and s.scans == len(SCANS)
    assert s.voxel_frames == sum(with_voxels for *_, with_voxels in SCANS)
    assert s.decoded == 0 and not s.has_decoded and s.companion is None
    assert s.events == tuple((pytest.approx(t), text) for t, text in EVENTS)
    assert s.properties["voxel_size_m"] == pytest.approx(VOXEL_M)
    assert list(s.properties["grid_shape_zyx"]) == list(GRID_ZYX)
    latent = s.channels[L.LATENT]
    assert (latent.rows, latent.times, latent.static_rows) == (len(SCANS), len(SCANS), 0)
    assert latent.first_s == pytest.approx(SCANS[0][0]) and latent.last_s == pytest.approx(SCANS[-1][0])
    assert s.voxel_frames <= s.channels[L.GRID_ORIGIN].rows <= s.scans
    speed = s.channels[L.PLOT_SPEED]
    assert speed.rows == speed.times == TICKS
    assert (speed.first_s, speed.last_s) == (pytest.approx(0.0), pytest.approx(0.05 * (TICKS - 1)))
    assert s.channels[L.EVENTS].rows == len(EVENTS)
    assert s.channels[L.AIRFRAME].static_rows == 1 and s.channels[L.AIRFRAME].rows == 0
    assert s.span_s == (pytest.approx(0.0), pytest.approx(0.45))
    assert not any(name.startswith("__properties") for name in s.channels)
    text = viewer.format_summary(s)
    assert f"ticks {TICKS}, scans {len(SCANS)}" in text and "phase mission" in text
    assert f"{viewer.PROG} {flight} decodes them" in text


def test_the_summary_cli_prints_it(flight: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert viewer.main([str(flight), "--summary"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"recording {flight}") and L.LATENT in out and "0.300 s  phase mission" in out


# ------------------------------------------------------------------------------------------ the companion


def test_the_companion_decodes_every_latent_at_its_time_and_place_in_the_same_recording(
    flight_copy: Path, decoder: Path
) -> None:
    result = viewer.write_companion(flight_copy, decoder)
    assert result.path == flight_copy.with_name("flight.decoded.rrd") == viewer.companion_path(flight_copy)
    assert result.decoded == len(SCANS)
    assert result.voxels == sum(len(c) for c in EXPECTED_CENTRES_M)
    # Latents whose scan has no origin recorded (one, unless the recorder writes the origin at every scan).
    assert (
        result.origin_from_nearest_scan
        == len(SCANS) - viewer.summarize(flight_copy).channels[L.GRID_ORIGIN].rows
    )
    assert result.non_finite == 1
    assert not list(flight_copy.parent.glob(".*partial*"))

    flight_ids = recording_reader.open_chunks(flight_copy)[:2]
    assert recording_reader.open_chunks(result.path)[:2] == flight_ids == ("latentpilot", result.recording_id)
    latent_times = sorted(t for e, static, b in _chunks(flight_copy) if e == L.LATENT for t in _times_ns(b))
    rows: list[tuple[int, list[list[float]]]] = []
    static_parts: dict[str, Any] = {}
    for entity, static, batch in _chunks(result.path):
        assert entity == L.DECODED  # nothing else: the flight's channels stay the flight file's
        if static:
            static_parts.update({n: batch.column(n).to_pylist() for n in batch.schema.names})
            continue
        assert L.TIMELINE in batch.schema.names and "log_time" not in batch.schema.names
        rows += zip(_times_ns(batch), batch.column("Boxes3D:centers").to_pylist(), strict=True)
    rows.sort(key=lambda r: r[0])
    # One entry per recorded latent, at exactly its time.
    assert [t for t, _ in rows] == latent_times
    assert latent_times == [round(t * 1e9) for t, *_ in SCANS]
    for (_, centres), expected in zip(rows, EXPECTED_CENTRES_M, strict=True):
        got = np.array(sorted(tuple(c) for c in centres)).reshape(-1, 3)
        np.testing.assert_allclose(got, np.array(sorted(expected)).reshape(-1, 3), atol=1e-6)
    assert static_parts["Boxes3D:half_sizes"] == [[[0.5 * VOXEL_M] * 3]]

    s = viewer.summarize(flight_copy)
    assert s.companion is not None and s.companion.decoded == len(SCANS) and s.has_decoded
    assert s.companion.recording_id == s.recording_id and s.decoded == 0


def test_a_decoder_that_does_not_fit_the_recording_is_refused(flight: Path, tmp_path: Path) -> None:
    other = build_one_hot_decoder(tmp_path / "other.onnx", grid_zyx=(4, 6, 9))
    with pytest.raises(viewer.ViewerError, match=r"\(4, 6, 9\).*\(4, 6, 8\)"):
        viewer.write_companion(flight, other, out=tmp_path / "x.decoded.rrd")
    assert not (tmp_path / "x.decoded.rrd").exists()


# ------------------------------------------------------------------------------------------ CLI: files


class FakeViewer:
    """Stands in for rerun's viewer process: records its command line, exits with ``code`` when waited for."""

    def __init__(self, command: list[str], code: int = 0) -> None:
        self.command = command
        self.returncode: int | None = None
        self._code = code
        self.signals: list[int] = []

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self.returncode = self._code
        return self._code

    def send_signal(self, sig: int) -> None:
        self.signals.append(sig)
        self.returncode = -sig

    def kill(self) -> None:
        self.returncode = -9


@pytest.fixture
def spawned(monkeypatch: pytest.MonkeyPatch) -> list[FakeViewer]:
    monkeypatch.setenv("DISPLAY", ":99")  # the fake viewer's display
    started: list[FakeViewer] = []

    def spawn(command: Any) -> FakeViewer:
        started.append(FakeViewer(list(command)))
        return started[-1]

    monkeypatch.setattr(viewer, "_spawn", spawn)
    return started


def test_opening_a_recording_writes_the_companion_and_opens_both_files(
    flight_copy: Path, decoder: Path, spawned: list[FakeViewer], capsys: pytest.CaptureFixture[str]
) -> None:
    assert viewer.main([str(flight_copy), "--decoder", str(decoder)]) == 0
    companion = viewer.companion_path(flight_copy)
    assert companion.is_file()
    (fake,) = spawned
    assert fake.command == [viewer.rerun_executable(), str(flight_copy), str(companion)]
    assert Path(fake.command[0]).name.startswith("rerun")
    out = capsys.readouterr().out
    assert f"{len(SCANS)} decoded latents ({sum(len(c) for c in EXPECTED_CENTRES_M)} voxels)" in out


def test_no_open_prints_the_command_and_web_serves_on_loopback(
    flight_copy: Path, decoder: Path, spawned: list[FakeViewer], capsys: pytest.CaptureFixture[str]
) -> None:
    assert viewer.main([str(flight_copy), "--decoder", str(decoder), "--no-open"]) == 0
    assert spawned == []
    out = capsys.readouterr().out
    exe = viewer.rerun_executable()
    assert f"open with: {exe} {flight_copy} {viewer.companion_path(flight_copy)}" in out

    assert viewer.main([str(flight_copy), "--decoder", str(decoder), "--web", "--port", "9999"]) == 0
    cmd = spawned[-1].command
    assert cmd[:8] == [
        exe,
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--port",
        "9999",
        "--web-viewer-port",
        "9090",
    ]
    assert cmd[8:] == [str(flight_copy), str(viewer.companion_path(flight_copy))]
    assert (
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9999%2Fproxy" in capsys.readouterr().out
    )


def test_a_recording_with_decoded_latents_opens_alone_and_no_decode_skips_decoding(
    flight_copy: Path, decoder: Path, spawned: list[FakeViewer], monkeypatch: pytest.MonkeyPatch
) -> None:
    companion = viewer.write_companion(flight_copy, decoder).path
    # The companion has decoded data and no latents: nothing to decode, no decoder needed.
    monkeypatch.setattr(viewer, "default_decoder", lambda: None)
    assert viewer.main([str(companion)]) == 0
    assert spawned[-1].command[1:] == [str(companion)]
    companion.unlink()
    assert viewer.main([str(flight_copy), "--no-decode"]) == 0
    assert spawned[-1].command[1:] == [str(flight_copy)] and not companion.exists()


def test_cli_error_paths_are_one_line_and_exit_2(
    flight: Path,
    decoder: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    def fails(argv: list[str], match: str) -> None:
        assert viewer.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"{viewer.PROG}: ") and err.count("\n") == 1 and match in err, err

    fails([str(tmp_path / "missing.rrd"), "--summary"], "no such file")
    fails([str(tmp_path)], "not a file")
    text = tmp_path / "notes.rrd"
    text.write_text("not a flight recording at all\n")
    fails([str(text), "--summary"], "not a readable rerun recording")
    fails([str(viewer.write_layout(tmp_path / "layout.rbl")), "--summary"], "no rerun recording in it")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    fails([str(garbage)], "not a readable rerun recording")
    fails([str(flight), "--decoder", str(tmp_path / "nope.onnx"), "--no-open"], "not found")
    monkeypatch.setattr(viewer, "default_decoder", lambda: None)
    fails([str(flight), "--no-open"], "no decoder")
    # No rerun-sdk: as if it were not installed.
    with monkeypatch.context() as m:
        m.setitem(__import__("sys").modules, "rerun", None)
        fails([str(flight), "--summary"], "rerun-sdk is not installed")
    # No display for the native viewer (Linux): refused before decoding anything.
    with monkeypatch.context() as m:
        m.delenv("DISPLAY", raising=False)
        m.delenv("WAYLAND_DISPLAY", raising=False)
        m.setattr(viewer.sys, "platform", "linux")
        fails([str(flight)], "no display")
        fails(["--live"], "no display")
    # No viewer binary.
    with monkeypatch.context() as m:
        m.setenv("DISPLAY", ":99")
        m.setattr(viewer.importlib.util, "find_spec", lambda name: None)
        m.setattr(viewer.shutil, "which", lambda name: None)
        fails([str(flight), "--no-decode"], "viewer is not installed")
    for argv in ([], [str(flight), "--live"], ["--live", "--summary"]):
        with pytest.raises(SystemExit) as exc:
            viewer.main(argv)
        assert exc.value.code == 2
    assert not viewer.companion_path(flight).exists()


def test_a_viewer_that_fails_is_reported(
    flight: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(viewer, "_spawn", lambda command: FakeViewer(list(command), code=101))
    assert viewer.main([str(flight), "--no-decode"]) == 1
    assert "exited with code 101" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ live


def test_live_starts_a_viewer_with_the_layout_and_prints_the_address_for_the_runtime(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A listening loopback socket stands in for the viewer's gRPC port; the viewer itself is a fake.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = int(server.getsockname()[1])
        seen: list[tuple[list[str], bytes]] = []

        def spawn(command: Any) -> FakeViewer:
            seen.append((list(command), Path(command[-1]).read_bytes()))
            return FakeViewer(list(command))

        monkeypatch.setattr(viewer, "_spawn", spawn)
        monkeypatch.setenv("DISPLAY", ":99")
        assert viewer.main(["--live", "--port", str(port)]) == 0
    ((command, layout),) = seen
    assert command[:5] == [viewer.rerun_executable(), "--bind", "127.0.0.1", "--port", str(port)]
    assert command[5].endswith("layout.rbl") and layout[:4] == b"RRF2" and len(command) == 6
    assert not Path(command[5]).exists()  # the layout's temporary folder is gone with the viewer
    out = capsys.readouterr().out
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    assert url == viewer.live_url(port)
    assert f"latentpilot-onboard --record-live {url}" in out


def test_live_reports_a_viewer_that_never_listens(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (port,) = _free_tcp_ports(1)

    def exited(command: Any) -> FakeViewer:
        fake = FakeViewer(list(command), code=3)
        fake.returncode = 3
        return fake

    monkeypatch.setattr(viewer, "_spawn", exited)
    monkeypatch.setenv("DISPLAY", ":99")
    assert viewer.main(["--live", "--port", str(port)]) == 2
    assert f"did not come up on 127.0.0.1:{port}" in capsys.readouterr().err


@contextlib.contextmanager
def _serving(command: list[str], port: int) -> Iterator[subprocess.Popen[bytes]]:
    process = subprocess.Popen(
        command, env=viewer._viewer_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        assert viewer.wait_listening("127.0.0.1", port, process, timeout_s=20.0), "rerun server did not start"
        yield process
    finally:
        viewer.stop(process)


def _saved_from(url: str, path: Path, duration_s: float = 2.5) -> list[Any]:
    """What a rerun client connected to ``url`` receives in ``duration_s`` (saved to ``path``, read back)."""
    (own_port,) = _free_tcp_ports(1)
    client = subprocess.Popen(
        [viewer.rerun_executable(), "--bind", "127.0.0.1", "--port", str(own_port), "--save", str(path), url],
        env=viewer._viewer_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline and client.poll() is None:
            time.sleep(0.1)
    finally:
        client.send_signal(signal.SIGINT)
        try:
            client.wait(timeout=5)
        except subprocess.TimeoutExpired:
            client.kill()
            client.wait()
    return _chunks(path)


@pytest.mark.network
def test_web_serves_the_recording_and_its_companion_as_one_recording(
    flight_copy: Path, decoder: Path, tmp_path: Path
) -> None:
    companion = viewer.write_companion(flight_copy, decoder).path
    grpc_port, web_port = _free_tcp_ports(2)
    command = viewer.open_command([flight_copy, companion], web=True, port=grpc_port, web_port=web_port)
    with _serving(command, grpc_port):
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as page:
            assert page.status == 200
        chunks = _saved_from(viewer.live_url(grpc_port), tmp_path / "client.rrd")
    # One recording (the client reads the first and only one) with the flight's latents and the decoded boxes.
    rows: dict[str, int] = {}
    for entity, static, batch in chunks:
        if not static:
            rows[entity] = rows.get(entity, 0) + batch.num_rows
    assert rows[L.LATENT] == rows[L.DECODED] == len(SCANS)
    assert (
        recording_reader.open_chunks(tmp_path / "client.rrd")[1] == viewer.summarize(flight_copy).recording_id
    )


@pytest.mark.network
def test_live_web_viewer_takes_the_recorders_stream(tmp_path: Path) -> None:
    from onboard.recording import EventRecord, FlightRecorder, RecorderConfig, StaticInfo

    grpc_port, web_port = _free_tcp_ports(2)
    layout = viewer.write_layout(tmp_path / "layout.rbl")
    command = viewer.live_command(layout, port=grpc_port, web=True, web_port=web_port)
    assert "--serve-web" in command and command[-1] == str(layout)
    with _serving(command, grpc_port):
        rays = np.tile(np.array([1.0, 0.0, 0.0], np.float32), (2, 4, 1))
        static = StaticInfo(np.zeros((2, 4, 3), np.float32), rays, GRID_ZYX, VOXEL_M, 1.0)
        recorder = FlightRecorder(RecorderConfig(None, live_url=viewer.live_url(grpc_port)), static)
        recorder.start()
        recorder.event(EventRecord(0.5, "phase mission"))
        stats = recorder.close()
        assert not stats.writer_error and stats.written["event"] == 1
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as page:
            assert page.status == 200
        chunks = _saved_from(viewer.live_url(grpc_port), tmp_path / "client.rrd")
    texts = [batch.column("TextLog:text").to_pylist() for e, _, batch in chunks if e == L.EVENTS]
    assert texts == [[["phase mission"]]]


def test_urls_for_the_runtime_and_the_browser() -> None:
    assert viewer.live_url() == "rerun+http://127.0.0.1:9876/proxy"
    assert viewer.live_url(1234, "::1") == "rerun+http://[::1]:1234/proxy"
    assert viewer._url_host("0.0.0.0") == "127.0.0.1" and viewer._url_host("10.0.0.2") == "10.0.0.2"
    assert viewer.web_viewer_url(9090, 9876).startswith("http://127.0.0.1:9090/?url=rerun%2Bhttp")


# ------------------------------------------------------------------------------------------ the report


def _tiny_tlog(path: Path) -> Path:
    """Two seconds of an autopilot hovering: enough for a report."""
    from pymavlink.dialects.v20 import common as mavlink2

    from groundstation.tlog import TlogWriter

    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(path) as w:
        for i in range(20):
            t = 1_750_000_000.0 + 0.1 * i
            if i % 10 == 0:
                w.write(ap.heartbeat_encode(2, 12, 129, 0, 4).pack(ap), t)
            w.write(ap.local_position_ned_encode(100 * i, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0).pack(ap), t)
    return path


def test_the_report_links_the_recording_beside_the_tlog_or_the_one_given(
    flight: Path, tmp_path: Path
) -> None:
    from groundstation import report

    tlog = _tiny_tlog(tmp_path / "flight.tlog")
    rep = report.build_report(tlog, tmp_path / "no_recording")
    assert "Flight recording" not in rep.markdown.read_text() and "recording" not in rep.summary

    beside = tmp_path / "flight.rrd"
    beside.write_bytes(flight.read_bytes())
    rep = report.build_report(tlog, tmp_path / "beside")
    md = rep.markdown.read_text()
    assert rep.summary["recording"] == str(beside.resolve())
    assert "## Flight recording" in md and f"Recording: `{beside.resolve()}`" in md
    assert f"\nlatentpilot-view {beside.resolve()}\n" in md  # the exact command, in a code block
    assert f"holds {TICKS} ticks and {len(SCANS)} scans" in md and "decoded latents: not yet" in md

    elsewhere = tmp_path / "records" / "my flight.rrd"  # a space: the command quotes it
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(flight.read_bytes())
    out = tmp_path / "given"
    assert report.main([str(tlog), "--out", str(out), "--recording", str(elsewhere)]) == 0
    md = (out / "report.md").read_text()
    assert f"latentpilot-view '{elsewhere.resolve()}'" in md and str(beside) not in md
    assert report.main([str(tlog), "--out", str(out), "--recording", str(tmp_path / "missing.rrd")]) == 1
    # A file rerun cannot read: still linked, with the reason it is not summarised.
    bad = tmp_path / "bad.rrd"
    bad.write_text("not a flight recording at all\n")
    section = report._recording_markdown(bad)
    assert f"latentpilot-view {bad}" in section and "Not summarised here" in section


@pytest.mark.network
def test_a_terminated_live_viewer_takes_its_server_with_it() -> None:
    import sys

    grpc_port, web_port = _free_tcp_ports(2)
    args = ["--live", "--web", "--port", str(grpc_port), "--web-port", str(web_port)]
    cli = subprocess.Popen(
        [sys.executable, "-m", "groundstation.viewer", *args],
        stdout=subprocess.PIPE,
        text=True,
        # Buffered output, as a user's shell gives it: the address must come out before the viewer blocks.
        env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"},
    )
    try:
        assert cli.stdout is not None
        lines = [cli.stdout.readline() for _ in range(3)]
        assert lines[-1].startswith("give the runtime: latentpilot-onboard --record-live rerun+http://")
        cli.terminate()
        assert cli.wait(timeout=15) == 0
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.wait()
    # The rerun server the CLI started is gone: nothing listens on its port any more.
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", grpc_port), timeout=1):
        pass


def test_the_shipped_decoder_is_the_default() -> None:
    shipped = viewer.default_decoder()
    assert shipped is not None and shipped.is_file()
    assert shipped.parts[-3:] == ("onboard", "models", "decoder.onnx")


def test_the_companion_can_decode_every_n_th_latent_only(flight_copy: Path, decoder: Path) -> None:
    every = viewer.write_companion(flight_copy, decoder)
    thinned = viewer.write_companion(
        flight_copy, decoder, out=flight_copy.with_name("thin.decoded.rrd"), every_n=2
    )
    assert thinned.decoded == (every.decoded + 1) // 2
    decoded_times = sorted(
        t for e, static, b in _chunks(thinned.path) if e == L.DECODED and not static for t in _times_ns(b)
    )
    latent_times = sorted(t for e, static, b in _chunks(flight_copy) if e == L.LATENT for t in _times_ns(b))
    assert decoded_times == latent_times[::2]
    with pytest.raises(viewer.ViewerError, match="at least 1"):
        viewer.write_companion(flight_copy, decoder, every_n=0)
