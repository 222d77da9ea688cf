"""LidarGeometry: rays agree with the Ouster SDK, and the inverse projection finds each pixel's own ray."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import ouster.sdk.core as core
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.perception.lidar_geometry import LidarGeometry


def _os1_default_info() -> core.SensorInfo:
    return core.SensorInfo.from_default(core.LidarMode("512x10"))


def _info_with_altitudes(
    altitudes_deg: list[float], azimuths_deg: list[float] | None = None
) -> core.SensorInfo:
    """An OS1 SensorInfo with its beam angles replaced (through the metadata JSON, as a real unit would)."""
    meta = json.loads(_os1_default_info().to_json_string())
    meta["beam_intrinsics"]["beam_altitude_angles"] = list(altitudes_deg)
    if azimuths_deg is not None:
        meta["beam_intrinsics"]["beam_azimuth_angles"] = list(azimuths_deg)
    return core.SensorInfo(json.dumps(meta))


def _uniform_sim_info() -> core.SensorInfo:
    """What the simulator uses: 64 beams uniformly over +-22.5 deg, no azimuth offsets."""
    return _info_with_altitudes(list(np.linspace(22.5, -22.5, 64)), [0.0] * 64)


INFOS = {"os1_default": _os1_default_info, "uniform_22_5": _uniform_sim_info}


@pytest.fixture(params=sorted(INFOS))
def info(request: pytest.FixtureRequest) -> core.SensorInfo:
    return INFOS[request.param]()


def _lidar_dir_to_sensor(info: core.SensorInfo, elevation_rad: float, azimuth_rad: float) -> np.ndarray:
    """A lidar-frame direction from its angles, rotated into the sensor frame with the SDK's own transform."""
    d_lidar = np.array(
        [
            math.cos(azimuth_rad) * math.cos(elevation_rad),
            math.sin(azimuth_rad) * math.cos(elevation_rad),
            math.sin(elevation_rad),
        ]
    )
    rot = np.asarray(info.lidar_to_sensor_transform)[:3, :3]
    return rot @ d_lidar


def test_rays_reproduce_sdk_points_for_a_destaggered_range_image(info: core.SensorInfo) -> None:
    geom = LidarGeometry.from_sensor_info(info)
    rng = np.random.default_rng(3)
    staggered_mm = rng.integers(300, 60_000, size=(info.h, info.w), dtype=np.uint32)
    sdk_xyz = core.destagger(info, core.XYZLut(info)(staggered_mm))
    range_m = core.destagger(info, staggered_mm).astype(np.float64) * 1e-3
    ours = geom.ray_origins_sensor_m + range_m[..., None] * geom.ray_directions_sensor
    np.testing.assert_allclose(ours, sdk_xyz, atol=1e-9)
    assert geom.rows == info.h and geom.columns == info.w
    np.testing.assert_allclose(np.linalg.norm(geom.ray_directions_sensor, axis=2), 1.0, atol=1e-12)


def test_beam_altitudes_come_from_the_metadata(info: core.SensorInfo) -> None:
    geom = LidarGeometry.from_sensor_info(info)
    np.testing.assert_allclose(
        np.degrees(geom.beam_altitude_rad), np.asarray(info.beam_altitude_angles), atol=1e-9
    )


def test_every_pixel_direction_projects_back_to_its_pixel(info: core.SensorInfo) -> None:
    geom = LidarGeometry.from_sensor_info(info)
    rows, cols = geom.project_sensor_directions(geom.ray_directions_sensor)
    expected_rows, expected_cols = np.meshgrid(np.arange(info.h), np.arange(info.w), indexing="ij")
    np.testing.assert_array_equal(rows, expected_rows)
    np.testing.assert_array_equal(cols, expected_cols)
    # Points along each pixel's ray (measured from that ray's own origin) project back as well, a few metres out.
    points = geom.ray_origins_sensor_m + 5.0 * geom.ray_directions_sensor
    rows_p, cols_p = geom.project_sensor_points(points)
    assert np.mean(rows_p == expected_rows) > 0.99 and np.mean(cols_p == expected_cols) > 0.99


def test_destaggered_columns_share_an_azimuth_and_sweep_clockwise() -> None:
    info = _os1_default_info()
    geom = LidarGeometry.from_sensor_info(info)
    rot = np.asarray(info.lidar_to_sensor_transform)[:3, :3]
    d_lidar = geom.ray_directions_sensor @ rot  # row-vector form of rot^T d
    azimuth = np.arctan2(d_lidar[..., 1], d_lidar[..., 0])
    # Destaggering aligns all beams of a column to within one column width (the per-beam offsets are not
    # integer columns), and one column to the right is 2 pi / W clockwise.
    spread = np.angle(np.exp(1j * (azimuth - azimuth[:1])))
    assert np.max(np.abs(spread)) < 2 * math.pi / info.w
    step = np.angle(np.exp(1j * (azimuth[:, 1:] - azimuth[:, :-1])))
    np.testing.assert_allclose(step, -2 * math.pi / info.w, atol=1e-9)


def test_sensor_x_axis_maps_to_the_pixel_looking_along_it(info: core.SensorInfo) -> None:
    # The lidar frame is rotated 180 deg from the sensor frame: the pixel for sensor +x must look along +x.
    geom = LidarGeometry.from_sensor_info(info)
    for direction in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]):
        (row,), (col,) = geom.project_sensor_directions(np.array([direction]))
        assert row >= 0
        assert geom.ray_directions_sensor[row, col] @ np.array(direction) > math.cos(math.radians(1.0))


