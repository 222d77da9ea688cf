"""The post-flight report from a scripted tlog whose numbers are known exactly (the SITL one is in test_sitl_gcs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from groundstation import report
from groundstation.px4 import px4_custom_mode
from groundstation.tlog import TlogWriter
from onboard.testing_models import build_test_decoder

T0 = 1_750_000_000.0
# (start s, mode, armed) of the scripted flight, 20 s long.
TIMELINE = [
    (0, "AUTO.LOITER", False),
    (2, "AUTO.TAKEOFF", True),
    (6, "AUTO.LOITER", True),
    (8, "OFFBOARD", True),
    (16, "AUTO.LAND", True),
]


def _mode_at(t: float) -> tuple[str, bool]:
    mode, armed = TIMELINE[0][1:]
    for start, m, a in TIMELINE:
        if t >= start:
            mode, armed = m, a
    return mode, armed


def _altitude(t: float) -> float:
    if t < 2:
        return 0.0
    if t < 6:
        return 2.5 * (t - 2) / 4
    if t < 16:
        return 2.5
    return max(0.0, 2.5 - 2.5 * (t - 16) / 3)


def _east(t: float) -> float:
    # 5 m east at 0.625 m/s during Offboard (8..16 s).
    return 0.0 if t < 8 else min(5.0, 0.625 * (t - 8))


@pytest.fixture(scope="module")
def scripted_tlog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tlog") / "scripted.tlog"
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    ob = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = np.random.default_rng(1)
    with TlogWriter(path) as w:

        def put(mav: mavlink2.MAVLink, msg: mavlink2.MAVLink_message, t: float) -> None:
            w.write(msg.pack(mav), T0 + t)

        for i in range(1000):  # 50 Hz for 20 s
            t = i * 0.02
            mode, armed = _mode_at(t)
            if i % 50 == 0:
                base = 1 | (128 if armed else 0)
                put(ap, ap.heartbeat_encode(2, 12, base, px4_custom_mode(mode), 4), t)
                put(ob, ob.heartbeat_encode(18, 8, 0, 0, 4), t)
            # NED: north = 0, east = _east, down = -altitude; velocity by finite difference.
            ve = (_east(t + 0.02) - _east(t)) / 0.02
            vu = (_altitude(t + 0.02) - _altitude(t)) / 0.02
            put(
                ap, ap.local_position_ned_encode(int(t * 1000), 0.0, _east(t), -_altitude(t), 0.0, ve, -vu), t
            )
            if armed:
                put(ap, ap.attitude_target_encode(int(t * 1000), 7, [1, 0, 0, 0], 0, 0, 0, 0.5), t)
            if i % 25 == 0 and t >= 8:
                put(ob, ob.named_value_float_encode(0, b"lidar_age", 0.05 + 0.01 * (i % 3)), t)
                put(ob, ob.named_value_float_encode(0, b"dl_miss", float(i // 250)), t)
            if i % 5 == 0 and t >= 8:
                z = [*rng.normal(size=50).tolist(), *[0.0] * 8]
                put(ob, ob.debug_float_array_encode(int(t * 1e6), b"latent", 1, z), t)
        put(gcs, gcs.command_long_encode(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0), 15.9)
        put(ap, ap.command_ack_encode(21, 0, 0, 0, 255, 190), 15.95)
        put(ob, ob.statustext_encode(4, b"brake-and-hover: LIDAR_STALE", 0, 0), 12.0)
    return path


def test_load_flight_series_and_mode_timeline(scripted_tlog: Path) -> None:
    log = report.load_flight(scripted_tlog)
    assert log.start_epoch_s == pytest.approx(T0)
    assert len(log.t_pos) == 1000 and log.duration_s == pytest.approx(19.98)
    segs = [(round(s.start_s), s.mode, s.armed) for s in log.mode_segments()]
    assert segs == TIMELINE
    assert log.commands == [(pytest.approx(15.9), "land", "ACCEPTED")]
    _, counts = log.setpoint_rate_per_s()
    assert counts[0] == 0 and counts[10] == 50
    assert log.statustexts[0].text == "brake-and-hover: LIDAR_STALE"
    assert log.last_latent is not None and log.last_latent_pos_enu_m is not None


def test_report_numbers_figures_and_markdown(scripted_tlog: Path, tmp_path: Path) -> None:
    decoder = tmp_path / "decoder.onnx"
    build_test_decoder(decoder)
    rep = report.build_report(
        scripted_tlog, tmp_path / "out", world_kind="pillar", world_seed=0, decoder=decoder
    )
    s = rep.summary
    assert s["max_altitude_m"] == pytest.approx(2.5, abs=1e-4)
    assert s["horizontal_path_m"] == pytest.approx(5.0, abs=1e-3)
    assert s["end_enu_m"] == pytest.approx([5.0, 0.0, 0.0], abs=1e-4)
    assert s["max_speed_m_s"] == pytest.approx(0.8333, abs=1e-3)  # the landing: 2.5 m in 3 s
    assert s["armed_s"] == pytest.approx(18.0, abs=0.05)
    assert s["setpoint_rate_hz_median_armed"] == 50 and s["setpoint_rate_hz_min_armed"] == 50
    assert s["latents_received"] == 120 and s["latent_rate_hz"] == pytest.approx(10.0, rel=1e-3)
    assert s["onboard"]["dl_miss"]["max"] == 3.0
    assert s["onboard"]["lidar_age"]["max"] == pytest.approx(0.07, abs=1e-6)
    assert s["statustext_warnings"] == 1
    assert set(rep.figures) == {
        "trajectory",
        "altitude",
        "speed",
        "setpoint_rate",
        "onboard_health",
        "modes",
        "latent",
    }
    for png in rep.figures.values():
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = rep.markdown.read_text()
    assert "| max altitude | 2.50 m |" in md
    assert "| 8.0 | 16.0 | OFFBOARD | yes |" in md
    assert "| 15.9 | land | ACCEPTED |" in md
    assert "World: `pillar` seed 0." in md
    assert "brake-and-hover: LIDAR_STALE" in md


def test_report_cli(scripted_tlog: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert report.main([str(scripted_tlog), "--out", str(tmp_path / "cli")]) == 0
    assert "max altitude 2.50 m" in capsys.readouterr().out
    assert (tmp_path / "cli" / "report.md").is_file()
    assert report.main([str(tmp_path / "missing.tlog")]) == 1