def test_perturbed_directions_stay_in_their_pixel_and_cross_into_neighbours(info: core.SensorInfo) -> None:
    geom = LidarGeometry.from_sensor_info(info)
    col_step = 2 * math.pi / info.w
    rng = np.random.default_rng(11)
    alt = np.sort(geom.beam_altitude_rad)
    min_gap = float(np.min(np.diff(alt)))
    for _ in range(300):
        r = int(rng.integers(0, info.h))
        c = int(rng.integers(0, info.w))
        el = geom.beam_altitude_rad[r] + rng.uniform(-0.4, 0.4) * min_gap
        az_c = geom.beam_azimuth_zero_rad[r] - c * col_step
        inside = _lidar_dir_to_sensor(info, el, az_c + rng.uniform(-0.45, 0.45) * col_step)
        (row,), (col,) = geom.project_sensor_directions(inside[None])
        assert (row, col) == (r, c)
        # 0.6 of a column counter-clockwise is the previous column (columns sweep clockwise).
        ccw = _lidar_dir_to_sensor(info, geom.beam_altitude_rad[r], az_c + 0.6 * col_step)
        (row,), (col,) = geom.project_sensor_directions(ccw[None])
        assert (row, col) == (r, (c - 1) % info.w)


def test_outside_vertical_fov_is_minus_one(info: core.SensorInfo) -> None:
    geom = LidarGeometry.from_sensor_info(info)
    alt = np.sort(geom.beam_altitude_rad)
    top = alt[-1] + 0.5 * (alt[-1] - alt[-2])
    bottom = alt[0] - 0.5 * (alt[1] - alt[0])
    probes = [
        _lidar_dir_to_sensor(info, top + 1e-4, 0.3),
        _lidar_dir_to_sensor(info, bottom - 1e-4, -2.0),
        np.array([0.0, 0.0, 1.0]),
        np.array([0.0, 0.0, -1.0]),
        np.zeros(3),
    ]
    rows, cols = geom.project_sensor_directions(np.array(probes))
    np.testing.assert_array_equal(rows, -1)
    np.testing.assert_array_equal(cols, -1)
    rows, _ = geom.project_sensor_directions(
        np.array(
            [_lidar_dir_to_sensor(info, top - 1e-4, 0.3), _lidar_dir_to_sensor(info, bottom + 1e-4, 0.3)]
        )
    )
    assert rows.tolist() == [int(np.argmax(geom.beam_altitude_rad)), int(np.argmin(geom.beam_altitude_rad))]
    assert geom.vertical_fov_rad == pytest.approx((bottom, top), abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    gaps=st.lists(st.floats(0.05, 1.2), min_size=8, max_size=8),
    start=st.floats(-40.0, -5.0),
    el_fracs=st.lists(st.floats(0.0, 1.0), min_size=20, max_size=20),
)
def test_non_uniform_altitudes_pick_the_nearest_beam(
    gaps: list[float], start: float, el_fracs: list[float]
) -> None:
    # Repeat an 8-beam pattern of random gaps to 64 beams: every beam distinct, spacing far from uniform,
    # the whole fan within [-40, +71] deg.
    alts_up = start + np.concatenate([[0.0], np.cumsum(np.tile(gaps, 8))[:63]])
    altitudes_deg = list(alts_up[::-1])  # Ouster lists beams top-down
    info = _info_with_altitudes(altitudes_deg)
    geom = LidarGeometry.from_sensor_info(info)
    alt_rad = np.radians(np.asarray(altitudes_deg))
    lo = alt_rad.min() - 0.5 * (np.sort(alt_rad)[1] - alt_rad.min())
    hi = alt_rad.max() + 0.5 * (alt_rad.max() - np.sort(alt_rad)[-2])
    span = hi - lo
    for frac in el_fracs:
        el = lo - 0.05 * span + frac * 1.1 * span
        (row,), _ = geom.project_sensor_directions(_lidar_dir_to_sensor(info, el, 1.0)[None])
        if el < lo - 1e-9 or el > hi + 1e-9:
            assert row == -1
        elif lo + 1e-9 < el < hi - 1e-9:
            assert row == int(np.argmin(np.abs(alt_rad - el)))


def test_from_metadata_json_accepts_text_and_paths(tmp_path: Path) -> None:
    info = _uniform_sim_info()
    text = info.to_json_string()
    path = tmp_path / "meta.json"
    path.write_text(text)
    for source in (text, str(path), path):
        geom = LidarGeometry.from_metadata_json(source)
        assert (geom.rows, geom.columns) == (64, 512)
        np.testing.assert_allclose(
            np.degrees(geom.beam_altitude_rad), np.linspace(22.5, -22.5, 64), atol=1e-9
        )
    with pytest.raises(ValueError):
        LidarGeometry.from_metadata_json("{not json")


def test_geometry_arrays_are_read_only() -> None:
    geom = LidarGeometry.from_sensor_info(_uniform_sim_info())
    with pytest.raises(ValueError):
        geom.ray_directions_sensor[0, 0, 0] = 2.0
